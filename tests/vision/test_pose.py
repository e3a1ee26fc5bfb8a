"""Isolated-pellet pose (SVD of the blob) on synthetic rotated-rectangle images."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cell.vision.camera import CameraModel
from cell.vision.geometry import axis_error, image_angle_to_yaw
from cell.vision.pipeline import single_area_px
from cell.vision.pose import PelletSpec, isolated_pose
from cell.vision.segmentation import segment
from sim.render import intrinsics, look_at

SUPERSAMPLE = 8


def _rectangle_image(centre: tuple[float, float], size: tuple[float, float], angle_deg: float,
                     seed: int) -> np.ndarray:
    """A dark anti-aliased rotated rectangle on a lit table (RGB8, 640×480, with noise)."""
    s = SUPERSAMPLE
    big = np.full((480 * s, 640 * s), 200, np.uint8)
    box = cv2.boxPoints((((centre[0] + 0.5) * s - 0.5, (centre[1] + 0.5) * s - 0.5),
                         (size[0] * s, size[1] * s), angle_deg))
    cv2.fillPoly(big, [np.round(box).astype(np.int32)], 12)
    grey = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA).astype(np.float32)
    grey += np.random.default_rng(seed).normal(0, 1.5, grey.shape)
    grey = np.clip(grey, 0, 255).astype(np.uint8)
    return np.dstack([grey] * 3)


@pytest.mark.parametrize("angle_deg", [0.0, 17.0, 33.5, 61.0, 90.0, 118.0, 151.0, 172.5])
def test_svd_axis_of_rotated_rectangle(angle_deg: float) -> None:
    K = intrinsics(640, 480, 50.0)
    cam = CameraModel(K, np.zeros(5), look_at([0.0, 0.0, 0.40], [0.0, 0.0, 0.0]))
    spec = PelletSpec(0.020, 0.040)
    f_px = cam.focal() / (0.40 - spec.diameter / 2)
    centre = (301.3, 262.7)
    rgb = _rectangle_image(centre, (spec.length * f_px, spec.diameter * f_px), angle_deg,
                           int(angle_deg * 10))
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    mask, regions = segment(rgb, "nayar", single_area_px(cam, spec))
    assert len(regions) == 1 and not regions[0].cluster
    det = isolated_pose(gray, mask, regions[0], cam, spec)
    assert det.state == "sleeping" and det.yaw is not None
    want = image_angle_to_yaw(cam, np.array(centre), math.radians(angle_deg), spec.diameter / 2)
    assert math.degrees(axis_error(det.yaw, want)) < 0.5
    # the centre lands near the rectangle's (a rectangle is not quite a cylinder's silhouette
    # seen off-axis, so the perspective refinement moves it a little), at the axis height
    ground = cam.pixel_to_plane(np.array([centre]), spec.diameter / 2)[0]
    assert np.hypot(*(np.asarray(det.position)[:2] - ground[:2])) < 0.001
    assert abs(det.position[2] - spec.diameter / 2) < 1e-6
