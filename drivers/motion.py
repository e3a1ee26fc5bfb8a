"""Jerk-limited trajectories (Ruckig): joint moves, straight-line Cartesian moves, braking.

Pure functions: no simulator here. The Ruckig community build ignores position limits, so
every target and every sample is checked against the joint limits in this module.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, RuckigError, Synchronization
from ruckig import Trajectory as _RuckigTrajectory
from scipy.interpolate import CubicSpline

from cell.config import RobotSection
from drivers.errors import MotionError
from drivers.transforms import interpolate_pose, rotation_angle

logger = logging.getLogger(__name__)

Samples = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # t, q, qd, qdd
IkStep = Callable[[np.ndarray, np.ndarray], "np.ndarray | None"]  # (pose 4x4, seed) -> q
# IK knots of a straight-line move every KNOT_M (and KNOT_RAD of its rotation): the joint
# spline through them keeps the iiwa's TCP within 10 um of the line (6.3 um worst on the
# cell's descents, lifts and transits; 0.9 at 2 mm and 0.02 rad, for 3.4x the planning time)
KNOT_M = 0.008
KNOT_RAD = 0.05
MAX_TIME_SCALE = 25.0  # a line needing more stretch than this passes too near a singularity
SAME_POSITION = 1e-12  # rad: joints this close are in the same place
MAX_MOTION_S = 30.0  # a motion planned longer than this is refused (a slow crawl blocks the arm)
RETRY_MARGIN = 0.9999  # limits a hair lower for the one retry of a numerical failure


@dataclass(frozen=True)
class JointLimits:
    """Per-joint position, velocity, acceleration and jerk limits."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    @classmethod
    def from_config(cls, robot: RobotSection) -> JointLimits:
        """Limits of the robot section of the config."""
        return cls(
            *(
                np.asarray(v, dtype=float)
                for v in (
                    robot.min_position,
                    robot.max_position,
                    robot.max_velocity,
                    robot.max_acceleration,
                    robot.max_jerk,
                )
            )
        )

    def scaled(self, speed: float) -> JointLimits:
        """Limits for a speed factor: velocity * s, acceleration * s^2, jerk * s^3."""
        check_speed(speed)
        return JointLimits(
            self.lower,
            self.upper,
            self.velocity * speed,
            self.acceleration * speed**2,
            self.jerk * speed**3,
        )


@dataclass(frozen=True)
class LinearLimits:
    """Limits of the TCP along a straight line and of the rotation about the slerp axis."""

    velocity: float
    acceleration: float
    jerk: float
    angular_velocity: float
    angular_acceleration: float
    angular_jerk: float

    @classmethod
    def from_config(cls, robot: RobotSection) -> LinearLimits:
        """Linear limits of the robot section of the config."""
        return cls(
            robot.max_linear_velocity,
            robot.max_linear_acceleration,
            robot.max_linear_jerk,
            robot.max_angular_velocity,
            robot.max_angular_acceleration,
            robot.max_angular_jerk,
        )


class Trajectory(ABC):
    """A joint trajectory from t = 0 to `duration`."""

    duration: float

    @abstractmethod
    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at time t (clamped to [0, duration])."""

    def sample_all(self, dt: float) -> Samples:
        """Samples at k * dt, k = 0..ceil(duration / dt); the last one is the end state."""
        n = max(0, math.ceil(self.duration / dt - 1e-9))
        times = np.arange(n + 1) * dt
        rows = [self.sample(min(float(t), self.duration)) for t in times]
        return (times, *(np.array([r[i] for r in rows]) for i in range(3)))  # type: ignore[return-value]


class RuckigTrajectory(Trajectory):
    """A trajectory computed by Ruckig (analytic samples)."""

    def __init__(self, traj: _RuckigTrajectory) -> None:
        self._traj = traj
        self.duration = float(traj.duration)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at time t."""
        pos, vel, acc = self._traj.at_time(min(max(t, 0.0), self.duration))
        return np.asarray(pos), np.asarray(vel), np.asarray(acc)


class SampledTrajectory(Trajectory):
    """A trajectory given by samples at a fixed period (linear interpolation between)."""

    def __init__(self, dt: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        self.dt = dt
        self.q, self.qd, self.qdd = (
            np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, qd, qdd)
        )
        self.duration = (len(self.q) - 1) * dt

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated position, velocity and acceleration at time t."""
        x = min(max(t, 0.0), self.duration) / self.dt
        i = min(int(x), len(self.q) - 1)
        j = min(i + 1, len(self.q) - 1)
        f = x - i
        q, qd, qdd = ((1 - f) * a[i] + f * a[j] for a in (self.q, self.qd, self.qdd))
        return q, qd, qdd


# -- checks ------------------------------------------------------------------------------------
def check_speed(speed: float) -> None:
    """Raise `invalid` unless 0 < speed <= 1."""
    if not (isinstance(speed, int | float) and math.isfinite(speed) and 0 < speed <= 1):
        raise MotionError("invalid", f"speed must be in (0, 1], got {speed!r}")


def as_joint_vector(q: Sequence[float] | np.ndarray, n: int = 7) -> np.ndarray:
    """A finite float vector of n joints, or `invalid`."""
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise MotionError("invalid", f"joint target is not {n} numbers: {q!r}") from exc
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise MotionError("invalid", f"joint target must be {n} finite numbers, got {q!r}")
    return a


def check_positions(q: np.ndarray, limits: JointLimits, what: str = "target") -> None:
    """Raise `out_of_limits` when any joint of q (one or many rows) leaves its limits."""
    a = np.atleast_2d(q)
    bad = (a < limits.lower - 1e-9) | (a > limits.upper + 1e-9)
    if np.any(bad):
        row, joint = (int(v[0]) for v in np.nonzero(bad))
        raise MotionError(
            "out_of_limits",
            f"{what}: joint {joint + 1} at {a[row, joint]:.4f} rad "
            f"outside [{limits.lower[joint]:.3f}, {limits.upper[joint]:.3f}]",
        )


def finite_differences(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity, acceleration and jerk of a sampled path by backward differences."""
    qd = np.diff(q, axis=0) / dt
    qdd = np.diff(qd, axis=0) / dt
    return qd, qdd, np.diff(qdd, axis=0) / dt


def limit_ratio(q: np.ndarray, dt: float, limits: JointLimits) -> float:
    """The time scaling k >= 0 that brings the sampled path within the limits (<= 1: within)."""
    qd, qdd, qddd = finite_differences(q, dt)
    ratios = [0.0]
    if len(qd):
        ratios.append(float(np.max(np.abs(qd) / limits.velocity)))
    if len(qdd):
        ratios.append(math.sqrt(float(np.max(np.abs(qdd) / limits.acceleration))))
    if len(qddd):
        ratios.append(float(np.max(np.abs(qddd) / limits.jerk)) ** (1 / 3))
    return max(ratios)


# -- planners ----------------------------------------------------------------------------------
def _lowered(inp: InputParameter) -> InputParameter:
    """The same input with the acceleration and jerk limits RETRY_MARGIN lower."""
    out = InputParameter(inp.degrees_of_freedom)
    for name in ("control_interface", "synchronization", "current_position", "current_velocity",
                 "current_acceleration", "target_position", "target_velocity",
                 "target_acceleration", "max_velocity", "minimum_duration"):
        setattr(out, name, getattr(inp, name))
    out.max_acceleration = [v * RETRY_MARGIN for v in inp.max_acceleration]
    out.max_jerk = [v * RETRY_MARGIN for v in inp.max_jerk]
    return out


def check_duration(duration: float) -> None:
    """Refuse a motion longer than MAX_MOTION_S (`out_of_range`), before it is sampled."""
    if duration > MAX_MOTION_S:
        raise MotionError("out_of_range", f"the motion would take {duration:.1f} s; at most "
                          f"{MAX_MOTION_S:.0f} s (raise speed)")


def _calculate(inp: InputParameter, dofs: int) -> RuckigTrajectory:
    traj = _RuckigTrajectory(dofs)
    try:
        result = Ruckig(dofs).calculate(inp, traj)
    except RuckigError:
        # Ruckig's community build fails on some valid inputs by rounding (e.g. joint 6
        # from 1.2000000000000002 to 1.0 in a 7-joint move, "error in step 1"); the same
        # move a hair below the acceleration and jerk limits goes through
        try:
            result = Ruckig(dofs).calculate(_lowered(inp), traj)
        except RuckigError as exc2:
            raise MotionError("invalid", f"trajectory generation failed: {exc2}") from exc2
    except ValueError as exc:  # a result code the binding does not know (e.g. -101)
        raise MotionError("invalid", f"trajectory generation failed numerically: {exc}") from exc
    if result not in (Result.Working, Result.Finished):
        raise MotionError("invalid", f"trajectory generation failed: {result}")
    return RuckigTrajectory(traj)


def plan_joint_move(
    q0: Sequence[float] | np.ndarray,
    q1: Sequence[float] | np.ndarray,
    limits: JointLimits,
    speed: float = 1.0,
    dt: float | None = None,
    qd0: np.ndarray | None = None,
    qdd0: np.ndarray | None = None,
) -> RuckigTrajectory:
    """Time-optimal jerk-limited move q0 -> q1 (rest at the end) within the scaled limits.

    With dt, every sample at that period is checked against the position limits too.
    """
    start, goal = as_joint_vector(q0), as_joint_vector(q1)
    check_positions(goal, limits)
    # a joint already there to within rounding (1e-17 left by the last move's end) stays
    # exactly put: no profile of a rounding's length for Ruckig to synchronise
    start = np.where(np.abs(goal - start) < SAME_POSITION, goal, start)
    lim = limits.scaled(speed)
    check_duration(float(np.max(np.abs(goal - start) / lim.velocity)))  # a lower bound
    n = len(goal)
    inp = InputParameter(n)
    inp.current_position = list(start)
    inp.current_velocity = list(np.zeros(n) if qd0 is None else qd0)
    inp.current_acceleration = list(np.zeros(n) if qdd0 is None else qdd0)
    inp.target_position = list(goal)
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (
        list(lim.velocity),
        list(lim.acceleration),
        list(lim.jerk),
    )
    traj = _calculate(inp, n)
    check_duration(traj.duration)
    if dt is not None:
        check_positions(traj.sample_all(dt)[1], limits, "trajectory")
    return traj


def plan_brake(
    q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, limits: JointLimits
) -> RuckigTrajectory:
    """Shortest jerk-limited stop from (q, qd, qdd) to standstill (velocity interface)."""
    n = len(q)
    inp = InputParameter(n)
    inp.control_interface = ControlInterface.Velocity
    inp.synchronization = Synchronization.No  # every joint stops as fast as it can
    inp.current_position, inp.current_velocity, inp.current_acceleration = (
        list(map(float, q)),
        list(map(float, qd)),
        list(map(float, qdd)),
    )
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    inp.max_velocity = list(np.maximum(limits.velocity, np.abs(qd)))
    inp.max_acceleration = list(np.maximum(limits.acceleration, np.abs(qdd)))
    inp.max_jerk = list(limits.jerk)
    return _calculate(inp, n)


def _profile_1d(limits: tuple[float, float, float]) -> RuckigTrajectory:
    """Rest-to-rest profile of s from 0 to 1 with the given (v, a, j) limits of s."""
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([v] for v in limits)
    return _calculate(inp, 1)


def _line_profile(length: float, angle: float, linear: LinearLimits,
                  speed: float = 1.0) -> RuckigTrajectory:
    """Ruckig profile of the path parameter s of a line: the TCP limits over its length and turn.

    Velocity limits scale with `speed`, accelerations with speed², jerks with speed³ (the
    same motion, slower).
    """
    s_lim = []
    for lin, ang, power in (
        (linear.velocity, linear.angular_velocity, 1),
        (linear.acceleration, linear.angular_acceleration, 2),
        (linear.jerk, linear.angular_jerk, 3),
    ):
        cands = [lin * speed**power / length] if length > 1e-9 else []
        cands += [ang * speed**power / angle] if angle > 1e-9 else []
        s_lim.append(min(cands))
    return _profile_1d((s_lim[0], s_lim[1], s_lim[2]))


def linear_min_duration(T0: np.ndarray, T1: np.ndarray, linear: LinearLimits) -> float:
    """Ruckig's minimum time of a straight TCP move T0 -> T1 at full speed (the TCP limits)."""
    length = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    angle = rotation_angle(T0[:3, :3].T @ T1[:3, :3])
    if length < 1e-6 and angle < 1e-6:
        return 0.0
    return float(_line_profile(length, angle, linear).duration)


def _line_knots(T0: np.ndarray, T1: np.ndarray, q_start: np.ndarray, ik: IkStep,
                length: float, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Joints along the line by IK at knots every KNOT_M (and KNOT_RAD): (s, q) of the knots.

    IK runs once per knot; the samples of every time scaling are interpolated between knots
    (within 10 µm of the line).
    """
    m = max(2, math.ceil(length / KNOT_M), math.ceil(angle / KNOT_RAD))
    s_knots = np.linspace(0.0, 1.0, m + 1)
    q_knots = [q_start]
    for s_k in s_knots[1:]:
        q = ik(interpolate_pose(T0, T1, float(s_k)), q_knots[-1])
        if q is None:
            at = interpolate_pose(T0, T1, float(s_k))[:3, 3]
            raise MotionError(
                "unreachable", f"the line leaves the reachable space at {np.round(at, 3).tolist()}"
            )
        q_knots.append(np.asarray(q, dtype=float))
    return s_knots, np.array(q_knots)


def plan_linear_move(
    T0: np.ndarray,
    T1: np.ndarray,
    q0: np.ndarray,
    ik: IkStep,
    limits: JointLimits,
    linear: LinearLimits,
    speed: float,
    dt: float,
) -> tuple[SampledTrajectory, list[np.ndarray]]:
    """Straight TCP line T0 -> T1 (lerp + slerp along a Ruckig s(t)), joints by IK per sample,
    stretched in time until every joint's sampled velocity, acceleration and jerk fit.

    Returns the trajectory and the TCP pose of every sample.
    """
    check_speed(speed)
    jl = limits.scaled(speed)
    length = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    angle = rotation_angle(T0[:3, :3].T @ T1[:3, :3])
    q_start = as_joint_vector(q0)
    if length < 1e-6 and angle < 1e-6:
        z = np.zeros((1, len(q_start)))
        return SampledTrajectory(dt, q_start[None, :], z, z), [T0]
    check_duration(max(length / (linear.velocity * speed),
                       angle / (linear.angular_velocity * speed)))  # a lower bound
    profile = _line_profile(length, angle, linear, speed)
    check_duration(profile.duration)
    s_knots, Q = _line_knots(T0, T1, q_start, ik, length, angle)
    check_positions(Q, limits, "linear path")
    spline = CubicSpline(s_knots, Q, axis=0)  # C2 in s, so sampled jerk stays finite
    k = 1.0
    for _ in range(8):
        n = max(1, math.ceil(profile.duration * k / dt - 1e-9))
        s_samples = np.array([
            min(max(float(profile.sample(min(i * dt / k, profile.duration))[0][0]), 0.0), 1.0)
            for i in range(n + 1)
        ])
        qs = spline(s_samples)
        qs[0] = q_start
        poses = [interpolate_pose(T0, T1, float(s)) for s in s_samples]
        ratio = limit_ratio(qs, dt, jl)
        if ratio <= 1.0:
            qd, qdd = _central_derivatives(qs, dt)
            logger.debug(
                "linear move %.3f m, %.2f rad: %.3f s (time scale %.2f)", length, angle, n * dt, k
            )
            return SampledTrajectory(dt, qs, qd, qdd), poses
        k *= ratio * 1.02
        if k > MAX_TIME_SCALE:
            break
        check_duration(profile.duration * k)
    raise MotionError(
        "unreachable",
        "the line passes too close to a singularity to be followed within the joint limits",
    )


def _central_derivatives(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration setpoints of a sampled path (zero at both ends)."""
    qd, qdd = np.zeros_like(q), np.zeros_like(q)
    if len(q) > 2:
        qd[1:-1] = (q[2:] - q[:-2]) / (2 * dt)
        qdd[1:-1] = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    return qd, qdd


# -- blending ----------------------------------------------------------------------------------
BLEND_TRIES = 6  # switch-over points tried on each side of a corner


def _state(samples: Samples, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return samples[1][i], samples[2][i], samples[3][i]


def _connection(
    start: tuple[np.ndarray, np.ndarray, np.ndarray],
    goal: tuple[np.ndarray, np.ndarray, np.ndarray],
    limits: JointLimits,
    duration: float | None = None,
) -> RuckigTrajectory | None:
    """The fastest jerk-limited motion from one moving state to another (or None)."""
    n = len(start[0])
    inp = InputParameter(n)
    inp.current_position, inp.current_velocity, inp.current_acceleration = (
        [float(v) for v in x] for x in start)
    inp.target_position, inp.target_velocity, inp.target_acceleration = (
        [float(v) for v in x] for x in goal)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (
        list(limits.velocity), list(limits.acceleration), list(limits.jerk))
    if duration is not None:
        inp.minimum_duration = duration
    try:
        return _calculate(inp, n)
    except MotionError:
        return None


def blend(a: Samples, b: Samples, limits: JointLimits, dt: float,
          max_share: float = 0.4) -> tuple[Samples, slice]:
    """One motion through the corner where a ends and b begins, without stopping there.

    The arm leaves a before its end and joins b after its start, moving all the time:
    the connection between the two moving states is Ruckig's, so it keeps the velocity,
    acceleration and jerk limits. Of the switch-over points tried (within `max_share` of
    either segment) the pair that ends soonest wins. Before and after the connection
    the motion is exactly a's and b's, so b's last part (a straight line's end) is kept.
    Returns the samples and the slice of them that is the connection (empty: no gain,
    b follows a's stop); the caller checks the connection's positions and path.
    """
    na, nb = len(a[1]), len(b[1])
    stop = (na - 1) + (nb - 1)  # samples after the first when b follows a's stop
    best: tuple[int, int, int] | None = None
    for ka in sorted({round(max_share * (na - 1) * (j + 1) / BLEND_TRIES)
                      for j in range(BLEND_TRIES)}):
        for kb in sorted({round(max_share * (nb - 1) * (j + 1) / BLEND_TRIES)
                          for j in range(BLEND_TRIES)}):
            if ka < 1 or kb < 1:
                continue
            conn = _connection(_state(a, na - 1 - ka), _state(b, kb), limits)
            if conn is None:
                continue
            steps = math.ceil(conn.duration / dt - 1e-9)
            total = (na - 1 - ka) + steps + (nb - 1 - kb)
            if total < stop and (best is None or total < best[2]):
                best = (ka, kb, total)
    if best is not None:
        ka, kb, _ = best
        i = na - 1 - ka
        steps = best[2] - i - (nb - 1 - kb)
        conn = _connection(_state(a, i), _state(b, kb), limits, duration=steps * dt)
        if conn is not None and math.ceil(conn.duration / dt - 1e-9) == steps:
            rows = [conn.sample(j * dt) for j in range(steps)]
            parts = [(x[:i], np.array([r[c] for r in rows]), y[kb:])
                     for c, (x, y) in enumerate(zip(a[1:], b[1:], strict=True))]
            q, qd, qdd = (np.concatenate(p) for p in parts)
            return (np.arange(len(q)) * dt, q, qd, qdd), slice(i, i + steps)
    return chain(a, b, dt), slice(na, na)


def chain(a: Samples, b: Samples, dt: float) -> Samples:
    """b after a, stopping between (b starts at rest where a ends)."""
    q, qd, qdd = (np.concatenate((x, y[1:])) for x, y in zip(a[1:], b[1:], strict=True))
    return np.arange(len(q)) * dt, q, qd, qdd
