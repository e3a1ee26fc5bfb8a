"""Cluster pellets refined against the blob's outline (cell.vision.refine), on synthetic blobs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cell.vision.cluster import PoseHypothesis
from cell.vision.geometry import axis_error, axis_vector, signed_distances, silhouettes
from cell.vision.pipeline import single_area_px
from cell.vision.pose import PelletSpec
from cell.vision.refine import LyingPose, _median, evidence, refine_cluster
from cell.vision.segmentation import segment
from tests.vision.test_pose import _camera, _pellets_image, _slant_on_base

SPEC = PelletSpec(0.020, 0.040)


def test_signed_distances_of_points_to_convex_polygons() -> None:
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    triangle = np.array([[0.0, 0.0], [0.0, 4.0], [4.0, 0.0]])  # the other orientation
    pts = np.array([[5.0, 5.0], [12.0, 5.0], [5.0, -1.0], [0.5, 5.0], [1.0, 1.0]])
    d = signed_distances(pts, [square, triangle])
    assert d[0] == pytest.approx([-5.0, 2.0, 1.0, -0.5, -1.0])
    # inside and off an edge exact; beyond a vertex the nearest edge line's distance
    assert d[1, 4] == pytest.approx(-1.0) and d[1, 2] == pytest.approx(1.0)
    assert d[1, 1] == pytest.approx(13.0 / math.sqrt(2))  # to the line x + y = 4


@pytest.mark.parametrize("incl_deg", [0.0, 40.0])
def test_lying_pose_round_trip(incl_deg: float) -> None:
    """A pose from a centre and an axis of either sign gives the same centre back, axis rising."""
    pose = LyingPose(0.01, -0.02, math.radians(30), math.radians(incl_deg))
    c, a = pose.center_axis(SPEC)
    assert c[2] >= SPEC.diameter / 2 * math.cos(pose.inclination) - 1e-12
    for sign in (1.0, -1.0):
        back = LyingPose.of(c, sign * a, SPEC)
        c2, a2 = back.center_axis(SPEC)
        assert np.allclose(c2, c) and np.allclose(abs(float(a2 @ a)), 1.0)
        if incl_deg:
            assert np.allclose(a2, a)


def _blob(pellets: list[tuple[np.ndarray, np.ndarray]], seed: int) -> np.ndarray:
    """The segmented blob's outline (frame pixels) of synthetic pellets."""
    cam = _camera()
    rgb = _pellets_image(cam, SPEC, pellets, seed)
    _, regions = segment(rgb, "nayar", single_area_px(cam, SPEC))
    assert len(regions) == 1
    x, y = regions[0].bbox[:2]
    contours, _ = cv2.findContours(regions[0].mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    return np.vstack([c.reshape(-1, 2) for c in contours]).astype(np.float64) + [x, y]


def test_outline_points_go_to_the_pellet_they_lie_on() -> None:
    cam = _camera()
    a = (np.array([0.0, 0.0, 0.01]), axis_vector(0.0, 0.0))
    b = (np.array([0.03, 0.012, 0.01]), axis_vector(math.pi / 2, 0.0))
    outline = _blob([a, b], 1)
    polys = silhouettes(cam, np.array([a[0], b[0]]), np.array([a[1], b[1]]), 0.020, 0.040)
    owner, _ = evidence(outline, polys)
    assert np.count_nonzero(owner == 0) > 100 and np.count_nonzero(owner == 1) > 100
    # where the two silhouettes meet, the outline belongs to neither alone
    both = np.all(np.abs(signed_distances(outline, polys)) < 2.0, axis=0)
    assert both.any() and np.all(owner[both] == -1)


@pytest.mark.parametrize("incl_deg", [35.0, 48.0])
def test_refinement_recovers_a_slant_and_its_support(incl_deg: float) -> None:
    """Started 1.5° and 0.8 mm off (and 5° in inclination), both pellets come back close."""
    cam = _camera()
    base = (np.array([0.02, 0.01, SPEC.diameter / 2]), axis_vector(math.radians(25), 0.0))
    slant = _slant_on_base(SPEC, (0.02, 0.01), math.radians(25), math.radians(incl_deg), 0.004)
    outline = _blob([base, slant], 2)
    start = []
    for (c, a), dyaw, dth in ((base, 1.5, 0.0), (slant, -1.5, 5.0)):
        p = LyingPose.of(c, a, SPEC)
        p = LyingPose(p.x + 0.0008, p.y - 0.0004, p.yaw + math.radians(dyaw),
                      p.inclination + math.radians(dth) if p.inclination > 0.01 else 0.0)
        c2, a2 = p.center_axis(SPEC)
        start.append(PoseHypothesis("lying", c2, a2, p.inclination))
    out = refine_cluster(cam, SPEC, outline, start)
    for (c, a), h in zip((base, slant), out, strict=True):
        yaw_err = axis_error(math.atan2(h.axis[1], h.axis[0]), math.atan2(a[1], a[0]))
        assert math.degrees(yaw_err) < 0.4
        assert 1000 * np.linalg.norm(h.center - c) < 0.4
    assert abs(math.degrees(out[1].inclination) - incl_deg) < 1.5
    assert out[0].inclination == 0.0


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 256, 301])
def test_median_is_numpys(n: int) -> None:
    values = np.random.default_rng(n).normal(0.0, 1.0, n)
    assert _median(values) == float(np.median(values))
    values[n // 2] = math.inf
    assert _median(values) == float(np.median(values))
