"""The simulated KUKA iiwa driver: Ruckig setpoints tracked in lockstep with the World."""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, TypeVar

import numpy as np
import pybullet as p

from cell.bus.messages import MoveStep
from cell.config import CellConfig
from drivers.base import Mode, Robot
from drivers.bullet.kinematics import IK_POS_TOL, IK_ROT_TOL, Kinematics
from drivers.bullet.kuka_model import load_kuka, robot_links
from drivers.bullet.sim_gripper import SimGripper
from drivers.errors import MotionError
from drivers.motion import (
    JointLimits,
    LinearLimits,
    Samples,
    as_joint_vector,
    blend,
    chain,
    check_positions,
    check_speed,
    linear_min_duration,
    plan_brake,
    plan_joint_move,
    plan_linear_move,
)
from drivers.transforms import matrix_to_pose, pose_error, pose_to_matrix, rotation_log
from sim.world import SOLVER_ITERATIONS, World

logger = logging.getLogger(__name__)

WRIST_CLEARANCE = 0.25  # rad: |A6| below this is near the wrist singularity
GRIP_SOLVER_ITERATIONS = 200  # physics solver iterations while the fingers close or hold
# a free-yaw move may be this much slower to turn the tool less: a turn about a held upright
# pellet's axis creeps it over in the fingers (about 0.85 degrees per rad in the sim)
TURN_SLACK, TURN_SLACK_S = 1.5, 0.1

__all__ = ["MotionError", "SimKuka", "load_kuka"]

FATAL = ("invalid", "estop", "outside_workspace")  # no other turn of the tool can mend these

R = TypeVar("R")


def _tried(attempts: Iterable[Callable[[], R]], errors: list[MotionError]) -> Iterator[R]:
    """The results of the attempts that succeed, in order; the others' errors into `errors`.

    An error no other attempt can mend (FATAL) ends it at once.
    """
    for attempt in attempts:
        try:
            yield attempt()
        except MotionError as exc:
            if exc.code in FATAL:
                raise
            errors.append(exc)

ARM_FORCE = 400.0  # N m: motor force limit of each arm joint
POSITION_GAIN = 0.6
VELOCITY_GAIN = 1.0
SETTLE_TIMEOUT = 1.0  # s after a trajectory's end before the move is declared done anyway
BLOCKED_AFTER = 0.15  # s at rest short of the target after the end: blocked, done at once
REST_SPEED = 1e-3  # rad/s: every joint slower than this is at rest
COLLISION_CHECK_EVERY = 4  # control samples between self-collision checks along a path
BLEND_DIP = 0.002  # m: a blend's connection may take the TCP this far below both its ends
MAX_STOP_FORCE = 200.0  # N: the largest force a guarded motion may be asked to stop at
CONTACT_HOLD_S = 0.1  # s held still after a guarded stop: the reply's wrench is the static push


class SimKuka(Robot):
    """Drives the robot loaded by `load_kuka` in a World, one physics step per `step()`."""

    def __init__(self, world: World, cfg: CellConfig) -> None:
        self.world, self.cfg = world, cfg
        self.kin: Kinematics | None = None
        self.limits = JointLimits.from_config(cfg.robot)
        self.linear_limits = LinearLimits.from_config(cfg.robot)
        self.estop = False
        self.estop_reason = ""
        self.fault = False  # the last move did not settle; cleared by the next command
        self.motion_error: MotionError | None = None  # why the last motion did not complete
        self._setpoints: Samples | None = None
        self._index = 0
        self._after_end = 0.0
        self._log: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self._cmd = (np.zeros(7), np.zeros(7), np.zeros(7))
        self.max_tracking_error = 0.0  # rad, of the current or last motion
        self.min_duration = 0.0  # s: the last motion at full speed (Ruckig's minimum time)
        self.gripper: SimGripper | None = None
        self._plan_width: float | None = None  # the finger opening a plan off-thread checks
        self._stop_force: float | None = None  # N: the guard of the motion in flight
        self.contact: dict[str, list[float]] | None = None  # where the last guard tripped
        self._movable: list[int] = []  # the body's non-fixed joints (inverse dynamics)
        self._arm_cols: list[int] = []  # the arm joints' places among them

    # -- connection ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Build the kinematic model and attach to the world's robot."""
        if self.kin is None:
            self.kin = Kinematics(self.cfg)
        self.on_reset()

    def disconnect(self) -> None:
        """Release the kinematic model."""
        if self.kin is not None:
            self.kin.close()
            self.kin = None

    @property
    def is_connected(self) -> bool:
        """Whether the driver is attached to a robot in the world."""
        return self.kin is not None and self.world.robot is not None

    def on_reset(self) -> None:
        """(Re-)attach after `world.reset()`: new body, hold the measured pose, gripper open."""
        if self.kin is None:
            self.kin = Kinematics(self.cfg)
        if self.world.robot is None:
            raise MotionError("not_connected", "the world has no robot (reset it with load_kuka)")
        self.body = self.world.robot.body
        self.links = robot_links(self.world.client, self.body)
        c = self.world.client
        self._movable = [j for j in range(p.getNumJoints(self.body, physicsClientId=c))
                         if p.getJointInfo(self.body, j, physicsClientId=c)[2] != p.JOINT_FIXED]
        self._arm_cols = [self._movable.index(j) for j in self.links.arm]
        self.gripper = SimGripper(
            self.world.client, self.body, self.links.fingers, self.cfg.robot, self.world.dt
        )
        q, _ = self._measured()
        self._cmd = (q, np.zeros(7), np.zeros(7))
        self._setpoints, self._index, self._log = None, 0, []
        self.estop, self.fault, self.motion_error = False, False, None
        self._stop_force, self.contact = None, None

    def snapshot(self) -> dict[str, Any]:
        """Joints, fingers and the gripper's command (for `sim.snapshot`)."""
        assert self.gripper is not None
        g = self.gripper
        return {"q": self._measured()[0].tolist(), "estop": self.estop,
                "gripper": {"fingers": g.positions, "command": g.command, "force": g.force,
                            "open_width": g.open_width}}

    def restore(self, snap: dict[str, Any]) -> None:
        """After `world.restore()`: the arm and fingers where they were, the grip as it was."""
        c = self.world.client
        body = self.world.robot.body if self.world.robot is not None else None
        if body is None:
            raise MotionError("not_connected", "the world has no robot to restore")
        links = robot_links(c, body)
        for j, q in zip(links.arm, snap["q"], strict=True):
            p.resetJointState(body, j, float(q), physicsClientId=c)
        g = snap["gripper"]
        for j, w in zip(links.fingers, g["fingers"], strict=True):
            p.resetJointState(body, j, float(w), physicsClientId=c)
        self.on_reset()
        assert self.gripper is not None
        # a close goes on squeezing what it held; an open holds its opening
        self.gripper.command, self.gripper.force = g["command"], float(g["force"])
        self.gripper.open_width = float(g["open_width"])
        self._grip_physics(g["command"])
        self.estop = bool(snap.get("estop", False))

    def _require(self) -> Kinematics:
        if self.kin is None or self.world.robot is None:
            raise MotionError("not_connected", "the robot driver is not connected")
        return self.kin

    # -- state ---------------------------------------------------------------------------------
    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        st = p.getJointStates(self.body, list(self.links.arm), physicsClientId=self.world.client)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    @property
    def moving(self) -> bool:
        """Whether an arm motion (or e-stop braking) is in flight."""
        return self._setpoints is not None

    @property
    def busy(self) -> bool:
        """Whether an arm motion or a gripper action is in flight."""
        return self.moving or (self.gripper is not None and self.gripper.busy)

    @property
    def mode(self) -> Mode:
        """idle, moving, estop or fault."""
        if self.estop:
            return "estop"
        if self.moving:
            return "moving"
        return "fault" if self.fault else "idle"

    @property
    def interrupted(self) -> bool:
        """Whether the last motion was cut short by the e-stop."""
        return self.motion_error is not None and self.motion_error.code == "estop"

    def state(self) -> dict[str, Any]:
        """The bus contract's robot state, from measured joint states."""
        kin = self._require()
        q, qd = self._measured()
        assert self.gripper is not None
        return {
            "stamp": self.world.sim_time,
            "q": q.tolist(),
            "qd": qd.tolist(),
            "tcp": matrix_to_pose(kin.fk(q)).tolist(),
            "gripper": {"width": self.gripper.width, "holding": self.gripper.holding},
            "mode": self.mode,
            "tcp_wrench": [round(float(v), 3) for v in self.tcp_wrench()],
        }

    def tcp_wrench(self) -> np.ndarray:
        """The external wrench on the tool the joint torques tell of: [f (N), m (N m)] at the
        TCP, world frame.

        What a torque-sensing arm (the iiwa senses every joint's torque) reports: the
        motors' measured torques less what the arm itself needs for its measured motion
        (inverse dynamics of the model at the measured joints and speeds and the commanded
        acceleration: gravity, Coriolis, inertia), mapped to a wrench at the TCP through
        the Jacobian. At rest it is the push of what the tool or the part in it touches
        (a pellet's own weight is 0.15 N); moving, unmodelled dynamics add a few newtons.
        """
        c = self.world.client
        st = p.getJointStates(self.body, self._movable, physicsClientId=c)
        q = [s[0] for s in st]
        qd = [s[1] for s in st]
        qdd = [0.0] * len(q)
        if self._setpoints is not None:
            for k, col in enumerate(self._arm_cols):
                qdd[col] = float(self._cmd[2][k])
        model = p.calculateInverseDynamics(self.body, q, qd, qdd, physicsClientId=c)
        cols = self._arm_cols
        residual = (np.array([s[3] for s in st]) - np.asarray(model))[cols]
        zeros = [0.0] * len(q)
        lin, ang = p.calculateJacobian(self.body, self.links.tcp, [0.0, 0.0, 0.0], q, zeros,
                                       zeros, physicsClientId=c)
        jac = np.vstack([np.asarray(lin)[:, cols], np.asarray(ang)[:, cols]])
        # the motors push against the outside: tau_motor = model - J^T f_ext
        return np.asarray(np.linalg.lstsq(jac.T, -residual, rcond=None)[0], dtype=float)

    def flange_pose(self) -> np.ndarray:
        """World pose (4x4) of the flange by FK of the measured joints."""
        return self._require().fk(self._measured()[0], "flange")

    def tcp_pose(self) -> np.ndarray:
        """World pose (4x4) of the TCP by FK of the measured joints."""
        return self._require().fk(self._measured()[0], "tcp")

    def camera_pose_true(self) -> np.ndarray:
        """True OpenCV camera pose in the world (flange x mount), for rendering only."""
        st = p.getLinkState(
            self.body,
            self.links.camera,
            computeForwardKinematics=True,
            physicsClientId=self.world.client,
        )
        T = np.eye(4)
        T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        T[:3, 3] = st[4]
        return T

    @property
    def last_trajectory(self) -> Samples:
        """Commanded setpoints (t, q, qd, qdd) of the last motion, braking included."""
        if not self._log:
            z = np.zeros((0, 7))
            return np.zeros(0), z, z, z
        return (
            np.array([r[0] for r in self._log]),
            *(np.array([r[i] for r in self._log]) for i in (1, 2, 3)),
        )  # type: ignore[return-value]

    def last_trajectory_dict(self) -> dict[str, list[Any]]:
        """`last_trajectory` as JSON-ready lists {t, q, qd, qdd}."""
        t, q, qd, qdd = self.last_trajectory
        return {"t": t.tolist(), "q": q.tolist(), "qd": qd.tolist(), "qdd": qdd.tolist()}

    # -- motion --------------------------------------------------------------------------------
    def _ready(self) -> Kinematics:
        kin = self._require()
        if self.estop:
            raise MotionError("estop", f"e-stop engaged {self.estop_reason}".strip())
        if self.moving:
            raise MotionError("busy", "a motion is in progress")
        return kin

    def _check_workspace(self, T: np.ndarray, what: str) -> None:
        """A TCP pose inside the workspace box, else `outside_workspace` naming `what`."""
        self._check_points(T[None, :3, 3], lambda i: what)

    def _check_points(self, xyz: np.ndarray, what: Callable[[int], str]) -> None:
        """TCP positions (rows) inside the workspace box; the first outside named `what(row)`."""
        ws = self.cfg.robot.workspace
        out = np.any((xyz < np.asarray(ws.min) - 1e-9) | (xyz > np.asarray(ws.max) + 1e-9),
                     axis=1)
        if out.any():
            i = int(np.argmax(out))
            raise MotionError(
                "outside_workspace",
                f"{what(i)} TCP {np.round(xyz[i], 4).tolist()} "
                f"outside the workspace box {ws.min}..{ws.max}",
            )

    def _check_collision(self, kin: Kinematics, q: np.ndarray, what: str) -> None:
        assert self.gripper is not None
        width = self._plan_width if self._plan_width is not None else self.gripper.width
        hits = kin.self_collision(q, width)
        if hits:
            raise MotionError("self_collision", f"{what} collides: {hits[0][0]} with {hits[0][1]}")

    def _validate_path(
        self, kin: Kinematics, qs: np.ndarray, poses: Sequence[np.ndarray] | None = None
    ) -> None:
        """Limits, workspace (every sample) and self-collision (every few samples) of a path."""
        check_positions(qs, self.limits, "trajectory")
        xyz = np.array([(poses[i] if poses is not None else kin.fk(qs[i]))[:3, 3]
                        for i in range(1, len(qs))]).reshape(-1, 3)
        self._check_points(xyz, lambda row: f"trajectory sample {row + 1}")
        for i in [*range(COLLISION_CHECK_EVERY, len(qs), COLLISION_CHECK_EVERY), len(qs) - 1]:
            self._check_collision(kin, qs[i], f"trajectory sample {i}")

    def _start(self, samples: Samples, min_duration: float,
               stop_force: float | None = None) -> float:
        if stop_force is not None and not (0.0 < stop_force <= MAX_STOP_FORCE):
            raise MotionError("out_of_range", f"stop_force: {stop_force} N is not in (0, "
                                              f"{MAX_STOP_FORCE:g}]")
        self._setpoints, self._index, self._after_end = samples, 0, 0.0
        self._stop_force, self.contact = stop_force, None
        self.min_duration = min_duration
        self._log, self.motion_error, self.fault = [], None, False
        self.max_tracking_error = 0.0
        return float(samples[0][-1])

    def begin_move_joints(self, q: Sequence[float] | np.ndarray, speed: float = 1.0) -> float:
        """Validate and start a jerk-limited joint move; returns its duration (s)."""
        self._ready()
        return self._start(*self._plan_joints(self._cmd[0], q, speed))

    def begin_move_pose(
        self,
        pose: Sequence[float] | np.ndarray,
        linear: bool = False,
        speed: float = 1.0,
        free_yaw: bool = False,
    ) -> float:
        """Validate and start a TCP move (joint-interpolated or straight line); returns duration.

        With `free_yaw` the tool may turn about its own axis (a symmetric tool and part):
        the yaw nearest the current one that can be reached is used.
        """
        self._ready()
        return self._start(*self._plan_pose(self._cmd[0], pose, linear, speed, free_yaw))

    def begin_move_path(self, steps: Sequence[MoveStep],
                        stop_force: float | None = None) -> float:
        """Validate and start one motion through several targets, blended (no stop between).

        Each segment is planned from where the one before ends, as a move of its own would
        be; then each next one starts while the one before slows down (`blend`). Only the
        overlaps are new samples: they are checked like any path. Returns the duration.
        `stop_force` guards it (`start_plan`).
        """
        return self.start_plan(self.plan_path(steps, *self.plan_start()), stop_force)

    def plan_start(self) -> tuple[np.ndarray, float]:
        """Where a motion planned now starts (the commanded joints) and the finger opening.

        Read on the sim's thread; `plan_path` then needs nothing of the sim's world.
        """
        self._ready()
        assert self.gripper is not None
        return self._cmd[0].copy(), self.gripper.width

    def plan_path(self, steps: Sequence[MoveStep], q0: np.ndarray,
                  width: float) -> tuple[Samples, float]:
        """The validated samples of a motion from `q0` and its minimum duration; nothing starts.

        It uses only the kinematic model's own physics client, so it may run off the sim's
        thread (the sim steps and reads the e-stop meanwhile).
        """
        kin = self._require()
        self._plan_width = width
        try:
            total: Samples | None = None
            fastest = 0.0
            for step in steps:
                start = q0 if total is None else total[1][-1]
                if step.joints is not None:
                    seg, f = self._plan_joints(start, step.joints, step.speed)
                else:
                    assert step.pose is not None
                    seg, f = self._plan_pose(start, step.pose, step.linear, step.speed,
                                             step.free_yaw, step.near_home)
                fastest += f
                total = seg if total is None else self._blended(kin, total, seg)
            assert total is not None
            return total, fastest
        finally:
            self._plan_width = None

    def start_plan(self, plan: tuple[Samples, float], stop_force: float | None = None) -> float:
        """Start a planned motion (on the sim's thread); refused if one runs or the e-stop is on.

        With `stop_force` (N) the motion is guarded: it stops where the force on the tool
        (the force of `tcp_wrench`) first exceeds it, and `contact` says where.
        """
        self._ready()
        return self._start(*plan, stop_force=stop_force)

    def _guard(self) -> None:
        """A guarded motion touching something harder than its stop force stops there."""
        if self._stop_force is None or self.contact is not None or self._setpoints is None:
            return
        if self._index >= len(self._setpoints[0]):
            return  # its trajectory is done: what it touches now is where it was sent
        wrench = self.tcp_wrench()
        force = wrench[:3]
        if float(np.linalg.norm(force)) <= self._stop_force:
            return
        q, _ = self._measured()
        kin = self._require()
        self.contact = {"wrench": [round(float(v), 3) for v in wrench],
                        "tcp": matrix_to_pose(kin.fk(q)).tolist()}
        t0 = self._log[-1][0] if self._log else 0.0
        n = max(1, round(CONTACT_HOLD_S / self.world.dt))
        zero = np.zeros((n, 7))
        # a stop on contact, as a torque-sensing arm makes it: hold where it is now, long
        # enough for the stop's jolt to die out of the joint torques
        self._setpoints = (t0 + self.world.dt * np.arange(1, n + 1), np.repeat(q[None, :], n, 0),
                           zero, zero)
        self._index, self._after_end = 0, 0.0
        logger.info("guarded motion stopped on contact: %.1f N at TCP z %.4f m",
                    float(np.linalg.norm(force)), self.contact["tcp"][2])

    def _blended(self, kin: Kinematics, a: Samples, b: Samples) -> Samples:
        """a into b without a stop where the connection is clear, else b after a's stop.

        The connection is new path: it is checked like any, and it must not take the TCP
        lower than both of its ends (a corner cut above a descent stays above it).
        """
        samples, conn = blend(a, b, self.limits, self.world.dt)
        if conn.stop == conn.start:
            return samples
        qs = samples[1][conn.start - 1:conn.stop + 1]
        try:
            self._validate_path(kin, qs)
        except MotionError as exc:
            logger.debug("no blend: %s", exc)
            return chain(a, b, self.world.dt)
        z = [kin.fk(q)[2, 3] for q in qs]
        if min(z) < min(z[0], z[-1]) - BLEND_DIP:
            logger.debug("no blend: the corner dips %.4f m", min(z[0], z[-1]) - min(z))
            return chain(a, b, self.world.dt)
        saved = (len(a[1]) + len(b[1]) - 1 - len(samples[1])) * self.world.dt
        logger.debug("blended: %.3f s saved", saved)
        return samples

    def _plan_joints(
        self, q0: np.ndarray, q: Sequence[float] | np.ndarray, speed: float
    ) -> tuple[Samples, float]:
        """Samples of a checked joint move q0 -> q, and its duration at full speed."""
        kin = self._require()
        target = as_joint_vector(q)
        check_speed(speed)
        check_positions(target, self.limits)
        self._check_collision(kin, target, "joint target")
        self._check_workspace(kin.fk(target), "target")
        traj = plan_joint_move(q0, target, self.limits, speed)
        samples = traj.sample_all(self.world.dt)
        self._validate_path(kin, samples[1])
        logger.debug("joint move %.3f s to %s", traj.duration, np.round(target, 2).tolist())
        fastest = traj if speed >= 1.0 else plan_joint_move(q0, target, self.limits)
        return samples, fastest.duration

    def _plan_pose(
        self,
        q0: np.ndarray,
        pose: Sequence[float] | np.ndarray,
        linear: bool,
        speed: float,
        free_yaw: bool,
        near_home: bool = False,
    ) -> tuple[Samples, float]:
        """Samples of a checked TCP move from q0 (free yaw: the smallest quick turn)."""
        check_speed(speed)
        if not free_yaw:
            return self._plan_pose_exact(q0, _parse_pose(pose), linear, speed, near_home)
        turns = self._turns(q0, _parse_pose(pose))
        errors: list[MotionError] = []
        if linear:
            plans = _tried((functools.partial(self._plan_pose_exact, q0, T, linear, speed,
                                              near_home) for T in turns), errors)
        else:
            # Every turn has its own joint goal, and the nearest turn is not always the
            # quickest: its goal can be a far configuration (the elbow flipped, A1 swung
            # round) that a turn 30 degrees on reaches without. Of the turns about as
            # quick as the quickest (by Ruckig), the smallest: a held pellet is turned
            # about its own axis no more than it must (each turn costs it grip).
            goals = self._turn_goals(q0, turns, near_home, errors)  # (turn, goal) pairs
            times = [plan_joint_move(q0, q, self.limits).duration for _, q in goals]
            limit = TURN_SLACK * min(times, default=0.0) + TURN_SLACK_S
            # within the limit in turn order (goals are), then the rest quickest first
            order = sorted(range(len(goals)),
                           key=lambda i: (0.0, i) if times[i] <= limit else (1.0, times[i]))
            plans = _tried((functools.partial(self._plan_joints, q0,
                                              self._best_goal(q0, turns[goals[i][0]], goals[i][1],
                                                              near_home), speed)
                            for i in order), errors)
        for plan in plans:
            return plan
        raise errors[-1]

    def _turns(self, q0: np.ndarray, T: np.ndarray) -> list[np.ndarray]:
        """The target turned about the tool axis: the current yaw, then 30 degree steps away."""
        now = self._require().fk(q0)
        spin = math.atan2(*(T[:3, :3].T @ now[:3, :3])[[1, 0], 0])  # current yaw about tool z
        out = []
        for k in sorted(range(-5, 7), key=lambda k: (abs(k), -k)):
            turn = spin + math.radians(30 * k)
            c, s_ = math.cos(turn), math.sin(turn)
            Tc = T.copy()
            Tc[:3, :3] = T[:3, :3] @ np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            out.append(Tc)
        return out

    def _turn_goals(self, q0: np.ndarray, turns: list[np.ndarray], near_home: bool,
                    errors: list[MotionError]) -> list[tuple[int, np.ndarray]]:
        """A joint goal of each of a target's turns about the tool axis the arm reaches, in order.

        The tool axis is A7's axis, so one turn's goal is another's with A7 turned by the
        difference, where that stays within A7's limits and clear of the arm (the camera
        turns with the flange). IK (10-50 ms a goal, with its seeds) solves two turns half
        a turn apart, the first and the one opposite: an arm configuration that cannot
        reach the first for A7's limits reaches the opposite one (A7 spans 350 degrees).
        Every turn's goal is then the one nearest the seed of those two configurations'
        with A7 turned; IK runs again only for a turn neither reaches. IK's own goal of a
        turn can hold the redundant arm's elbow elsewhere and be quicker to reach (20 % for
        a pipe in a test): `_best_goal` asks it for the turn that is chosen.
        """
        kin = self._require()
        assert self.gripper is not None
        width = self._plan_width if self._plan_width is not None else self.gripper.width
        seed = np.asarray(self.cfg.robot.home, dtype=float) if near_home else q0
        solved: list[tuple[np.ndarray, np.ndarray]] = []  # turns IK solved, and their goals

        def solve(T: np.ndarray) -> np.ndarray | None:
            for q in _tried([functools.partial(self._joint_goal, q0, T, near_home)], errors):
                solved.append((T, q))
                return q
            return None

        opposite = min(range(len(turns)), key=lambda k: abs(abs(_spin(turns[0], turns[k]))
                                                             - math.pi))
        for k in dict.fromkeys([0, opposite]):
            solve(turns[k])
        goals: list[tuple[int, np.ndarray]] = []
        for k, T in enumerate(turns):
            options = [q for ref in solved
                       if (q := self._turned(kin, ref, T, seed, width)) is not None]
            if not options and (q := solve(T)) is not None:
                options = [q]
            if options:
                goals.append((k, min(options, key=lambda q: float(np.sum((q - seed) ** 2)))))
        return goals

    def _best_goal(self, q0: np.ndarray, T: np.ndarray, goal: np.ndarray,
                   near_home: bool) -> np.ndarray:
        """Of a turn's goal and IK's own for it, the one quicker to reach from q0."""
        try:
            solved = self._joint_goal(q0, T, near_home)
        except MotionError:
            return goal
        return min((goal, solved), key=lambda q: plan_joint_move(q0, q, self.limits).duration)

    def _turned(self, kin: Kinematics, solved: tuple[np.ndarray, np.ndarray], T: np.ndarray,
                seed: np.ndarray, width: float) -> np.ndarray | None:
        """The goal of turn T from a solved turn's by A7 alone (nearest the seed's A7), or None."""
        T_solved, q_solved = solved
        spin = _spin(T_solved, T)
        lo, hi = self.limits.lower[6], self.limits.upper[6]
        for sign in (1.0, -1.0):
            options = [a for k in (-1, 0, 1)
                       if lo <= (a := q_solved[6] + sign * spin + k * 2 * math.pi) <= hi]
            if not options:
                continue
            q = q_solved.copy()
            q[6] = min(options, key=lambda a: abs(a - seed[6]))
            dp, dr = pose_error(kin.fk(q), T)
            if dp < IK_POS_TOL and dr < IK_ROT_TOL:
                return None if kin.self_collision(q, width) else q
        return None

    def _joint_goal(self, q0: np.ndarray, T: np.ndarray, near_home: bool = False) -> np.ndarray:
        """The joints a joint move to the TCP pose T ends at (nearest q0, or home)."""
        kin = self._require()
        self._check_workspace(T, "target")
        seeds = [self.cfg.robot.home]
        # the solution nearest the current joints, or (near_home) nearest home: then the
        # arm is in the configuration it has wherever it came from
        seed = np.asarray(self.cfg.robot.home) if near_home else q0
        elbow = math.copysign(1.0, self.cfg.robot.home[3])
        try:  # keep A6 off its singularity, so later straight-line moves can follow, and
            # the elbow bent the way it is at home: a flipped elbow reaches the same pose,
            # but the joint move back to home from it swings the arm up over the cell
            return kin.ik(
                T,
                seed,
                extra_seeds=seeds,
                accept=lambda q: abs(q[5]) > WRIST_CLEARANCE
                and q[3] * elbow > 0
                and not kin.self_collision(q),
            )
        except MotionError:
            return kin.ik(T, seed, accept=lambda q: not kin.self_collision(q), extra_seeds=seeds)

    def _plan_pose_exact(
        self, q0: np.ndarray, T: np.ndarray, linear: bool, speed: float, near_home: bool = False
    ) -> tuple[Samples, float]:
        kin = self._require()
        check_speed(speed)
        self._check_workspace(T, "target")
        if not linear:
            return self._plan_joints(q0, self._joint_goal(q0, T, near_home), speed)
        T0 = kin.fk(q0)
        traj, poses = plan_linear_move(
            T0, T, q0, kin.refine, self.limits, self.linear_limits, speed, self.world.dt
        )
        samples = (np.arange(len(traj.q)) * self.world.dt, traj.q, traj.qd, traj.qdd)
        self._validate_path(kin, traj.q, poses)
        return samples, linear_min_duration(T0, T, self.linear_limits)

    def begin_gripper(
        self, command: str, force: float | None = None, width: float | None = None
    ) -> float:
        """Start opening or closing the gripper; returns the force actually applied (N)."""
        self._require()
        if self.estop:
            raise MotionError("estop", "e-stop engaged")
        assert self.gripper is not None
        force_applied = self.gripper.begin(command, force, width)
        self._grip_physics(command)
        return force_applied

    def _grip_physics(self, command: str) -> None:
        """The solver iterations for the fingers' command.

        A closed grip (two pads, the fingers' gear, their motors) does not converge in the
        world's 80 iterations while the tool turns: a held upright pellet crept over in
        the fingers, 3.4 degrees for a turn of 2 rad and back (200: 0.2), and jammed in its
        pipe. Letting go is back at the world's own, as every other contact.
        """
        self.world.solver_iterations(GRIP_SOLVER_ITERATIONS if command == "close"
                                     else SOLVER_ITERATIONS)

    def cancel_gripper(self) -> None:
        """Stop a gripper action in flight (a close keeps squeezing, an open stops)."""
        if self.gripper is not None:
            self.gripper.cancel()

    def engage_estop(self, reason: str = "") -> None:
        """Brake at once from the commanded state (jerk-limited) and refuse new motions."""
        self.estop, self.estop_reason = True, reason
        if self.moving:
            q, qd, qdd = self._cmd
            brake = plan_brake(q, qd, qdd, self.limits)
            t, bq, bqd, bqdd = brake.sample_all(self.world.dt)
            t0 = self._log[-1][0] if self._log else 0.0
            # Drop the first brake sample: it equals the last commanded setpoint.
            self._setpoints = (
                (t[1:] + t0, bq[1:], bqd[1:], bqdd[1:]) if len(t) > 1 else (t + t0, bq, bqd, bqdd)
            )
            self._index, self._after_end = 0, 0.0
            self.motion_error = MotionError("estop", f"motion stopped by e-stop {reason}".strip())
            logger.warning("e-stop while moving: braking in %.3f s", brake.duration)
        else:
            logger.warning("e-stop engaged %s", reason)

    def release_estop(self) -> None:
        """Accept motions again (a braking stop in progress still completes)."""
        self.estop, self.estop_reason = False, ""

    # -- control loop ----------------------------------------------------------------------------
    def step(self) -> bool:
        """Apply this period's setpoints, step physics once; True when nothing is in flight."""
        self._require()
        assert self.gripper is not None
        if self._setpoints is not None:
            t, q, qd, qdd = self._setpoints
            i = min(self._index, len(t) - 1)
            if self._index < len(t):
                self._cmd = (q[i], qd[i], qdd[i])
                self._log.append((float(t[i]), q[i], qd[i], qdd[i]))
                self._index += 1
            else:
                self._cmd = (q[-1], np.zeros(7), np.zeros(7))
        self._apply_arm()
        self.gripper.apply()
        self.world.step(1)
        self.gripper.update()
        self._guard()
        if self._setpoints is not None:
            # The motor drives toward the next sample by the end of the step: compare with it.
            q_next = self._setpoints[1][min(self._index, len(self._setpoints[0]) - 1)]
            err = float(np.max(np.abs(self._measured()[0] - q_next)))
            self.max_tracking_error = max(self.max_tracking_error, err)
        if self._setpoints is not None and self._index >= len(self._setpoints[0]):
            self._after_end += self.world.dt
            q_meas, qd_meas = self._measured()
            settled = (
                np.max(np.abs(q_meas - self._cmd[0])) < self.cfg.robot.settle_tolerance
                and np.max(np.abs(qd_meas)) < 1e-2
            )
            blocked = self._after_end >= BLOCKED_AFTER and np.max(np.abs(qd_meas)) < REST_SPEED
            if settled or blocked or self._after_end >= SETTLE_TIMEOUT:
                if not settled:
                    logger.warning(
                        "arm did not settle (%.3f rad short after %.2f s)",
                        float(np.max(np.abs(q_meas - self._cmd[0]))), self._after_end,
                    )
                    self.fault = True
                    self.motion_error = MotionError(
                        "fault", "the arm did not reach the target (blocked?)"
                    )
                self._setpoints = None
        return not self.busy

    def _apply_arm(self) -> None:
        q, qd, _ = self._cmd
        p.setJointMotorControlArray(
            self.body,
            list(self.links.arm),
            p.POSITION_CONTROL,
            targetPositions=list(q),
            targetVelocities=list(qd),
            forces=[ARM_FORCE] * 7,
            positionGains=[POSITION_GAIN] * 7,
            velocityGains=[VELOCITY_GAIN] * 7,
            physicsClientId=self.world.client,
        )

    def run_until_idle(self, timeout: float = 20.0) -> bool:
        """Step until nothing is in flight or `timeout` s of sim time pass (tests, scripts)."""
        end = self.world.sim_time + timeout
        while self.world.sim_time < end:
            if self.step():
                return True
        return False


def _spin(A: np.ndarray, B: np.ndarray) -> float:
    """The turn about the tool axis from pose A to pose B (rad; they differ by that alone)."""
    return float(rotation_log(A[:3, :3].T @ B[:3, :3])[2])


def _parse_pose(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """A 4x4 transform from [x, y, z, qx, qy, qz, qw], or `invalid`."""
    try:
        a = np.asarray(pose, dtype=float)
    except (TypeError, ValueError) as exc:
        raise MotionError("invalid", f"pose is not 7 numbers: {pose!r}") from exc
    if a.shape != (7,) or not np.all(np.isfinite(a)):
        raise MotionError("invalid", f"pose must be 7 finite numbers, got {pose!r}")
    if np.linalg.norm(a[3:]) < 1e-6:
        raise MotionError("invalid", "pose quaternion has zero norm")
    return pose_to_matrix(a)
