"""The perception worker pool: who gets the next request, and who is passed over."""

from __future__ import annotations

from cell.bus.pool import SUSPECT_S, WorkerPool, worker_key, worker_name


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def pool_of(*names: str, clock: Clock | None = None) -> WorkerPool:
    pool = WorkerPool(clock or Clock())
    for name in names:
        pool.seen(f"perception/{name}", True)
    return pool


def test_only_perception_workers_join() -> None:
    pool = WorkerPool()
    for component in ("driver", "controller", "perception/a", "perception/", "perception/x/y"):
        pool.seen(component, True)
    assert pool.alive() == ["a"]
    assert worker_name("perception/b") == "b" and worker_name("driver") is None


def test_requests_spread_in_turn_and_by_load() -> None:
    pool = pool_of("a", "b", "c")
    firsts = [pool.choose() for _ in range(3)]
    assert firsts == ["a", "b", "c"]  # one each while all are busy alike
    pool.done("b", answered=True)
    assert pool.choose() == "b"  # the only one with nothing in flight
    for name in ("a", "b", "c"):
        pool.done(name, answered=True)
    assert [pool.choose() for _ in range(3)] == ["c", "a", "b"]  # in turn, after b


def test_a_worker_that_lost_a_request_is_passed_over_until_its_time_is_up() -> None:
    clock = Clock()
    pool = pool_of("a", "b", clock=clock)
    assert pool.choose() == "a"
    pool.done("a", answered=False)  # timed out
    for _ in range(4):
        worker = pool.choose()
        assert worker == "b"
        pool.done("b", answered=True)
    assert pool.choose(exclude=["b"]) == "a"  # still there when nobody else is
    pool.done("a", answered=True)
    pool.done("a", answered=False)
    clock.now += SUSPECT_S + 0.1
    assert {pool.choose(), pool.choose()} == {"a", "b"}


def test_a_retry_goes_to_a_worker_not_yet_tried_and_ends_when_none_is_left() -> None:
    pool = pool_of("a", "b")
    tried = [pool.choose()]
    pool.done(tried[0] or "", answered=False)
    second = pool.choose(exclude=tried)
    assert second is not None and second != tried[0]
    assert pool.choose(exclude=[*tried, second]) is None


def test_a_worker_that_goes_is_dropped_and_one_that_comes_back_starts_fresh() -> None:
    pool = pool_of("a", "b")
    pool.choose()
    pool.done("a", answered=False)
    pool.seen("perception/a", False)
    assert pool.alive() == ["b"] and not pool.is_alive("a")
    pool.seen("perception/a", True)
    pool.seen("perception/b", False)
    assert pool.choose() == "a"  # not suspect any more: it restarted
    pool.seen("perception/a", False)
    assert pool.choose() is None


def test_worker_keys() -> None:
    assert worker_key("c1", "w2", "perception/detect") == "cell/c1/perception/worker/w2/detect"
