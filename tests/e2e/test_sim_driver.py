"""`cell sim` as a separate process, driven over Zenoh from this test process only."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.bus.client import request, request_json
from cell.bus.codec import decode_object, encode
from cell.config import load_config
from tests.e2e.conftest import ROOT, Cell, free_port
from tests.fuzz import LIVE_EXAMPLES, Tally, all_finite, bodies, rss_kib

pytestmark = pytest.mark.e2e

CFG = load_config()
VMAX = np.array(CFG.robot.max_velocity)
AMAX = np.array(CFG.robot.max_acceleration)
JMAX = np.array(CFG.robot.max_jerk)
HOME = CFG.robot.home


def move(cell: Cell, timeout: float = 60.0, **req: Any) -> dict[str, Any]:
    return request_json(cell.session, cell.key("robot/move"), req, timeout=timeout)


def grip(cell: Cell, command: str, **kw: Any) -> dict[str, Any]:
    return request_json(cell.session, cell.key("robot/gripper"), {"command": command, **kw})


def truth(cell: Cell) -> dict[str, Any]:
    return request_json(cell.session, cell.key("sim/truth"), {})


def reset(cell: Cell, seed: int, pellets: int) -> dict[str, Any]:
    return request_json(cell.session, cell.key("sim/reset"), {"seed": seed, "pellets": pellets})


class StateLog:
    """Collects robot/state samples in the background."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        import json

        state = json.loads(sample.payload.to_bytes())
        state["_arrived"] = time.monotonic()  # this process's wall clock at arrival
        with self._lock:
            self.samples.append(state)

    def wait_for(self, test: Any, timeout: float) -> list[dict[str, Any]]:
        """The samples so far, once `test(samples)` holds (fails the test past `timeout`)."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                samples = list(self.samples)
            if test(samples):
                return samples
            assert time.monotonic() < deadline, f"condition not met in {timeout} s"
            time.sleep(0.01)

    def take(self) -> list[dict[str, Any]]:
        with self._lock:
            out, self.samples = self.samples, []
        return out

    def close(self) -> None:
        self._sub.undeclare()


def tool_down(yaw: float) -> list[float]:
    """Quaternion of a TCP pointing straight down, its x axis at `yaw` about +z."""
    # R = Rz(yaw) @ Rx(pi)
    half = yaw / 2
    return [math.cos(half), math.sin(half), 0.0, 0.0]


def check_limits(traj: dict[str, list[Any]], speed: float = 1.0) -> None:
    t = np.asarray(traj["t"])
    q = np.asarray(traj["q"])
    qd, qdd = np.asarray(traj["qd"]), np.asarray(traj["qdd"])
    dt = float(np.median(np.diff(t)))
    tol = 1.0 + 1e-3
    assert np.all(np.abs(qd) <= VMAX * speed * tol + 1e-9)
    assert np.all(np.abs(qdd) <= AMAX * speed**2 * tol + 1e-9)
    # finite differences of the sampled positions: the samples themselves obey the limits
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(qdd, axis=0) / dt
    assert np.all(np.abs(v) <= VMAX * speed * tol + 1e-6)
    assert np.all(np.abs(a) <= AMAX * speed**2 * tol + 1e-3)
    assert np.all(np.abs(j) <= JMAX * speed**3 * tol + 1e-2)


def test_driver_liveliness_and_state(sim_cell: Cell) -> None:
    replies = list(sim_cell.session.liveliness().get(sim_cell.key("alive/**"), timeout=2.0))
    keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
    assert sim_cell.key("alive/driver") in keys
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    deadline = time.monotonic() + 5
    while not log.samples and time.monotonic() < deadline:
        time.sleep(0.05)
    log.close()
    state = log.take()[0]
    assert len(state["q"]) == 7 and len(state["tcp"]) == 7 and state["mode"] == "idle"


def test_joint_moves_converge_within_limits(sim_cell: Cell) -> None:
    targets = [
        [0.3, 0.5, -0.2, -1.4, 0.2, 1.1, 0.4],
        [-0.4, 0.2, 0.3, -1.9, -0.3, 0.9, -0.6],
        HOME,
    ]
    for speed, target in zip([1.0, 0.5, 1.0], targets, strict=True):
        reply = move(sim_cell, joints=target, speed=speed, record=True)
        assert reply["ok"], reply
        assert np.max(np.abs(np.subtract(reply["state"]["q"], target))) < 1e-3
        check_limits(reply["trajectory"], speed)
        assert reply["duration"] > 0


def test_linear_move_stays_on_line(sim_cell: Cell) -> None:
    a = np.array([0.0, -0.08, 0.12])
    b = np.array([0.0, 0.10, 0.12])
    quat = tool_down(0.0)
    assert move(sim_cell, pose=[*a, *quat])["ok"]
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    reply = move(sim_cell, pose=[*b, *quat], linear=True, record=True)
    time.sleep(0.2)
    log.close()
    assert reply["ok"], reply
    check_limits(reply["trajectory"])
    pts = np.array([s["tcp"][:3] for s in log.take()])
    assert len(pts) >= 10
    u = (b - a) / np.linalg.norm(b - a)
    rel = pts - a
    dev = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    assert dev.max() < 1e-3, f"max deviation {dev.max() * 1e3:.2f} mm"
    assert np.linalg.norm(np.asarray(reply["state"]["tcp"][:3]) - b) < 1e-3


def test_a_move_with_then_passes_through_without_stopping(sim_cell: Cell) -> None:
    # over the bare table beside the tray: nothing is touched
    above = [-0.05, -0.19, 0.10, *tool_down(0.4)]
    down_ = [-0.05, -0.19, 0.03, *tool_down(0.4)]
    assert move(sim_cell, joints=HOME)["ok"]
    apart = move(sim_cell, pose=above)["duration"] + move(sim_cell, pose=down_, linear=True)[
        "duration"]
    assert move(sim_cell, joints=HOME)["ok"]
    reply = move(sim_cell, pose=above, then=[{"pose": down_, "linear": True}], record=True)
    assert reply["ok"], reply
    assert reply["duration"] < apart - 0.05
    assert reply["min_duration"] > reply["duration"] - 0.05  # the stops' fastest, both moves
    check_limits(reply["trajectory"])
    assert np.linalg.norm(np.asarray(reply["state"]["tcp"][:3]) - down_[:3]) < 1e-3
    speeds = np.abs(np.asarray(reply["trajectory"]["qd"])).max(axis=1)
    assert speeds[len(speeds) // 4:-len(speeds) // 4].min() > 1e-3  # no stop on the way


def _isolated(t: dict[str, Any], state: str) -> dict[str, Any] | None:
    for pel in t["pellets"]:
        if pel["state"] == state and not pel["touching"] and pel["location"] == "pick_area":
            x, y = pel["position"][:2]
            if abs(x) < 0.09 and abs(y) < 0.09:
                return pel
    return None


def _axis_yaw(quat: list[float]) -> float:
    x, y, z, w = quat
    # pellet axis = body z axis
    ax = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    return math.atan2(ax[1], ax[0])


def _pick_and_carry(cell: Cell, pel: dict[str, Any]) -> None:
    pos = np.asarray(pel["position"])
    yaw = _axis_yaw(pel["quat"]) if pel["state"] == "sleeping" else 0.0
    quat = tool_down(yaw)
    grasp_z = pos[2] if pel["state"] == "sleeping" else pos[2] + 0.005
    assert grip(cell, "open")["ok"]
    assert move(cell, pose=[pos[0], pos[1], grasp_z + 0.10, *quat])["ok"]
    assert move(cell, pose=[pos[0], pos[1], grasp_z, *quat], linear=True, speed=0.5)["ok"]
    closed = grip(cell, "close", force=30.0)
    assert closed["ok"] and closed["holding"], closed
    up = move(cell, pose=[pos[0], pos[1], grasp_z + 0.12, *quat], linear=True, speed=0.5)
    assert up["ok"], up
    mid = next(p for p in truth(cell)["pellets"] if p["id"] == pel["id"])
    assert mid["position"][2] - pos[2] >= 0.05
    assert mid["location"] == "gripper"
    dest = [pos[0] - 0.2, pos[1] + 0.23, grasp_z + 0.12]
    assert np.linalg.norm(np.subtract(dest, [pos[0], pos[1], grasp_z + 0.12])) >= 0.3 - 1e-9
    assert move(cell, pose=[*dest, *quat])["ok"]
    after = next(p for p in truth(cell)["pellets"] if p["id"] == pel["id"])
    assert after["location"] == "gripper", after
    assert np.linalg.norm(np.subtract(after["position"][:2], dest[:2])) < 0.03
    assert after["position"][2] - pos[2] >= 0.05
    assert grip(cell, "open")["ok"]
    assert move(cell, joints=HOME)["ok"]


@pytest.mark.parametrize("state", ["standing", "sleeping"])
def test_physical_pick(sim_cell: Cell, state: str) -> None:
    for seed in range(40):
        reset(sim_cell, seed, 3)
        pel = _isolated(truth(sim_cell), state)
        if pel is not None:
            break
    else:
        pytest.fail(f"no seed gave an isolated {state} pellet")
    _pick_and_carry(sim_cell, pel)


def test_estop_brakes_and_blocks(sim_cell: Cell) -> None:
    assert move(sim_cell, joints=[-1.2, 0.3, 0, -1.6, 0, 1.2, 0])["ok"]
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    replies = sim_cell.session.get(
        sim_cell.key("robot/move"),
        payload=encode({"joints": [1.0, 0.5, 0.0, -1.4, 0.0, 1.2, 0.5]}),
        timeout=30.0,
    )
    deadline = time.monotonic() + 20
    fast = False
    while time.monotonic() < deadline and not fast:
        fast = any(np.max(np.abs(s["qd"])) > 0.5 for s in log.samples)
        time.sleep(0.001)
    assert fast, "the arm never got going"
    sim_cell.session.put(sim_cell.key("robot/estop"), encode({"engaged": True, "reason": "test"}))
    reply = next(iter(replies))

    body = json.loads(reply.ok.payload.to_bytes())
    assert body["ok"] is False and body["error"]["code"] == "estop"
    def first_estop(states: list[dict[str, Any]]) -> dict[str, Any] | None:
        return next((s for s in states if s["mode"] == "estop"), None)

    # the clock runs on while the arm is held: wait for a sample 0.5 s of sim time later
    states = log.wait_for(lambda ss: (e := first_estop(ss)) is not None
                          and ss[-1]["stamp"] >= e["stamp"] + 0.5, timeout=20.0)
    log.close()
    engaged = first_estop(states)
    assert engaged is not None
    stopped = next(
        s for s in states if s["stamp"] >= engaged["stamp"] and np.max(np.abs(s["qd"])) < 1e-2
    )
    assert stopped["stamp"] - engaged["stamp"] <= 0.5
    held = [s for s in states if s["stamp"] >= engaged["stamp"] + 0.5]
    assert held and all(np.max(np.abs(s["qd"])) < 1e-3 for s in held)  # a standstill
    refused = move(sim_cell, joints=HOME)
    assert refused["ok"] is False and refused["error"]["code"] == "estop"
    refused = grip(sim_cell, "open")
    assert refused["ok"] is False and refused["error"]["code"] == "estop"
    sim_cell.session.put(sim_cell.key("robot/estop"), encode({"engaged": False}))
    time.sleep(0.2)
    assert move(sim_cell, joints=HOME)["ok"]


@pytest.mark.parametrize("speed", [5e-5, 0.05])
def test_the_estop_is_live_while_a_slow_move_is_planned(sim_cell: Cell, speed: float) -> None:
    # 5e-5: a motion of hours, refused up front (out_of_range); 0.05: a 27 s straight line
    # whose planning takes the driver ~0.5 s: the e-stop put right after it refuses it
    # while it plans (or brakes it, had it started): either way the arm is at rest in 0.5 s
    start = move(sim_cell, pose=[0.1, -0.2, 0.3, *tool_down(0.0)])
    assert start["ok"], start
    sim_cell.session.put(sim_cell.key("robot/estop"), encode({"engaged": False}))
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    replies = sim_cell.session.get(
        sim_cell.key("robot/move"),
        payload=encode({"pose": [-0.1, 0.25, 0.25, *tool_down(1.0)], "linear": True,
                        "speed": speed}), timeout=60.0)
    t0 = time.monotonic()
    sim_cell.session.put(sim_cell.key("robot/estop"), encode({"engaged": True, "reason": "t"}))
    body = json.loads(next(iter(replies)).ok.payload.to_bytes())
    answered = time.monotonic() - t0
    assert body["ok"] is False, body
    # the e-stop may reach the driver before the move (refused as e-stopped) or after it
    assert body["error"]["code"] in ({"out_of_range", "estop"} if speed < 1e-3 else {"estop"})
    assert answered < 5.0, answered  # never waits for the plan of a long motion
    states = log.wait_for(lambda ss: any(x["mode"] == "estop" for x in ss), timeout=10.0)
    engaged = next(x for x in states if x["mode"] == "estop")
    later = log.wait_for(lambda ss: ss[-1]["stamp"] >= engaged["stamp"] + 0.5, timeout=10.0)
    log.close()
    assert all(np.max(np.abs(x["qd"])) < 1e-2 for x in later
               if x["stamp"] >= engaged["stamp"] + 0.5)
    print(f"\nspeed {speed}: answered {answered:.3f} s after the e-stop: {body['error']['code']}")
    sim_cell.session.put(sim_cell.key("robot/estop"), encode({"engaged": False}))
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    log.wait_for(lambda ss: any(x["mode"] != "estop" for x in ss), timeout=10.0)
    log.close()
    assert move(sim_cell, joints=HOME)["ok"]


def test_the_idle_clock_keeps_wall_time(sim_cell: Cell) -> None:
    # between actions the sim steps in step with the wall clock, the arm at rest: what the
    # controller spends perceiving and planning is in the robot's time too
    assert move(sim_cell, joints=HOME)["ok"]
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    states = log.wait_for(lambda ss: len(ss) >= 2 and ss[-1]["_arrived"] - ss[0]["_arrived"] >= 2.5,
                          timeout=20.0)
    log.close()
    first, last = states[0], states[-1]
    ratio = (last["stamp"] - first["stamp"]) / (last["_arrived"] - first["_arrived"])
    assert 0.7 < ratio < 1.3, ratio
    assert all(s["mode"] == "idle" and np.max(np.abs(s["qd"])) < 1e-3 for s in states)


def test_a_capture_costs_the_camera_frame_time_not_the_render_time(sim_cell: Cell) -> None:
    # rendering a synthetic frame is the simulator's work: the clock steps the camera's
    # exposure and read-out (camera.frame_time_s) and skips the renderer's own time
    assert move(sim_cell, joints=HOME)["ok"]
    log = StateLog(sim_cell.session, sim_cell.key("robot/state"))
    raw = request(sim_cell.session, sim_cell.key("camera/capture"), timeout=30.0)
    assert raw.attachment is not None
    shot = decode_object(raw.attachment)["stamp"]
    states = log.wait_for(lambda ss: any(s["stamp"] > shot for s in ss), timeout=20.0)
    log.close()
    after = next(s["stamp"] for s in states if s["stamp"] > shot)  # published before the reply
    dt = 1.0 / CFG.sim.physics_hz
    assert after - shot == pytest.approx(round(CFG.camera.frame_time_s / dt) * dt, abs=1e-6)


BAD_MOVES: list[tuple[bytes, str]] = [
    (b"", "malformed"),
    (b"not json", "malformed"),
    (b"[1, 2, 3]", "malformed"),
    (b'{"joints": [0, 0, 0, NaN, 0, 0, 0]}', "malformed"),
    (b'{"joints": [0, 0, 0, 0, 0, 0]}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "sped": 1}', "unknown_field"),
    (b'{"speed": 0.5}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "pose": [0, 0, 0.2, 1, 0, 0, 0]}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "speed": 0}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "speed": 1.5}', "invalid"),
    (b'{"joints": ["a", 0, 0, -1, 0, 1, 0]}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 3.5]}', "out_of_limits"),
    (b'{"joints": [0, 2.5, 0, -1, 0, 1, 0]}', "out_of_limits"),
    (b'{"pose": [0, 0, 0.2, 0.5, 0.5, 0, 0]}', "invalid"),
    (b'{"pose": [0.1, 0.1, -0.1, 1, 0, 0, 0]}', "outside_workspace"),
    (b'{"pose": [0.58, 0.58, 0.05, 1, 0, 0, 0]}', "unreachable"),
    (b'{"joints": [0, 0.5, 0, -2.09, 0, -2.09, 0]}', "self_collision"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "linear": true}', "invalid"),
    (b'{"pose": [0.1, 0.1, 0.2, 1, 0, 0, 0], "linear": true, "near_home": true}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "near_home": true}', "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "then": [{"speed": 0.5}]}', "invalid"),
    (b'{"joints": [0.5, 0.35, 0, -1.6, 0, 1.2, 0], "speed": 5e-05}', "out_of_range"),
    (b'{"joints": ["0", 0, 0, -1, 0, 1, 0]}', "invalid"),
    (b'[' * 50000 + b']' * 50000, "malformed"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "then": {"joints": [0, 0, 0, -1, 0, 1, 0]}}',
     "invalid"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "then": [{"pose": [0.1, 0.1, -0.1, 1, 0, 0, 0]}]}',
     "outside_workspace"),
    (b'{"joints": [0, 0, 0, -1, 0, 1, 0], "then": [{"joints": [0, 0, 0, -1, 0, 1, 0]}, '
     b'{"joints": [0, 0, 0, -1, 0, 1, 0]}, {"joints": [0, 0, 0, -1, 0, 1, 0]}, '
     b'{"joints": [0, 0, 0, -1, 0, 1, 0]}, {"joints": [0, 0, 0, -1, 0, 1, 0]}, '
     b'{"joints": [0, 0, 0, -1, 0, 1, 0]}, {"joints": [0, 0, 0, -1, 0, 1, 0]}, '
     b'{"joints": [0, 0, 0, -1, 0, 1, 0]}, {"joints": [0, 0, 0, -1, 0, 1, 0]}]}', "invalid"),
]
BAD_GRIPPER: list[tuple[bytes, str]] = [
    (b'{"command": "squeeze"}', "invalid"),
    (b'{"command": "close", "force": -5}', "invalid"),
    (b'{"command": "close", "force": 5000}', "out_of_range"),
    (b'{"command": "close", "force": "30"}', "invalid"),
    (b"{}", "missing_field"),
]
BAD_RESET: list[tuple[bytes, str]] = [
    (b'{"seed": -1}', "invalid"),
    (b'{"seed": 1, "pellets": 1000}', "invalid"),
    (b'{"seed": "1"}', "invalid"),
]


def test_bad_requests_get_structured_errors(sim_cell: Cell) -> None:

    assert move(sim_cell, joints=HOME)["ok"]
    before = truth(sim_cell)
    cases = (
        [("robot/move", p, c) for p, c in BAD_MOVES]
        + [("robot/gripper", p, c) for p, c in BAD_GRIPPER]
        + [("sim/reset", p, c) for p, c in BAD_RESET]
    )
    for suffix, payload, code in cases:
        raw = request(sim_cell.session, sim_cell.key(suffix), payload or None, timeout=10)
        body = json.loads(raw.payload)
        assert body["ok"] is False, (suffix, payload, body)
        assert body["error"]["code"] == code, (suffix, payload, body)
        assert body["error"]["message"]
    after = truth(sim_cell)
    # the clock runs on while idle: the held joints move by servo noise and the last of
    # the settling after the move home (~1e-6 rad), far below anything one of these
    # requests would have moved (each at least 0.5 rad; the settle tolerance is 2e-4 rad)
    assert np.allclose(before["robot"]["q"], after["robot"]["q"], atol=1e-4)
    for p0, p1 in zip(before["pellets"], after["pellets"], strict=True):
        assert np.allclose(p0["position"], p1["position"], atol=1e-9)
    # a good request is still served
    assert move(sim_cell, joints=HOME)["ok"]


def test_two_moves_at_once_one_runs_the_other_is_busy(sim_cell: Cell) -> None:
    assert move(sim_cell, joints=HOME)["ok"]
    key = sim_cell.key("robot/move")
    bodies = [encode({"pose": [0.02, 0.0, 0.25, *tool_down(0.0)]}),
              encode({"pose": [-0.02, 0.0, 0.25, *tool_down(0.0)]})]
    pending = [sim_cell.session.get(key, payload=b, timeout=60.0) for b in bodies]
    answers = []
    for replies in pending:
        for reply in replies:
            assert reply.ok is not None, reply
            answers.append(decode_object(reply.ok.payload.to_bytes()))
    oks = [a for a in answers if a.get("ok")]
    busy = [a for a in answers if not a.get("ok")]
    assert len(oks) == 1 and len(busy) == 1, answers
    assert busy[0]["error"]["code"] == "busy"


def test_a_second_driver_for_the_same_cell_refuses_to_start(sim_cell: Cell) -> None:
    sets = {"cell.id": json.dumps(sim_cell.cell_id),
            "bus.listen": json.dumps([f"tcp/127.0.0.1:{free_port()}"]),
            "bus.connect": json.dumps([sim_cell.endpoint]), "sim.pellets": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "cell.cli", "sim", *[a for k, v in sets.items()
                                                    for a in ("--set", f"{k}={v}")]],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "already on the bus" in proc.stderr
    assert move(sim_cell, joints=HOME)["ok"]  # the first one serves on


DRIVER_CODES = {"malformed", "unknown_field", "missing_field", "invalid", "out_of_range",
                "too_large", "out_of_limits", "outside_workspace", "unreachable",
                "self_collision", "estop", "busy"}
FUZZED = {  # key: a valid body the fuzz mutates
    "robot/move": {"pose": [0.0, 0.0, 0.3, *tool_down(0.0)], "speed": 0.8},
    "robot/gripper": {"command": "open", "width": 0.04},
    "sim/reset": {"seed": 1, "pellets": 4},
    "sim/truth": {},
    "camera/capture": {},
}


@pytest.fixture(scope="module")
def tally(sim_cell: Cell) -> Iterator[Tally]:
    # warm: a frame rendered, a move and a reset done
    request(sim_cell.session, sim_cell.key("camera/capture"))
    assert move(sim_cell, joints=HOME)["ok"] and reset(sim_cell, 1, 4)["ok"]
    t = Tally(rss_kib(sim_cell.proc.pid))
    yield t
    print("\ndriver fuzz:\n" + t.summary())


@settings(max_examples=LIVE_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(key=st.sampled_from(list(FUZZED)), data=st.data(),
       attachment=st.none() | st.binary(max_size=64), estop=st.none() | bodies({"engaged": False}))
def test_the_driver_answers_anything_and_serves_on(
    sim_cell: Cell, tally: Tally, key: str, data: st.DataObject, attachment: bytes | None,
    estop: bytes | None,
) -> None:
    payload = data.draw(bodies(FUZZED[key]))
    if estop is not None:  # anything on the e-stop topic too
        sim_cell.session.put(sim_cell.key("robot/estop"), estop)
    raw = request(sim_cell.session, sim_cell.key(key), payload or None, attachment, timeout=60)
    if key == "camera/capture" and raw.attachment is not None:  # a frame: pixels + header
        header = decode_object(raw.attachment)
        assert len(raw.payload) == header["width"] * header["height"] * 3
        tally.codes[(key, "ok")] += 1
        return
    body = tally.reply(key, raw.payload, DRIVER_CODES)
    if body.get("ok"):
        assert all_finite(body), body


def test_after_the_fuzz_the_driver_is_whole(sim_cell: Cell, tally: Tally) -> None:
    # (runs after the fuzz above: pytest keeps a module's order)
    rss = rss_kib(sim_cell.proc.pid)
    print(f"\nsim RSS before the fuzz {tally.rss_before >> 10} MiB, after {rss >> 10} MiB")
    assert rss < 1.25 * tally.rss_before, (tally.rss_before, rss)
    sim_cell.session.put(sim_cell.key("robot/estop"), encode({"engaged": False}))
    StateLog(sim_cell.session, sim_cell.key("robot/state")).wait_for(
        lambda s: any(x["mode"] != "estop" for x in s), timeout=10)
    assert sim_cell.proc.poll() is None
    assert move(sim_cell, joints=HOME)["ok"]
    assert reset(sim_cell, 1, 4)["ok"]


def test_captures_whose_requesters_gave_up_are_not_rendered(tmp_path: Any) -> None:
    # 20 captures at once; the driver renders one at a time and refuses those that waited
    # longer than camera.max_wait_s (0.2 s here): every request gets an answer, few frames
    from tests.e2e.conftest import start_cell, stop_cell

    cell = start_cell(tmp_path, "sim", "sim.pellets=1", "camera.max_wait_s=0.2",
                      cell_id=f"cap-{os.getpid()}")
    try:
        frames: list[int] = []
        sub = cell.session.declare_subscriber(cell.key("camera/image"),
                                              lambda s: frames.append(len(s.payload)))
        key = cell.key("camera/capture")
        pending = [cell.session.get(key, timeout=30.0) for _ in range(20)]
        rendered = refused = 0
        for replies in pending:
            got = list(replies)
            assert len(got) == 1 and got[0].ok is not None, got
            reply = got[0].ok
            if reply.attachment is not None:
                rendered += 1
            else:
                body = decode_object(reply.payload.to_bytes())
                assert body["error"]["code"] == "busy", body
                refused += 1
        assert rendered >= 1 and refused >= 1, (rendered, refused)
        # what was rendered is what was published (a little later): no frame for the refused
        deadline = time.monotonic() + 10
        while len(frames) < rendered and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(frames) == rendered, (frames, rendered)
        sub.undeclare()
    finally:
        stop_cell(cell)
