"""The cell across hosts: network namespaces, a Zenoh router, delayed links, two cells.

The hosts are Linux network namespaces on one bridge (`cell.bench.netns`), addresses
10.77.0.x, all traffic between them. `cell router` runs in one (`cell.bench.hosts`);
behind it:

- one cell spread over four hosts (the sim, two perception workers, the controller),
  every host's link to the router through a relay that delays each way by 10 ± 2 ms;
  mid-run one worker's link goes down for 5 s. The scene must be cleared, read from
  `sim/truth`.
- two cells, `a` and `b`, each a `cell run --connect tcp/10.77.0.1:7447` on a host of its
  own with no worker of its own, sharing a pool of two workers on a third host. Both
  scenes must be cleared, each cell's frames served by both workers.

And on loopback, two cells on one router never act on each other's messages.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cell.bench.hosts import HOSTS, Fabric
from cell.bench.netns import make_site, wait_for_line
from cell.bench.runner import stop_processes
from cell.bus import keys
from cell.bus.client import request_json, wait_alive
from cell.bus.codec import encode
from cell.bus.session import open_session
from cell.config import BusSection
from tests.e2e.conftest import ROOT, States, config_calibration, free_port

pytestmark = pytest.mark.e2e
logger = logging.getLogger(__name__)

DELAY_S, JITTER_S = 0.010, 0.002
LINK_DOWN_S = 5.0
START_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 420.0


@pytest.fixture(scope="module")
def fabric(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fabric]:
    """The hosts, the router on 10.77.0.1:7447, and the delaying relays in front of it."""
    site = make_site((*HOSTS, "a", "b", "pool"))
    try:
        yield Fabric(site, tmp_path_factory.mktemp("site"), DELAY_S, JITTER_S)
    finally:
        site.close()


def client(endpoint: str, cell_id: str) -> list[str]:
    """Flags of a process that joins the router at `endpoint` as a client, in cell `cell_id`."""
    return ["--mode", "client", "--connect", endpoint, "--set", f"cell.id={json.dumps(cell_id)}"]


def in_bin(truth: dict[str, Any]) -> int:
    return sum(1 for p in truth["pellets"] if p["location"] == "bin")


def test_one_cell_over_four_hosts_and_delayed_links_survives_a_worker_link_down(
    fabric: Fabric, tmp_path: Path
) -> None:
    pellets = 8

    def link_down(fabric: Fabric, events: Path) -> None:
        """Once a pellet is placed, w2's link goes down for 5 s."""
        assert wait_for_line(events, '"place.done"', RUN_TIMEOUT_S)
        fabric.site.link("w2", up=False)
        time.sleep(LINK_DOWN_S)  # the fault's length, not a wait for anything
        fabric.site.link("w2", up=True)

    calibration = config_calibration(tmp_path / "calibration.json")
    run = fabric.run_cell("hosts", 5, pellets, calibration, tmp_path / "run", fault=link_down)
    logger.warning("four hosts, 10 ms links: %s", run)
    assert run["in_bin"] == pellets, f"truth: {run['in_bin']} of {pellets} in the bin"
    assert run["placed"] == pellets


def test_two_cells_share_one_router_and_a_pool_of_two_workers(
    fabric: Fabric, tmp_path: Path
) -> None:
    pellets = 4
    site, router = fabric.site, fabric.router
    calibration = config_calibration(tmp_path / "calibration.json")
    cal = ["--set", f"perception.calibration_path={json.dumps(str(calibration))}"]
    pool = []
    for name in ("p1", "p2"):
        log = tmp_path / f"{name}.log"
        proc = site.cell("pool", log, "perception", "--name", name, "--cell", "a", "--cell", "b",
                         "--mode", "client", "--connect", router, *cal)
        pool.append((proc, log, name))
    for proc, log, name in pool:
        assert wait_for_line(log, f"perception worker {name} ready", START_TIMEOUT_S, proc), \
            log.read_text()
    runs = {}
    for cell_id, seed in (("a", 11), ("b", 12)):
        out = tmp_path / cell_id
        out.mkdir()
        runs[cell_id] = (site.cell(cell_id, out / "run.log", "run", *client(router, cell_id),
                                   "--set", "perception.workers=0", *cal,
                                   "--set", f"sim.pellets={pellets}", "--set", f"sim.seed={seed}",
                                   "--report", str(out / "report.json"),
                                   "--truth", str(out / "truth.json"),
                                   "--logs", str(out / "logs")), out)
    for proc, out in runs.values():
        assert proc.wait(timeout=RUN_TIMEOUT_S) == 0, (out / "run.log").read_text()[-3000:]
    for cell_id, (_proc, out) in runs.items():
        truth = json.loads((out / "truth.json").read_text())
        totals = json.loads((out / "report.json").read_text())["totals"]
        assert in_bin(truth) == pellets, f"cell {cell_id}: {in_bin(truth)} of {pellets} in bin"
        assert totals["placed"] == pellets
        served = totals.get("frames_by_worker") or {}
        assert set(served) == {"p1", "p2"}, f"cell {cell_id}: frames by worker {served}"


def test_cells_on_one_router_never_act_on_each_others_messages(tmp_path: Path) -> None:
    """Two sims, `a` and `b`, behind one router on loopback: a's move and e-stop leave b be."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []

    def cell(log: str, *args: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen([sys.executable, "-m", "cell.cli", *args], cwd=ROOT,
                                stdout=(tmp_path / log).open("wb"), stderr=subprocess.STDOUT)
        procs.append(proc)
        return proc

    router = cell("router.log", "router", "--listen", endpoint)
    try:
        assert wait_for_line(tmp_path / "router.log", "listening on", START_TIMEOUT_S, router)
        for cell_id in ("a", "b"):
            cell(f"sim-{cell_id}.log", "sim", *client(endpoint, cell_id), "--set",
                 "sim.pellets=2", "--set", 'sim.idle_clock="wall"')
        bus = BusSection(mode="client", listen=[], connect=[endpoint])
        with open_session(bus) as session:
            for cell_id in ("a", "b"):
                assert wait_alive(session, keys.alive(cell_id, "driver"), START_TIMEOUT_S)
            a = States(session, keys.key("a", keys.ROBOT_STATE))
            b = States(session, keys.key("b", keys.ROBOT_STATE))
            b_before, a_before = b.next(), a.next()
            assert a_before is not None and b_before is not None
            target = [q + 0.05 for q in a_before["q"]]
            reply = request_json(session, keys.key("a", keys.ROBOT_MOVE), {"joints": target},
                                 timeout=30.0)
            assert reply.get("ok") is True and reply["state"]["q"] == pytest.approx(target,
                                                                                   abs=2e-3)
            session.put(keys.key("a", keys.ROBOT_ESTOP),
                        encode({"engaged": True, "reason": "test"}))
            assert a.until(lambda s: s["mode"] == "estop") is not None
            # b's next states, after all of that: still where it was, and not halted
            n = len(b.samples)
            for k in range(3):
                state = b.next(after=n + k)
                assert state is not None and state["mode"] == "idle", state
                assert state["q"] == pytest.approx(b_before["q"], abs=1e-4)
    finally:
        stop_processes(procs)
