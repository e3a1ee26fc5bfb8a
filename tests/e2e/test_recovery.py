"""`cell run` end to end under trouble, watched over the bus like a monitor would.

Three runs on a small seeded scene, each with its own `cell.id` and loopback port, and a
plain Zenoh session connected to the launcher's endpoint:

- the perception worker is killed in the middle of the run: the launcher restarts it and
  the job still finishes with every pellet in the bin;
- the e-stop is engaged while the arm moves: the tree halts, the arm brakes to rest and
  stays there, and after the release the job finishes;
- a whole run is recorded from `cell/<id>/**` and every sample is checked against the
  bus contract (docs/bus.md), and the events and metrics against the report.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from cell.bus.session import open_session
from cell.config import BusSection
from tests.e2e.conftest import ROOT, cell_run_args, free_port

pytestmark = pytest.mark.e2e

SEED = 3  # with 5 pellets: cleared into the bin with no retry, ~25 s wall on a plain run
PELLETS = 5
RUN_TIMEOUT_S = 240.0  # the whole run, calibration included (a plain run takes ~25-60 s)
FIRST_EVENT_TIMEOUT_S = 150.0  # start-up + calibration (first run of the module) + a cycle
ESTOP_REACTION_S = 2.0  # wall: halted snapshot, estop mode and rest must all be seen by then
ESTOP_REST_SIM_S = 0.5  # sim: from engaging to joint speeds ~0
REST_QD = 0.01  # rad/s
HOLD_S = 1.5  # how long the e-stop stays engaged after the arm is at rest


@pytest.fixture(scope="module")
def calibration(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One calibration file shared by the runs of this module (the first run makes it)."""
    return tmp_path_factory.mktemp("cal") / "calibration.json"


# -- recording the bus -----------------------------------------------------------------------


@dataclass
class Sample:
    """One sample received on the bus."""

    key: str  # suffix after cell/<id>/
    payload: bytes
    attachment: bytes | None
    received: float  # time.monotonic()

    def json(self) -> Any:
        return json.loads(self.payload)


@dataclass
class Recorder:
    """Keeps every sample under cell/<id>/ (only `keys` if given) and wakes waiters."""

    prefix: str
    keys: tuple[str, ...] | None = None
    samples: list[Sample] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)[len(self.prefix) :]
        if self.keys is not None and key not in self.keys:
            return
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        s = Sample(key, sample.payload.to_bytes(), att, time.monotonic())
        with self.cond:
            self.samples.append(s)
            self.cond.notify_all()

    def snapshot(self, key: str | None = None, since: float = 0.0) -> list[Sample]:
        with self.cond:
            return [
                s for s in self.samples if (key is None or s.key == key) and s.received >= since
            ]

    def wait(
        self, key: str, pred: Callable[[Any], bool], timeout: float, since: float = 0.0
    ) -> Sample | None:
        """The first sample on `key` (JSON) received at or after `since` that `pred` accepts."""
        deadline = time.monotonic() + timeout
        start = 0
        with self.cond:
            while True:
                for i in range(start, len(self.samples)):
                    s = self.samples[i]
                    if s.key == key and s.received >= since and pred(s.json()):
                        return s
                start = len(self.samples)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(min(left, 0.5))

    def events(self, since: float = 0.0) -> list[dict[str, Any]]:
        return [s.json() for s in self.snapshot("events", since)]


def event_kind(kind: str) -> Callable[[Any], bool]:
    return lambda e: e.get("kind") == kind


def max_speed(state: dict[str, Any]) -> float:
    return float(np.max(np.abs(state["qd"])))


# -- processes ------------------------------------------------------------------------------


def _proc_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line with spaces) of every process we can read."""
    table: dict[int, tuple[int, str]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, UnicodeDecodeError):
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        table[int(entry)] = (ppid, cmd)
    return table


def cell_pids(root: int, cell_id: str) -> dict[int, str]:
    """The launcher's descendants and any process whose command line names this cell id."""
    table = _proc_table()
    marker = f'cell.id="{cell_id}"'
    out: dict[int, str] = {}
    frontier = [root]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, cmd) in table.items():
            if ppid == parent and pid not in out:
                out[pid] = cmd
                frontier.append(pid)
    for pid, (_ppid, cmd) in table.items():
        if marker in cmd and pid != os.getpid():
            out[pid] = cmd
    return out


def perception_pids(run: Run) -> list[int]:
    return [
        pid
        for pid, cmd in cell_pids(run.proc.pid, run.cell_id).items()
        if " cell.cli perception " in cmd and f'cell.id="{run.cell_id}"' in cmd
    ]


def kill_cell(run: Run) -> None:
    """SIGKILL the launcher and every process of this cell (by pid, found by this cell's id)."""
    pids = cell_pids(run.proc.pid, run.cell_id)
    if run.proc.poll() is None:
        pids[run.proc.pid] = "launcher"
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        run.proc.wait(timeout=10)


@dataclass
class Run:
    """A `cell run` in progress and the session watching it."""

    proc: subprocess.Popen[bytes]
    session: zenoh.Session
    recorder: Recorder
    cell_id: str
    endpoint: str
    tmp: Path
    started: float

    def key(self, suffix: str) -> str:
        return f"cell/{self.cell_id}/{suffix}"

    def put(self, suffix: str, obj: dict[str, Any]) -> None:
        self.session.put(self.key(suffix), json.dumps(obj).encode(), encoding="application/json")

    def log_tail(self) -> str:
        parts = []
        for name in ("launcher.out", "logs/control.log", "logs/perception.log", "logs/sim.log"):
            p = self.tmp / name
            if p.exists():
                parts.append(f"--- {name}\n{p.read_text(errors='replace')[-2500:]}")
        return "\n".join(parts)

    def finish(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """Wait (bounded) for the run to end with 0; the report and the final sim/truth."""
        left = RUN_TIMEOUT_S - (time.monotonic() - self.started)
        try:
            rc = self.proc.wait(timeout=max(left, 1.0))
        except subprocess.TimeoutExpired:
            pytest.fail(f"cell run still running after {RUN_TIMEOUT_S} s\n{self.log_tail()}")
        assert rc == 0, f"cell run failed ({rc})\n{self.log_tail()}"
        report = json.loads((self.tmp / "report.json").read_text())
        truth = json.loads((self.tmp / "truth.json").read_text())
        return report, truth


@contextlib.contextmanager
def cell_run(
    tmp: Path, calibration: Path, cell_id: str, keys: tuple[str, ...] | None
) -> Iterator[Run]:
    """Start `cell run` (bin mode, the seeded scene) and a session subscribed to its keys."""
    cell_id = f"{cell_id}-{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = cell_run_args(tmp, endpoint, calibration, f"cell.id={json.dumps(cell_id)}",
                         "placement.mode=bin", f"sim.pellets={PELLETS}", f"sim.seed={SEED}")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    with (tmp / "launcher.out").open("wb") as out:
        proc = subprocess.Popen(
            args, cwd=tmp, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
    started = time.monotonic()
    session: zenoh.Session | None = None
    run: Run | None = None
    try:
        session = open_session(BusSection(listen=[], connect=[endpoint]))
        prefix = f"cell/{cell_id}/"
        recorder = Recorder(prefix, keys)
        sub = session.declare_subscriber(f"{prefix}**", recorder)
        run = Run(proc, session, recorder, cell_id, endpoint, tmp, started)
        yield run
        sub.undeclare()
    finally:
        if run is not None:
            kill_cell(run)  # nothing is left after a clean run; after a failure, all of it
        elif proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if session is not None:
            session.close()


def check_all_in_bin(report: dict[str, Any], truth: dict[str, Any]) -> None:
    locations = [p["location"] for p in truth["pellets"]]
    assert locations == ["bin"] * PELLETS, locations
    assert report["placement"] == "bin"
    assert report["totals"]["placed"] == PELLETS, report["totals"]


# -- the tests ------------------------------------------------------------------------------


def test_perception_killed_mid_run(tmp_path: Path, calibration: Path) -> None:
    """SIGKILL the perception worker after the first placement: restarted, the job finishes."""
    with cell_run(tmp_path, calibration, "recovery-kill", ("events",)) as run:
        rec = run.recorder
        placed = rec.wait("events", event_kind("place.done"), FIRST_EVENT_TIMEOUT_S)
        assert placed is not None, f"no place.done\n{run.log_tail()}"

        workers = perception_pids(run)
        assert len(workers) == 1, (workers, cell_pids(run.proc.pid, run.cell_id))
        os.kill(workers[0], signal.SIGKILL)
        killed_at = time.monotonic()

        # the launcher notices within its 0.2 s poll and starts a new worker
        deadline = killed_at + 15.0
        restarted: list[int] = []
        while time.monotonic() < deadline:
            restarted = [p for p in perception_pids(run) if p != workers[0]]
            if restarted:
                break
            time.sleep(0.2)
        assert restarted, f"perception was not restarted\n{run.log_tail()}"

        report, truth = run.finish()
        check_all_in_bin(report, truth)

        after = rec.events(since=killed_at)
        kinds = [e["kind"] for e in after]
        # the cell noticed (a retry or an error) or carried straight on; either way the
        # pellets left at the kill were all placed after it
        assert {"retry", "error"} & set(kinds) or "place.done" in kinds, kinds
        assert "place.done" in kinds, kinds
        assert [e["kind"] for e in rec.events()].count("place.done") == PELLETS
        assert kinds[-1] == "done" and after[-1]["status"] == "SUCCESS", after[-1]
        perception_log = (tmp_path / "logs" / "perception.log").read_text(errors="replace")
        assert perception_log.count("perception worker 0 ready") == 2, perception_log[-2000:]


STOP_BOUND_S = 5.0  # a stop must not hang; the figure (~1 s) is in BENCHMARKS.md


def test_sigterm_mid_run_stops_every_process_and_writes_the_report(
    tmp_path: Path, calibration: Path
) -> None:
    """SIGTERM to `cell run` mid-pick: it stops its children, writes its report, exits."""
    with cell_run(tmp_path, calibration, "recovery-term", ("events",)) as run:
        picked = run.recorder.wait("events", event_kind("pick.done"), FIRST_EVENT_TIMEOUT_S)
        assert picked is not None, f"no pick.done\n{run.log_tail()}"
        children = cell_pids(run.proc.pid, run.cell_id)
        assert len(children) >= 3, children  # sim, perception, control
        t0 = time.monotonic()
        run.proc.send_signal(signal.SIGTERM)
        try:
            rc = run.proc.wait(timeout=STOP_BOUND_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"cell run still running {STOP_BOUND_S} s after SIGTERM\n{run.log_tail()}")
        print(f"\ncell run stopped {time.monotonic() - t0:.2f} s after SIGTERM (exit {rc})")
        assert rc != 0  # an interrupted run is no success
        assert not [pid for pid in children if Path(f"/proc/{pid}").exists()
                    and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()]
        report = json.loads((tmp_path / "report.json").read_text())
        assert report["totals"]["present"] >= 1 and report["pellets"], report["totals"]


def test_sim_killed_mid_run_comes_back_to_its_world(tmp_path: Path, calibration: Path) -> None:
    """SIGKILL the sim after the first placement: restarted on its saved world, nothing lost."""
    with cell_run(tmp_path, calibration, "recovery-sim", ("events",)) as run:
        rec = run.recorder
        placed = rec.wait("events", event_kind("place.done"), FIRST_EVENT_TIMEOUT_S)
        assert placed is not None, f"no place.done\n{run.log_tail()}"
        sims = [pid for pid, cmd in cell_pids(run.proc.pid, run.cell_id).items()
                if " cell.cli sim " in cmd]
        assert len(sims) == 1, sims
        os.kill(sims[0], signal.SIGKILL)
        report, truth = run.finish()
        # the restarted sim has the placed pellet in the bin, not a fresh scene of five
        check_all_in_bin(report, truth)
        sim_log = (tmp_path / "logs" / "sim.log").read_text(errors="replace")
        assert "restored the world of" in sim_log, sim_log[-2000:]
        assert [e["kind"] for e in rec.events()].count("place.done") == PELLETS


def test_estop_mid_move(tmp_path: Path, calibration: Path) -> None:
    """E-stop while the arm moves fast: halted tree, braked to rest, still; resumes after."""
    keys = ("events", "robot/state", "tree/snapshot")
    with cell_run(tmp_path, calibration, "recovery-estop", keys) as run:
        rec = run.recorder
        started = rec.wait("events", event_kind("pick.started"), FIRST_EVENT_TIMEOUT_S)
        assert started is not None, f"no pick.started\n{run.log_tail()}"
        fast = rec.wait(
            "robot/state",
            lambda s: s["mode"] == "moving" and max_speed(s) > 0.3,
            60.0,
            since=started.received,
        )
        assert fast is not None, f"no fast motion after pick.started\n{run.log_tail()}"

        run.put("robot/estop", {"engaged": True, "reason": "test"})
        engaged_at = time.monotonic()
        deadline = engaged_at + ESTOP_REACTION_S

        halted = rec.wait(
            "tree/snapshot", lambda s: s["halted"] is True, deadline - time.monotonic(),
            since=engaged_at,
        )  # fmt: skip
        first_estop = rec.wait(
            "robot/state", lambda s: s["mode"] == "estop", deadline - time.monotonic(),
            since=engaged_at,
        )  # fmt: skip
        rest = rec.wait(
            "robot/state",
            lambda s: s["mode"] == "estop" and max_speed(s) < REST_QD,
            deadline - time.monotonic(),
            since=engaged_at,
        )
        assert time.monotonic() <= deadline + 0.1
        assert halted is not None, "no tree/snapshot with halted: true within 2 s"
        assert first_estop is not None, "robot/state never showed mode estop within 2 s"
        assert rest is not None, "the joints did not come to rest within 2 s"
        # in sim time: from the last state before the e-stop to the first at rest
        states = rec.snapshot("robot/state")
        before = [s.json() for s in states if s.received < engaged_at]
        t0 = before[-1]["stamp"] if before else first_estop.json()["stamp"]
        braking = rest.json()["stamp"] - t0
        assert 0.0 <= braking <= ESTOP_REST_SIM_S, f"braked to rest in {braking:.3f} s sim"
        # the e-stop came during the motion, not after it: the arm had to brake
        assert max_speed(first_estop.json()) > 0.05, first_estop.json()["qd"]

        time.sleep(HOLD_S)
        held = rec.snapshot("robot/state", since=rest.received)
        assert held, "no robot/state while the e-stop was engaged"
        q_rest = np.asarray(rest.json()["q"])
        for s in held:
            state = s.json()
            assert state["mode"] == "estop", state["mode"]
            assert max_speed(state) < REST_QD, state["qd"]
            assert float(np.max(np.abs(np.asarray(state["q"]) - q_rest))) < 1e-3, state["q"]
        for s in rec.snapshot("tree/snapshot", since=halted.received):
            assert s.json()["halted"] is True, "the tree resumed while the e-stop was engaged"

        run.put("robot/estop", {"engaged": False})
        released_at = time.monotonic()
        resumed = rec.wait("events", event_kind("resume"), 5.0, since=released_at)
        assert resumed is not None, "no resume event after the release"
        unhalted = rec.wait("tree/snapshot", lambda s: s["halted"] is False, 5.0, released_at)
        assert unhalted is not None, "no tree/snapshot with halted: false after the release"

        report, truth = run.finish()
        check_all_in_bin(report, truth)
        events = rec.events()
        kinds = [e["kind"] for e in events]
        assert kinds.count("estop") == 1 and kinds.count("resume") == 1, kinds
        assert kinds.index("estop") < kinds.index("resume")
        assert kinds[-1] == "done" and events[-1]["status"] == "SUCCESS", events[-1]


SNAPSHOT_STATUSES = {"INVALID", "RUNNING", "SUCCESS", "FAILURE"}
ROBOT_MODES = {"idle", "moving", "estop", "fault"}


def check_node(node: dict[str, Any]) -> None:
    for key in ("name", "type", "status"):
        assert isinstance(node[key], str), (key, node)
    assert node["status"] in SNAPSHOT_STATUSES, node
    for child in node.get("children", []):
        check_node(child)


def check_sample(s: Sample) -> None:
    """One sample against docs/bus.md."""
    if s.key in ("camera/image", "perception/overlay"):
        with pytest.raises(ValueError):
            json.loads(s.payload)  # binary, not JSON
        if s.key == "camera/image":
            assert s.attachment is not None
            header = json.loads(s.attachment)
            assert header["encoding"] == "rgb8"
            assert len(s.payload) == header["width"] * header["height"] * 3
        else:
            assert s.payload.startswith(b"\x89PNG\r\n\x1a\n")
            img = cv2.imdecode(np.frombuffer(s.payload, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.ndim == 3 and img.size > 0
        return
    data = s.json()
    assert isinstance(data, dict), (s.key, data)
    if s.key == "tree/snapshot":
        assert isinstance(data["tick"], int)
        assert data["status"] in SNAPSHOT_STATUSES
        assert isinstance(data["halted"], bool)
        assert isinstance(data["text"], str) and data["text"]
        tree = data["tree"]
        check_node(tree)
        assert isinstance(tree["children"], list) and tree["children"], tree
    elif s.key == "events":
        assert isinstance(data["stamp"], float | int)
        assert isinstance(data["kind"], str) and data["kind"]
    elif s.key == "metrics":
        for key in ("present", "placed", "failed", "skipped"):
            assert isinstance(data[key], int), (key, data)
        for key in ("sim_time_s", "wall_time_s"):
            assert isinstance(data[key], float | int), (key, data)
    elif s.key == "robot/state":
        assert isinstance(data["stamp"], float | int)
        for key in ("q", "qd"):
            assert len(data[key]) == 7, (key, data)
        assert len(data["tcp"]) == 7
        assert {"width", "holding"} <= set(data["gripper"])
        assert data["mode"] in ROBOT_MODES


def test_monitor_whole_run(tmp_path: Path, calibration: Path) -> None:
    """Everything under cell/<id>/** during a run follows the contract and adds up."""
    with cell_run(tmp_path, calibration, "recovery-monitor", None) as run:
        report, truth = run.finish()
        time.sleep(0.3)  # the last samples are in flight when the launcher exits
        samples = run.recorder.snapshot()
    check_all_in_bin(report, truth)

    by_key: dict[str, list[Sample]] = {}
    for s in samples:
        by_key.setdefault(s.key, []).append(s)
    for key in ("tree/snapshot", "events", "metrics", "robot/state", "camera/image",
                "perception/overlay"):  # fmt: skip
        assert by_key.get(key), f"nothing on {key}; got {sorted(by_key)}"
    for s in samples:
        check_sample(s)

    events = [s.json() for s in by_key["events"]]
    placed = report["totals"]["placed"]
    assert sum(e["kind"] == "place.done" for e in events) == placed, [e["kind"] for e in events]
    assert by_key["metrics"][-1].json()["placed"] == placed
    done = [e for e in events if e["kind"] == "done"]
    assert len(done) == 1 and done[0]["status"] == "SUCCESS", done
    assert events[-1]["kind"] == "done"
    snapshots = [s.json() for s in by_key["tree/snapshot"]]
    assert snapshots[-1]["status"] == "SUCCESS"
    assert not any(s["halted"] for s in snapshots)


def test_a_pellet_in_hand_at_start_is_set_down_not_dropped(
    tmp_path: Path, calibration: Path
) -> None:
    """A controller that starts with a pellet in the gripper sets it down, then clears all."""
    from cell.bus.client import request_json
    from cell.vision.evaluate import true_yaw
    from tests.e2e.conftest import run_control, start_cell, start_peer, stop_cell

    cell = start_cell(tmp_path, "sim", f"sim.pellets={PELLETS}", f"sim.seed={SEED}",
                      cell_id=f"setdown-{os.getpid()}")
    try:
        def ask(suffix: str, body: dict[str, Any]) -> dict[str, Any]:
            reply = request_json(cell.session, cell.key(suffix), body, timeout=60)
            assert reply.get("ok"), (suffix, body, reply)
            return reply

        # grip one pellet (a standing one at its top, a sleeping one across) and lift it
        pellets = ask("sim/truth", {})["pellets"]
        p = next(q for q in pellets if q["state"] in ("standing", "sleeping"))
        x, y, _ = p["position"]
        yaw = 0.0 if p["state"] == "standing" else true_yaw(p["quat"])
        z = 0.027 if p["state"] == "standing" else 0.01
        quat = [math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0]  # tool down, x at yaw
        ask("robot/gripper", {"command": "open", "width": 0.04})
        ask("robot/move", {"pose": [x, y, 0.1, *quat]})
        ask("robot/move", {"pose": [x, y, z, *quat], "linear": True, "speed": 0.3})
        assert ask("robot/gripper", {"command": "close"})["holding"]
        ask("robot/move", {"pose": [x, y, 0.2, *quat], "linear": True})
        assert [q["location"] for q in ask("sim/truth", {})["pellets"]].count("gripper") == 1

        start_peer(cell, tmp_path, "perception",
                   "--set", f"perception.calibration_path={json.dumps(str(calibration))}")
        events = run_control(cell, tmp_path, calibration, "placement.mode=bin",
                             timeout=RUN_TIMEOUT_S)
        kinds = [e["kind"] for e in events]
        assert kinds.count("set_down") == 1, kinds
        # set down before any pick, and never dropped: every pellet ends in the bin
        assert kinds.index("set_down") < kinds.index("pick.started")
        truth = ask("sim/truth", {})
        assert [q["location"] for q in truth["pellets"]] == ["bin"] * PELLETS
        report = json.loads((tmp_path / "report.json").read_text())
        assert report["totals"]["placed"] == PELLETS, report["totals"]
    finally:
        stop_cell(cell)
