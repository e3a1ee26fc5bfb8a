"""A pool of perception workers serving one cell, with workers that join, stall and die.

`cell sim`, three `cell perception` workers and `cell control` as processes of their own
on loopback. The controller spreads its frames over the live workers, a third of which
joins while the cell runs; one is stopped (SIGSTOP) mid-run and costs one timeout before
its frame goes to another, and is then killed. The scene must still be cleared, read
from `sim/truth`, every pellet placed once.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cell.bench.truth import query_truth
from cell.bus.client import wait_alive
from tests.e2e.conftest import Cell, config_calibration, start_cell, start_peer, stop_cell

pytestmark = pytest.mark.e2e

CELL = "pool"
SEED, PELLETS = 3, 10
REQUEST_TIMEOUT_S = 3.0  # perception.request_timeout_s: what the stalled worker costs
RUN_TIMEOUT_S = 300.0


class Watch:
    """Events and metrics of the cell as they arrive; waits on what a test needs."""

    def __init__(self, session: zenoh.Session) -> None:
        self.events: list[dict[str, Any]] = []
        self.metrics: dict[str, Any] = {}
        self.cond = threading.Condition()
        self._subs = [session.declare_subscriber(f"cell/{CELL}/events", self._on_event),
                      session.declare_subscriber(f"cell/{CELL}/metrics", self._on_metrics)]

    def _on_event(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.events.append(json.loads(sample.payload.to_bytes()))
            self.cond.notify_all()

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.metrics = json.loads(sample.payload.to_bytes())
            self.cond.notify_all()

    def until(self, test: Callable[[], bool], timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(test, timeout)

    def kinds(self, kind: str) -> list[dict[str, Any]]:
        with self.cond:
            return [e for e in self.events if e.get("kind") == kind]

    def served(self) -> dict[str, int]:
        with self.cond:
            return dict(self.metrics.get("frames_by_worker") or {})


@pytest.fixture()
def cell(tmp_path: Path) -> Iterator[Cell]:
    c = start_cell(tmp_path, "sim", f"sim.pellets={PELLETS}", f"sim.seed={SEED}",
                   'sim.idle_clock="wall"', cell_id=CELL)
    yield c
    for proc in c.helpers:  # a stopped worker cannot take its SIGTERM
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
    stop_cell(c)


def test_the_pool_spreads_frames_and_survives_a_stalled_a_dead_and_a_new_worker(
    cell: Cell, tmp_path: Path
) -> None:
    calibration = config_calibration(tmp_path / "calibration.json")
    sets = [f"perception.calibration_path={json.dumps(str(calibration))}",
            f"perception.request_timeout_s={REQUEST_TIMEOUT_S}"]
    flags = [a for s in sets for a in ("--set", s)]

    def worker(name: str) -> subprocess.Popen[bytes]:
        proc = start_peer(cell, tmp_path, "perception", "--name", name, *flags,
                          log=f"perception-{name}")
        assert wait_alive(cell.session, f"cell/{CELL}/alive/perception/{name}", timeout=60)
        return proc

    a, b = worker("a"), worker("b")
    watch = Watch(cell.session)
    report = tmp_path / "report.json"
    # a look before every pick: frames enough after the stall for one to be sent to b (with
    # five picks to a look, a scene cleared with no nudge needed 5 frames in all)
    control = start_peer(cell, tmp_path, "control", *flags, "--set", "tree.picks_per_look=1",
                         "--report", str(report))
    c = worker("c")  # joins while the cell runs

    # all three serve: the frames go in turn among the live ones
    assert watch.until(lambda: {"a", "b", "c"} <= {w for w, n in watch.served().items() if n},
                       timeout=180), f"frames by worker: {watch.served()}"

    os.kill(b.pid, signal.SIGSTOP)  # b stalls: its token stays until the lease runs out
    assert watch.until(lambda: any(e["worker"] == "b" for e in watch.kinds("perception.retry")),
                       timeout=120), "no frame was taken from the stalled worker"
    lost = [e for e in watch.kinds("perception.retry") if e["worker"] == "b"]
    # past its timeout Zenoh ends the query with a "Timeout" reply, or with none at all
    assert lost[0]["reason"] in ("it timed out", "nobody answered"), lost[0]
    assert lost[0]["to"] in ("a", "c")
    b.kill()  # and dead
    b.wait(timeout=10)

    control.wait(timeout=RUN_TIMEOUT_S)
    assert control.returncode == 0, (tmp_path / "control.log").read_text()[-3000:]
    assert a.poll() is None and c.poll() is None

    # one timeout for the stall: once passed over, b was not asked again
    assert len([e for e in watch.kinds("perception.retry") if e["worker"] == "b"]) == 1
    totals = json.loads(report.read_text())["totals"]
    in_bin = [p for p in query_truth(cell.session, CELL)["pellets"] if p["location"] == "bin"]
    assert len(in_bin) == PELLETS, f"truth: {len(in_bin)} of {PELLETS} in the bin"
    assert totals["placed"] == PELLETS and totals["failed"] == 0
    assert len(watch.kinds("place.done")) == PELLETS  # each pellet placed once
