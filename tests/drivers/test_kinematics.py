"""Kinematic model: FK/IK round trip, limits, self-collision, capture pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.config import CellConfig
from drivers.bullet.kinematics import Kinematics
from drivers.bullet.kuka_model import (
    capture_camera_pose,
    capture_pose,
    mount_transform,
    tcp_transform,
)
from drivers.errors import MotionError
from drivers.transforms import pose_error


def test_fk_ik_round_trip(kin: Kinematics, cfg: CellConfig) -> None:
    rng = np.random.default_rng(3)
    home = np.array(cfg.robot.home)
    for _ in range(5):
        q = home + rng.uniform(-0.6, 0.6, 7)
        T = kin.fk(q)
        q2 = kin.ik(T, home)
        dp, dr = pose_error(kin.fk(q2), T)
        assert dp < 2e-4 and dr < math.radians(0.1)
        assert kin.within_limits(q2)


def test_frames_agree(kin: Kinematics, cfg: CellConfig) -> None:
    q = np.array(cfg.robot.home)
    F = kin.fk(q, "flange")
    np.testing.assert_allclose(kin.fk(q, "tcp"), F @ tcp_transform(cfg), atol=1e-6)
    np.testing.assert_allclose(kin.fk(q, "camera"), F @ mount_transform(cfg), atol=1e-6)


def test_home_and_capture_pose_reachable(kin: Kinematics, cfg: CellConfig) -> None:
    home = np.array(cfg.robot.home)
    assert kin.self_collision(home) == []
    q = kin.ik(capture_pose(cfg), home)
    assert kin.self_collision(q) == []
    cam = kin.fk(q, "camera")
    np.testing.assert_allclose(cam, capture_camera_pose(cfg), atol=1e-3)
    assert cam[2, 2] == pytest.approx(-1.0, abs=1e-6)  # looking straight down
    assert cam[2, 3] == pytest.approx(cfg.camera.capture_height, abs=2e-4)


def test_unreachable_pose(kin: Kinematics, cfg: CellConfig) -> None:
    T = np.eye(4)
    T[:3, 3] = [1.5, 0.0, 0.3]
    with pytest.raises(MotionError) as err:
        kin.ik(T, cfg.robot.home)
    assert err.value.code == "unreachable"


def test_self_collision_and_limits(kin: Kinematics) -> None:
    hits = kin.self_collision([0, 1.5, 0, -2.09, 0, 1.2, 0])  # gripper folded into the base
    assert ("base", "gripper_palm") in hits
    assert kin.within_limits([0, 0, 0, 0, 0, 0, 3.0])
    assert not kin.within_limits([0, 0, 0, 0, 0, 0, 3.1])


def test_the_broad_phase_finds_every_self_collision_the_exhaustive_check_finds(
    kin: Kinematics, cfg: CellConfig
) -> None:
    """The bounding-box broad phase only skips pairs the margin cannot reach."""
    rng = np.random.default_rng(7)
    margin = cfg.robot.self_collision_margin
    home = np.asarray(cfg.robot.home)
    colliding = 0
    for k in range(300):
        q = (rng.uniform(kin.lower, kin.upper) if k % 2
             else np.clip(home + rng.normal(0.0, 0.5, 7), kin.lower, kin.upper))
        width = float(rng.uniform(0.0, cfg.robot.gripper_max_width))
        found = kin.self_collision(q, width)
        every = [(kin._name(a), kin._name(b)) for a, b in kin._pairs
                 if kin._pair_distance((a, b), margin) is not None]  # at q, set just above
        assert sorted(found) == sorted(every), np.round(q, 3).tolist()
        colliding += bool(every)
    assert 10 < colliding < 290  # both kinds were tried
