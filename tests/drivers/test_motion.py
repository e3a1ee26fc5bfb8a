"""Pure trajectory tests: Ruckig joint moves, braking, speed scaling, linear moves (no sim)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.config import CellConfig
from drivers.errors import MotionError
from drivers.motion import (
    JointLimits,
    LinearLimits,
    blend,
    finite_differences,
    limit_ratio,
    plan_brake,
    plan_joint_move,
    plan_linear_move,
)
from drivers.transforms import interpolate_pose, pose_to_matrix

DT = 1 / 240
TOL = 1 + 1e-6
CFG = CellConfig()
LIMITS = JointLimits.from_config(CFG.robot)
HOME = np.array(CFG.robot.home)
FAR = HOME + np.array([1.0, -0.5, 0.8, 0.9, -1.0, 0.5, 2.0])


def _within(qd: np.ndarray, qdd: np.ndarray, lim: JointLimits) -> None:
    assert np.all(np.abs(qd) <= lim.velocity * TOL)
    assert np.all(np.abs(qdd) <= lim.acceleration * TOL)


def test_joint_move_reaches_target_within_limits() -> None:
    traj = plan_joint_move(HOME, FAR, LIMITS, 1.0, dt=DT)
    t, q, qd, qdd = traj.sample_all(DT)
    assert 0 <= t[-1] - traj.duration < DT
    np.testing.assert_allclose(q[0], HOME, atol=1e-12)
    np.testing.assert_allclose(q[-1], FAR, atol=1e-9)
    np.testing.assert_allclose(qd[-1], 0, atol=1e-9)
    _within(qd, qdd, LIMITS)
    assert limit_ratio(q, DT, LIMITS) <= TOL  # finite differences of the samples, jerk too
    # Time-optimal: some joint reaches its velocity limit on this long move.
    assert np.max(np.abs(qd) / LIMITS.velocity) > 0.99


@pytest.mark.parametrize("speed", [0.25, 0.5])
def test_speed_scales_limits(speed: float) -> None:
    full = plan_joint_move(HOME, FAR, LIMITS, 1.0)
    slow = plan_joint_move(HOME, FAR, LIMITS, speed)
    assert slow.duration == pytest.approx(full.duration / speed, rel=1e-6)
    _, q, qd, qdd = slow.sample_all(DT)
    scaled = LIMITS.scaled(speed)
    _within(qd, qdd, scaled)
    assert limit_ratio(q, DT, scaled) <= TOL


def test_brake_reaches_standstill_within_limits() -> None:
    _, q, qd, qdd = plan_joint_move(HOME, FAR, LIMITS, 1.0).sample_all(DT)
    i = int(np.argmax(np.max(np.abs(qd), axis=1)))  # fastest moment
    brake = plan_brake(q[i], qd[i], qdd[i], LIMITS)
    _, bq, bqd, bqdd = brake.sample_all(DT)
    assert brake.duration < 0.5
    np.testing.assert_allclose(bqd[-1], 0, atol=1e-9)
    np.testing.assert_allclose(bqdd[-1], 0, atol=1e-9)
    _within(bqd, bqdd, LIMITS)
    _, _, jerk = finite_differences(bq, DT)
    assert np.all(np.abs(jerk) <= LIMITS.jerk * TOL)


@pytest.mark.parametrize(
    ("target", "code"),
    [
        (HOME + np.array([0, 0, 0, 0, 0, 0, 4.0]), "out_of_limits"),
        ([0.0, math.nan, 0, 0, 0, 0, 0], "invalid"),
        ([0.0, 1.0], "invalid"),
        ("garbage", "invalid"),
    ],
)
def test_joint_move_rejections(target: object, code: str) -> None:
    with pytest.raises(MotionError) as err:
        plan_joint_move(HOME, target, LIMITS)  # type: ignore[arg-type]
    assert err.value.code == code


def test_a_crawl_is_refused_before_it_is_sampled() -> None:
    with pytest.raises(MotionError) as info:
        plan_joint_move(HOME, FAR, LIMITS, 5e-5, dt=DT)
    assert info.value.code == "out_of_range" and "at most" in info.value.message
    assert plan_joint_move(HOME, FAR, LIMITS, 0.2, dt=DT).duration < 30.0  # slow, not a crawl


@pytest.mark.parametrize("speed", [0.0, 1.5, math.nan])
def test_bad_speed(speed: float) -> None:
    with pytest.raises(MotionError) as err:
        plan_joint_move(HOME, FAR, LIMITS, speed)
    assert err.value.code == "invalid"


def _fake_ik(T: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """A smooth nonlinear 'arm': joints grow fast near x = 0.2 so time scaling is needed."""
    x, y, z = T[:3, 3]
    return np.array([1.5 * math.atan(10 * (x - 0.2)), y, z, 0.0, 0.0, 0.0, 0.0])


def test_linear_move_time_scaled_within_joint_limits() -> None:
    T0 = pose_to_matrix([0.0, 0.0, 0.3, 0, 1, 0, 0])
    T1 = pose_to_matrix([0.4, 0.1, 0.2, 0, 1, 0, 0])
    lin = LinearLimits.from_config(CFG.robot)
    traj, poses = plan_linear_move(T0, T1, _fake_ik(T0, HOME), _fake_ik, LIMITS, lin, 1.0, DT)
    assert limit_ratio(traj.q, DT, LIMITS) <= 1.0
    np.testing.assert_allclose(poses[-1], T1, atol=1e-12)
    # Every sampled TCP is on the segment, and the joints follow it.
    for T in poses:
        s = np.dot(T[:3, 3] - T0[:3, 3], T1[:3, 3] - T0[:3, 3]) / np.sum((T1 - T0)[:3, 3] ** 2)
        np.testing.assert_allclose(T, interpolate_pose(T0, T1, s), atol=1e-12)
    # Joint 1 limits the speed here: the move is slower than the Cartesian limits alone allow.
    length = float(np.linalg.norm((T1 - T0)[:3, 3]))
    assert traj.duration > length / lin.velocity


def test_linear_move_unreachable() -> None:
    T0 = pose_to_matrix([0.0, 0.0, 0.3, 0, 1, 0, 0])
    T1 = pose_to_matrix([0.4, 0.0, 0.3, 0, 1, 0, 0])
    lin = LinearLimits.from_config(CFG.robot)

    def ik(T: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        return None if T[0, 3] > 0.2 else _fake_ik(T, seed)

    with pytest.raises(MotionError) as err:
        plan_linear_move(T0, T1, _fake_ik(T0, HOME), ik, LIMITS, lin, 1.0, DT)
    assert err.value.code == "unreachable"


def _samples(q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, ...]:
    return plan_joint_move(q0, q1, LIMITS).sample_all(DT)


def test_a_blend_cuts_the_corner_within_the_limits_and_keeps_both_ends() -> None:
    mid = HOME + np.array([0.6, 0.2, 0.0, 0.3, 0.0, 0.2, 0.5])
    end = mid + np.array([0.0, 0.3, 0.0, 0.2, 0.0, 0.3, 0.0])  # on the same way, not back
    a, b = _samples(HOME, mid), _samples(mid, end)
    (t, q, qd, _), conn = blend(a, b, LIMITS, DT)
    assert conn.stop > conn.start
    # sooner than stopping at `mid`, and within every limit, jerk too
    assert len(q) < len(a[1]) + len(b[1]) - 1
    assert limit_ratio(q, DT, LIMITS) <= TOL
    assert np.all(np.abs(qd) <= LIMITS.velocity * TOL)
    np.testing.assert_allclose(q[0], HOME, atol=1e-12)
    np.testing.assert_allclose(q[-1], end, atol=1e-9)
    # before the connection exactly a, after it exactly b, at least b's last 60 %
    np.testing.assert_allclose(q[:conn.start], a[1][:conn.start])
    tail = len(q) - conn.stop
    np.testing.assert_allclose(q[conn.stop:], b[1][-tail:], atol=1e-12)
    assert tail >= 0.6 * (len(b[1]) - 1)
    # and it does not stop on the way
    assert np.max(np.abs(qd[conn]), axis=1).min() > 0.05


def test_a_blend_that_gains_nothing_stops_between() -> None:
    mid = HOME + np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    a, back = _samples(HOME, mid), _samples(mid, HOME)
    (_, q, _, _), conn = blend(a, back, LIMITS, DT, max_share=0.0)
    assert conn.stop == conn.start and len(q) == len(a[1]) + len(back[1]) - 1
    np.testing.assert_allclose(q[len(a[1]) - 1], mid, atol=1e-12)  # it stops at mid
    (_, q2, _, _), _ = blend(a, back, LIMITS, DT)  # straight back: whatever it does, in limits
    assert limit_ratio(q2, DT, LIMITS) <= TOL
    np.testing.assert_allclose(q2[-1], HOME, atol=1e-9)


@pytest.mark.parametrize("a6", [1.2, np.nextafter(1.2, 2.0)])
def test_a_move_off_by_rounding_still_plans(a6: float) -> None:
    # the end of a move leaves joints a rounding off their targets; Ruckig's community
    # build failed on A6 at 1.2000000000000002 going to 1.0 ("error in step 1")
    start = np.array([-1.04e-17, 0.35, -1.73e-17, -1.6, -2.26e-17, a6, 1.04e-17])
    goal = [0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]
    traj = plan_joint_move(start, goal, LIMITS, dt=DT)
    assert 0.7 < traj.duration < 0.75
    np.testing.assert_allclose(traj.sample(traj.duration)[0], goal, atol=1e-9)
    assert limit_ratio(traj.sample_all(DT)[1], DT, LIMITS) <= TOL
