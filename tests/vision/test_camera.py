"""Camera model: pixel → table plane → pixel round trips."""

from __future__ import annotations

import numpy as np
import pytest

from cell.vision.camera import CameraModel
from sim.render import intrinsics, look_at


@pytest.mark.parametrize("dist", [np.zeros(5), np.array([-0.12, 0.05, 0.001, -0.0008, 0.0])])
def test_pixel_to_plane_and_project_round_trip(dist: np.ndarray) -> None:
    K = intrinsics(640, 480, 50.0)
    T = look_at([0.05, -0.12, 0.38], [0.0, 0.0, 0.0])  # tilted view
    cam = CameraModel(K, dist, T)
    rng = np.random.default_rng(1)
    px = np.c_[rng.uniform(20, 620, 50), rng.uniform(20, 460, 50)]
    for z in (0.0, 0.01, 0.04):
        pts = cam.pixel_to_plane(px, z)
        assert np.allclose(pts[:, 2], z)
        back = cam.project(pts)
        tol = 1e-6 if not dist.any() else 0.05
        assert np.abs(back - px).max() < tol
    # a world point in front of the camera projects to a pixel whose ray goes through it
    p = np.array([[0.02, 0.03, 0.01]])
    ray = cam.rays(cam.project(p))[0]
    to_p = (p[0] - cam.center) / np.linalg.norm(p[0] - cam.center)
    angle_deg = np.degrees(np.arccos(min(1.0, float(ray @ to_p))))
    assert angle_deg < (1e-3 if not dist.any() else 0.01)
    assert cam.depth_of(p[0]) > 0


def test_straight_down_camera_maps_image_x_to_world_x() -> None:
    K = intrinsics(640, 480, 50.0)
    cam = CameraModel(K, np.zeros(5), look_at([0, 0, 0.4], [0, 0, 0]))
    a, b = cam.pixel_to_plane(np.array([[320.0, 239.0], [420.0, 239.0]]), 0.0)
    assert np.allclose(a, [0, 0, 0], atol=1e-9)
    assert b[0] > 0 and abs(b[1]) < 1e-9
    assert np.isclose(b[0], 100 * 0.4 / K[0, 0])
