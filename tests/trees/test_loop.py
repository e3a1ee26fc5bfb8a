"""UntilClear (bounded retries of the cycle) and WaitForPeers, ticked against a real peer."""

from __future__ import annotations

import threading
from types import SimpleNamespace
from typing import Any

import py_trees
import pytest
import zenoh
from py_trees.common import Access, Status

from cell.bus import keys
from tests.trees.conftest import (
    Answer,
    Bus,
    FakeDriver,
    bb_get,
    last_error,
    make_tree,
    tick_until_done,
    wait_for,
)
from trees import loop
from trees.bus_action import Context
from trees.common import Compute, get
from trees.loop import EstopTolerant, UntilClear, WaitForPeers
from trees.motion import Gripper


def grasp_cycle(clear_after: int | None = None) -> py_trees.behaviour.Behaviour:
    """A cycle that grasps; with `clear_after` it sets /cell/clear on that many-th success."""

    def count(bb: Any) -> str | None:
        n = int(get(bb, "/test/grasps", 0)) + 1
        bb.set("/test/grasps", n)
        if clear_after is not None and n >= clear_after:
            bb.set("/cell/clear", True)
        return None

    return py_trees.composites.Sequence(
        "Cycle",
        memory=True,
        children=[
            Gripper("Close", "close", expect_holding=True),
            Compute("Count", count, writes=("/test/grasps", "/cell/clear")),
        ],
    )


def test_until_clear_succeeds_once_the_cell_is_clear(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    tree = make_tree(UntilClear("UntilClear", grasp_cycle(clear_after=3), retries=1), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert bb_get("/cell/cycles") == 3
    assert bb_get("/cell/retries") == 0
    assert len(driver.grips) == 3
    assert events == []


def test_until_clear_retries_then_gives_up(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    driver.hold_on_close = False  # every cycle's grasp closes on nothing
    tree = make_tree(UntilClear("UntilClear", grasp_cycle(), retries=2), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert len(driver.grips) == 3  # the first try and two retries
    assert bb_get("/cell/retries") == 3
    retries = [e for e in events if e["kind"] == "retry"]
    assert [(e["attempt"], e["of"], e["code"], e["stage"]) for e in retries] == [
        (1, 2, "grasp_failed", "Close"),
        (2, 2, "grasp_failed", "Close"),
    ]
    last = events[-1]
    assert last["kind"] == "error" and last["code"] == "retries_exhausted"
    assert last["stage"] == "Close" and "grasp_failed" in last["message"]
    assert "gave up" in tree.root.feedback_message


def test_until_clear_does_not_count_estop_failures(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    cut = Answer(error="estop", message="motion interrupted by e-stop; the arm braked to rest")
    driver.script(keys.ROBOT_GRIPPER, cut, cut, cut, cut)
    tree = make_tree(UntilClear("UntilClear", grasp_cycle(clear_after=1), retries=1), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert len(driver.grips) == 5
    assert bb_get("/cell/retries") == 0
    assert not [e for e in events if e["kind"] == "retry"]
    assert [e["code"] for e in events] == ["estop"] * 4  # each cut-short stage still reports


def test_a_failure_after_an_estop_is_counted(driver: FakeDriver, ctx: Context) -> None:
    driver.script(keys.ROBOT_GRIPPER, Answer(error="estop"))
    cycle = py_trees.composites.Sequence(
        "Cycle",
        memory=True,
        children=[
            Gripper("Close", "close", expect_holding=True),
            WaitForPeers("Peers", ["perception"], timeout=0.02),  # nobody serves perception
        ],
    )
    tree = make_tree(UntilClear("UntilClear", cycle, retries=1), ctx)
    assert tick_until_done(tree, timeout=1.0) == Status.FAILURE


def test_estop_tolerant_runs_its_child_again_after_an_estop(driver: FakeDriver, ctx: Context
                                                           ) -> None:
    cut = Answer(error="estop", message="motion interrupted by e-stop; the arm braked to rest")
    driver.script(keys.ROBOT_GRIPPER, cut, cut)
    tree = make_tree(EstopTolerant(Gripper("OpenAtStart", "open")), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert len(driver.grips) == 3


def test_estop_tolerant_passes_other_failures(driver: FakeDriver, ctx: Context) -> None:
    driver.script(keys.ROBOT_GRIPPER, Answer(error="busy"))
    tree = make_tree(EstopTolerant(Gripper("OpenAtStart", "open")), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert len(driver.grips) == 1


def alive_writer() -> py_trees.blackboard.Client:
    """A blackboard client that writes /cell/alive as cell/control.py does."""
    bb = py_trees.blackboard.Client(name="test-controller")
    bb.register_key("/cell/alive", access=Access.WRITE)
    return bb


def test_wait_for_peers_succeeds_when_their_tokens_are_seen(
    bus: Bus, driver: FakeDriver, ctx: Context
) -> None:
    # fill /cell/alive from a liveliness subscriber, the way the controller does
    prefix = keys.key(ctx.cfg.cell.id, f"{keys.ALIVE}/")
    alive: set[str] = set()
    lock = threading.Lock()

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with lock:
                alive.add(str(sample.key_expr)[len(prefix) :])

    def seen() -> set[str]:
        with lock:
            return set(alive)

    bb = alive_writer()
    bb.set("/cell/alive", set())
    tree = make_tree(WaitForPeers("Peers", ["driver", "perception"], timeout=30.0), ctx)
    tree.tick()
    assert tree.root.status == Status.RUNNING
    assert tree.root.feedback_message == "waiting for driver, perception"
    sub = bus.control.liveliness().declare_subscriber(prefix + "**", on_alive, history=True)
    worker = bus.driver.liveliness().declare_token(keys.alive(ctx.cfg.cell.id, "perception/0"))
    try:
        wait_for(lambda: seen() == {"driver", "perception/0"})
    finally:
        worker.undeclare()
        sub.undeclare()
    bb.set("/cell/alive", seen())
    tree.tick()
    assert tree.root.status == Status.SUCCESS
    assert tree.root.feedback_message == "all peers alive"


def test_wait_for_peers_fails_after_its_timeout(
    ctx: Context, monkeypatch: pytest.MonkeyPatch
) -> None:
    now = [100.0]  # the stage's clock, moved by hand
    monkeypatch.setattr(loop, "time", SimpleNamespace(monotonic=lambda: now[0]))
    alive_writer().set("/cell/alive", {"driver"})
    tree = make_tree(WaitForPeers("Peers", ["driver", "perception"], timeout=0.2), ctx)
    tree.tick()
    assert tree.root.status == Status.RUNNING
    assert tree.root.feedback_message == "waiting for perception"
    now[0] += 0.2
    tree.tick()
    assert tree.root.status == Status.RUNNING  # not past the timeout yet
    now[0] += 0.001
    tree.tick()
    assert tree.root.status == Status.FAILURE
    assert last_error("code") == "peers_missing"
    assert "perception" in last_error("message")


def test_wait_for_peers_without_alive_set_waits(ctx: Context) -> None:
    tree = make_tree(WaitForPeers("Peers", ["driver"], timeout=0.05), ctx)
    tree.tick()
    assert tree.root.status == Status.RUNNING
    assert tick_until_done(tree, timeout=1.0) == Status.FAILURE
