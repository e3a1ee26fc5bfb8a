"""`cell sim`: the simulated cell and its KUKA driver as one Zenoh peer (bus contract v1)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import zenoh

from cell.bus import keys
from cell.bus.codec import JSON, BusError, encode, error_reply
from cell.bus.messages import (
    EstopMessage,
    GripperRequest,
    MoveRequest,
    ResetRequest,
    frame_message,
    parse,
)
from cell.bus.session import open_session
from cell.config import CellConfig
from drivers.bullet.kinematics import mount_transform
from drivers.bullet.sim_kuka import SimKuka, load_kuka
from drivers.motion import MotionError, Samples
from sim import snapshot
from sim.render import intrinsics
from sim.truth import SIM_TRUTH
from sim.world import World

logger = logging.getLogger(__name__)

IDLE_STATE_PERIOD_S = 1.0
MAX_CATCH_UP_S = 1.0  # idle: at most this much sim time is stepped at once to catch up
POLL_EVERY_STEPS = 2
# the world snapshot (sim.state_path) while the arm moves and while idle; and after
# every action, reset and e-stop change
SNAPSHOT_EVERY_S = 0.25
IDLE_SNAPSHOT_EVERY_S = 1.0


ACTIONS = (keys.ROBOT_MOVE, keys.ROBOT_GRIPPER)  # requests that start an action: one at a time


@dataclass
class _Action:
    """A motion (being planned, or moving) or gripper action and the query waiting for its end."""

    kind: str  # "plan" (the motion's planning runs off the sim's thread), "move", "gripper"
    query: zenoh.Query
    record: bool = False
    started_sim: float = 0.0
    plan: Future[tuple[Samples, float]] | None = None
    stop_force: float | None = None  # N: a guarded motion


class SimPeer:
    """Serves robot/*, camera/*, sim/* of one cell from a PyBullet world.

    An action (a move, a gripper command) steps physics as fast as `sim.real_time_factor`
    lets it. Between actions the clock keeps time with the wall clock (`sim.idle_clock =
    "wall"`): the arm holds its pose while the controller perceives and plans, and that time
    is in the robot's stamps and every cycle time, as on a real cell.
    """

    def __init__(self, cfg: CellConfig, session: zenoh.Session) -> None:
        self.cfg = cfg
        self.session = session
        self.world = World(cfg, robot_loader=partial(load_kuka, cfg=cfg))
        self.robot = SimKuka(self.world, cfg)
        self.frame_id = 0
        self._snapshot_path = Path(cfg.sim.state_path) if cfg.sim.state_path else None
        self._last_snapshot = 0.0
        if self._snapshot_path is not None and self._snapshot_path.exists():
            snap = snapshot.load(self._snapshot_path)  # SnapshotError names the file
            self.world.restore(snap.seed, snap.sim_time, [q.model_dump() for q in snap.pellets])
            self.robot.restore(snap.robot.model_dump())
            self.frame_id = snap.frame_id
            logger.warning("restored the world of %s (t=%.2f s, %d pellets)",
                           self._snapshot_path, snap.sim_time, len(snap.pellets))
        else:
            self.world.reset()
            self.robot.on_reset()
        cam = cfg.camera
        self.K = intrinsics(cam.width, cam.height, cam.fov_deg, cam.supersample)
        self._k = partial(keys.key, cfg.cell.id)
        self._pending: deque[tuple[str, zenoh.Query, float]] = deque()  # + arrival (monotonic)
        # motions are planned on this thread, so the e-stop is read while a long one plans
        self._planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan")
        self._action: _Action | None = None
        self._last_state_wall = 0.0
        self._idle_since: float | None = None  # wall time the idle clock has stepped up to
        self._steps_since_state = 0
        self._state_every = max(1, int(round(cfg.sim.physics_hz / cfg.robot.state_rate_hz)))
        # with the clock running while idle, its stamps are worth the full rate (the
        # controller times its stages by them); a frozen clock has news only at 1 Hz
        self._idle_state_period = (
            1.0 / cfg.robot.state_rate_hz if cfg.sim.idle_clock == "wall" else IDLE_STATE_PERIOD_S
        )
        # complete: this peer answers every key under them, so a get that wants one
        # complete answer (robot/move, camera/capture) comes here and not to a stranger
        self._queryables = {
            name: session.declare_queryable(self._k(name), complete=True)
            for name in (
                keys.ROBOT_MOVE,
                keys.ROBOT_GRIPPER,
                keys.CAMERA_CAPTURE,
                SIM_TRUTH,
                keys.SIM_RESET,
            )
        }
        self._estop_sub = session.declare_subscriber(self._k(keys.ROBOT_ESTOP))
        # with TLS on, only the control role may put here (cell.bus.security): the release
        self._release_sub = session.declare_subscriber(self._k(keys.ROBOT_ESTOP_RELEASE))
        self._secured = cfg.bus.tls_dir is not None
        self._state_pub = session.declare_publisher(self._k(keys.ROBOT_STATE), encoding=JSON)
        self._image_pub = session.declare_publisher(self._k(keys.CAMERA_IMAGE))
        self._token = session.liveliness().declare_token(keys.alive(cfg.cell.id, "driver"))
        self._handlers: dict[str, Callable[[zenoh.Query], None]] = {
            keys.ROBOT_MOVE: self._on_move,
            keys.ROBOT_GRIPPER: self._on_gripper,
            keys.CAMERA_CAPTURE: self._on_capture,
            SIM_TRUTH: self._on_truth,
            keys.SIM_RESET: self._on_reset,
        }
        logger.info("sim driver ready: cell %s, %d pellets", cfg.cell.id, len(self.world.pellets))

    # -- main loop -------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Serve until `stop` is set."""
        while not stop.is_set():
            self._poll()
            if self._action is not None and self._action.kind == "plan":
                self._keep_time()  # the arm holds while its next motion is planned
                self._start_planned(self._action)
                time.sleep(0.0005)
                continue
            if self._action is not None:
                self._advance()
                continue
            self._keep_time()
            if self._pending:
                name, query, arrived = self._pending.popleft()
                if name == keys.CAMERA_CAPTURE and self._stale(arrived):
                    self._reply(query, error_reply("busy", "this capture waited longer than "
                                                   "camera.max_wait_s for the camera; retry"))
                    continue
                self._dispatch(name, query)
                if self._action is not None:
                    self._idle_since = None  # the action's own steps take over the clock
                continue
            now = time.monotonic()
            if now - self._last_state_wall >= self._idle_state_period:
                self._publish_state()
            self._save_snapshot(every=IDLE_SNAPSHOT_EVERY_S)
            time.sleep(0.001)

    def _keep_time(self) -> None:
        """Idle: step physics (the arm holding, the gripper gripping) up to the wall clock."""
        now = time.monotonic()
        if self.cfg.sim.idle_clock == "frozen" or self._idle_since is None:
            self._idle_since = now
            return
        due = int((now - self._idle_since) / self.world.dt)
        cap = int(MAX_CATCH_UP_S / self.world.dt)
        if due > cap:  # the process stalled (a debugger, a swapped-out machine): drop the debt
            logger.debug("idle clock %.2f s behind: stepping %.2f s", due * self.world.dt,
                         MAX_CATCH_UP_S)
            self._idle_since = now - cap * self.world.dt
            due = cap
        for _ in range(due):
            self.robot.step()
        self._idle_since += due * self.world.dt

    def close(self) -> None:
        """Undeclare everything and close the world."""
        self._planner.shutdown(wait=True, cancel_futures=True)
        for q in self._queryables.values():
            q.undeclare()
        self._token.undeclare()
        self.world.close()

    def _poll(self) -> None:
        while (sample := self._estop_sub.try_recv()) is not None:
            self._on_estop(sample.payload.to_bytes())
        while (sample := self._release_sub.try_recv()) is not None:
            self._on_estop(sample.payload.to_bytes(), may_release=True)
        for name, queryable in self._queryables.items():
            while (query := queryable.try_recv()) is not None:
                if self._action is None and not (name in ACTIONS and self._action_pending()):
                    self._pending.append((name, query, time.monotonic()))
                elif name in (keys.CAMERA_CAPTURE, SIM_TRUTH):
                    self._dispatch(name, query)  # answered between physics steps
                else:
                    what = self._action.kind if self._action else "move or gripper"
                    busy = f"a {what} action is in progress; retry when it ends"
                    self._reply(query, error_reply("busy", busy))

    def _action_pending(self) -> bool:
        """A move or gripper request waits to start: a second one is refused, not queued."""
        return any(name in ACTIONS for name, _, _ in self._pending)

    def _stale(self, arrived: float) -> bool:
        """A capture queued so long its requester has given up: not worth a render."""
        return time.monotonic() - arrived > self.cfg.camera.max_wait_s

    def _dispatch(self, name: str, query: zenoh.Query) -> None:
        try:
            self._handlers[name](query)
        except BusError as exc:
            self._reply(query, exc.reply())
        except MotionError as exc:
            self._reply(query, error_reply(exc.code, exc.message))
        except Exception as exc:  # a bug must not take the driver down; say what happened
            logger.exception("request on %s failed", name)
            self._reply(query, error_reply("internal", f"{type(exc).__name__}: {exc}"))

    def _advance(self) -> None:
        """Run a few physics steps of the current action, paced by the real-time factor."""
        action = self._action
        assert action is not None
        wall0, sim0 = time.monotonic(), self.world.sim_time
        for _ in range(POLL_EVERY_STEPS):
            done = self.robot.step()
            self._steps_since_state += 1
            if self._steps_since_state >= self._state_every:
                self._publish_state()
            if done:
                self._finish(action)
                return
        self._save_snapshot(every=SNAPSHOT_EVERY_S)
        rtf = self.cfg.sim.real_time_factor
        if rtf > 0:
            ahead = (self.world.sim_time - sim0) / rtf - (time.monotonic() - wall0)
            if ahead > 0:
                time.sleep(ahead)

    def _finish(self, action: _Action) -> None:
        self._action = None
        self._idle_since = time.monotonic()
        self._publish_state()
        self._save_snapshot()
        state = self.robot.state()
        if action.kind == "move":
            if self.robot.interrupted:
                self._reply(
                    action.query,
                    error_reply("estop", "motion interrupted by e-stop; the arm braked to rest"),
                )
                return
            reply: dict[str, Any] = {
                "ok": True,
                "duration": self.world.sim_time - action.started_sim,
                "min_duration": round(self.robot.min_duration, 4),
                "state": state,
            }
            if action.record:
                reply["trajectory"] = self.robot.last_trajectory_dict()
            if self.robot.contact is not None:
                reply["contact"] = self.robot.contact
            self._reply(action.query, reply)
        else:
            g = state["gripper"]
            self._reply(action.query, {"ok": True, "width": g["width"], "holding": g["holding"]})

    # -- handlers --------------------------------------------------------------------------
    def _on_move(self, query: zenoh.Query) -> None:
        req = parse(MoveRequest, _payload(query))
        q0, width = self.robot.plan_start()  # refused here when moving or e-stopped
        plan = self._planner.submit(self.robot.plan_path, [req, *req.then], q0, width)
        self._action = _Action("plan", query, req.record, plan=plan,  # one target: a path of one
                               stop_force=req.stop_force)

    def _start_planned(self, action: _Action) -> None:
        """A motion whose planning has finished starts (or its refusal is the reply)."""
        assert action.plan is not None
        if not action.plan.done():
            return
        self._action = None
        try:
            self.robot.start_plan(action.plan.result(), action.stop_force)
        except MotionError as exc:
            self._reply(action.query, error_reply(exc.code, exc.message))
            return
        except Exception as exc:  # a bug must not take the driver down; say what happened
            logger.exception("planning a motion failed")
            self._reply(action.query, error_reply("internal", f"{type(exc).__name__}: {exc}"))
            return
        self._idle_since = None  # the action's own steps take over the clock
        self._action = _Action("move", action.query, action.record, self.world.sim_time)

    def _on_gripper(self, query: zenoh.Query) -> None:
        req = parse(GripperRequest, _payload(query))
        force = req.force if req.force is not None else self.cfg.robot.gripper_default_force
        if force > self.cfg.robot.gripper_max_force:
            raise BusError(
                "out_of_range",
                f"force: {force} N exceeds robot.gripper_max_force "
                f"{self.cfg.robot.gripper_max_force} N",
            )
        self.robot.begin_gripper(req.command, force, req.width)
        self._action = _Action("gripper", query, False, self.world.sim_time)

    def _on_capture(self, query: zenoh.Query) -> None:
        cam = self.cfg.camera
        rgb = self.world.render(
            self.robot.camera_pose_true(),
            cam.width,
            cam.height,
            cam.fov_deg,
            cam.near,
            cam.far,
            self.frame_id,
        )
        data, attachment = frame_message(rgb, self.frame_id, self.world.sim_time,
                                         self.robot.flange_pose())
        self.frame_id += 1
        if self._action is None and self.cfg.sim.idle_clock == "wall":
            self._expose()
        query.reply(query.key_expr, data, attachment=attachment)
        query.drop()
        self._image_pub.put(data, attachment=attachment)

    def _expose(self) -> None:
        """Idle on the wall clock: the capture costs the camera's frame time, not the render's.

        Rendering a synthetic frame is the simulator's work (a real camera has the frame
        after its exposure and read-out), so the clock skips it and steps `frame_time_s`
        before the frame is delivered: the capture's time is the capture's, not the next
        stage's.
        """
        self._idle_since = time.monotonic()
        for _ in range(int(round(self.cfg.camera.frame_time_s / self.world.dt))):
            self.robot.step()
        self._publish_state()

    def _on_truth(self, query: zenoh.Query) -> None:
        T_fc = mount_transform(self.cfg)
        self._reply(
            query,
            {
                "ok": True,
                "stamp": self.world.sim_time,
                "pellets": self.world.truth_pellets(),
                "camera": {
                    "K": self.K.reshape(-1).tolist(),
                    "T_world_camera": self.robot.camera_pose_true().reshape(-1).tolist(),
                },
                "mount": {"T_flange_camera": T_fc.reshape(-1).tolist()},
                "layout": self.world.layout(),
                "robot": self.robot.state(),
            },
        )

    def _on_reset(self, query: zenoh.Query) -> None:
        req = parse(ResetRequest, _payload(query))
        if self.robot.mode == "estop":
            raise BusError("estop", "e-stop engaged: release it before a reset")
        self.world.reset(req.seed, req.pellets)
        self.robot.on_reset()
        self.frame_id = 0
        self._publish_state()
        self._save_snapshot()
        self._reply(query, {"ok": True, "seed": req.seed, "pellets": len(self.world.pellets)})

    def _on_estop(self, payload: bytes, may_release: bool = False) -> None:
        """Engage or release. With TLS on, a release counts only on robot/estop/release,
        where only the control role may put: a watcher may stop the arm, not restart it."""
        try:
            msg = parse(EstopMessage, payload)
        except BusError as exc:
            logger.warning("ignored malformed e-stop message: %s", exc.message)
            return
        if not msg.engaged and self._secured and not may_release:
            logger.warning("ignored an e-stop release on %s: with TLS on, a release is put "
                           "on %s (the control role's)", keys.ROBOT_ESTOP, keys.ROBOT_ESTOP_RELEASE)
            return
        if msg.engaged:
            logger.warning("e-stop engaged%s", f": {msg.reason}" if msg.reason else "")
            self.robot.engage_estop(msg.reason or "")
            if self._action is not None and self._action.kind == "plan":
                # the arm has not moved: refused now, the plan's result is dropped
                action, self._action = self._action, None
                self._reply(action.query, error_reply("estop", "motion refused: e-stop engaged "
                                                      "while it was being planned"))
            if self._action is not None and self._action.kind == "gripper":
                self.robot.cancel_gripper()
                action, self._action = self._action, None
                self._reply(action.query, error_reply("estop", "gripper action stopped by e-stop"))
        else:
            logger.info("e-stop released")
            self.robot.release_estop()
        self._publish_state()
        self._save_snapshot()

    # -- helpers ---------------------------------------------------------------------------
    def _save_snapshot(self, every: float = 0.0) -> None:
        """Write the world snapshot (`sim.state_path`), at most once per `every` s of wall time."""
        now = time.monotonic()
        if self._snapshot_path is None or now - self._last_snapshot < every:
            return
        self._last_snapshot = now
        snapshot.save(self._snapshot_path, snapshot.WorldSnapshot.model_validate({
            "seed": self.world.seed, "sim_time": self.world.sim_time, "frame_id": self.frame_id,
            "pellets": self.world.snapshot_pellets(), "robot": self.robot.snapshot()}))

    def _publish_state(self) -> None:
        self._steps_since_state = 0
        self._last_state_wall = time.monotonic()
        self._state_pub.put(encode(self.robot.state()))

    def _reply(self, query: zenoh.Query, obj: dict[str, Any]) -> None:
        query.reply(query.key_expr, encode(obj), encoding=JSON)
        query.drop()


def _payload(query: zenoh.Query) -> bytes | None:
    return query.payload.to_bytes() if query.payload is not None else None


def driver_alive(session: zenoh.Session, cfg: CellConfig, timeout: float = 1.5) -> bool:
    """Whether another driver of this cell id holds its liveliness token on the bus.

    Asked again until `timeout`: right after `open` the link to the other peers may not
    be up yet, and a get with no route returns no reply at once.
    """
    key = keys.alive(cfg.cell.id, "driver")
    deadline = time.monotonic() + timeout
    while True:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.1)


def main(cfg: CellConfig, stop: threading.Event | None = None) -> int:
    """Run the sim driver peer until stopped (SIGINT/SIGTERM or `stop`).

    A second driver for the same cell id would obey every move too: it refuses to start
    (exit status 2).
    """
    stop = stop or threading.Event()
    with open_session(cfg.bus, listen=True, role="sim") as session:
        if driver_alive(session, cfg):
            logger.error("a driver for cell %r is already on the bus; not starting a second "
                         "(another cell.id, or stop the other one)", cfg.cell.id)
            return 2
        try:
            peer = SimPeer(cfg, session)
        except snapshot.SnapshotError as exc:
            logger.error("cannot come back to the saved world: %s (remove the file to start "
                         "a fresh scene)", exc)
            return 2
        try:
            peer.run(stop)
        finally:
            peer.close()
    return 0
