"""Camera model: pixel → table plane → pixel round trips."""

from __future__ import annotations

import cv2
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


def _reference(cam: CameraModel, px: np.ndarray, z: float | np.ndarray,
               pts: np.ndarray) -> dict[str, np.ndarray]:
    """The camera's results by the plain formulas, every matrix derived afresh."""
    K, dist, T = cam.K, cam.dist, cam.T_world_camera
    if np.any(dist):
        xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    else:
        h = np.c_[px, np.ones(len(px))] @ np.linalg.inv(K).T
        xy = h[:, :2] / h[:, 2:3]
    d = np.c_[xy, np.ones(len(xy))] @ T[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = T[:3, 3]
    T_cw = np.linalg.inv(T)
    if np.any(dist):
        rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
        uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, T_cw[:3, 3], K, dist)
        uv = uv.reshape(-1, 2)
    else:
        pc = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
        uv = (pc[:, :2] / pc[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    return {
        "undistort": xy,
        "rays": d,
        "pixel_to_plane": c + d * ((np.asarray(z) - c[2]) / d[:, 2])[:, None],
        "project": uv,
        "depth_of": np.array((T_cw[:3, :3] @ pts[0] + T_cw[:3, 3])[2]),
    }


@pytest.mark.parametrize("distorted", [False, True])
def test_cached_matrices_give_the_plain_formulas_results(distorted: bool) -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        K = intrinsics(640, 480, float(rng.uniform(30, 70)))
        T = look_at([*rng.uniform(-0.2, 0.2, 2), rng.uniform(0.25, 0.6)],
                    [*rng.uniform(-0.05, 0.05, 2), 0.0])
        dist = rng.normal(0, [0.1, 0.05, 1e-3, 1e-3, 0.0]) if distorted else np.zeros(5)
        cam = CameraModel(K, dist, T)
        n = int(rng.integers(1, 120))  # beyond 32 rows project and rays use np.dot
        px = np.c_[rng.uniform(0, 640, n), rng.uniform(0, 480, n)]
        z = rng.uniform(0, 0.05, n) if n % 2 else float(rng.uniform(0, 0.05))
        pts = np.c_[rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(0, 0.05, n)]
        want = _reference(cam, px, z, pts)
        for _ in range(2):  # the second time from the cached matrices
            got = {
                "undistort": cam.undistort(px),
                "rays": cam.rays(px),
                "pixel_to_plane": cam.pixel_to_plane(px, z),
                "project": cam.project(pts),
                "depth_of": np.array(cam.depth_of(pts[0])),
            }
            for key, value in want.items():
                assert got[key].shape == value.shape, key
                np.testing.assert_allclose(got[key], value, rtol=0, atol=1e-12, err_msg=key)
