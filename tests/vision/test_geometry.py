"""Axis-angle arithmetic of symmetric pellets, and cylinder silhouettes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.vision.camera import CameraModel
from cell.vision.evaluate import axis_diff_deg
from cell.vision.geometry import axis_error, edge_lines, silhouettes, wrap_pi
from sim.render import intrinsics, look_at


def test_axis_error_is_symmetric_and_modulo_pi() -> None:
    rng = np.random.default_rng(0)
    for a, b in rng.uniform(-4 * math.pi, 4 * math.pi, size=(200, 2)):
        e = axis_error(a, b)
        assert 0.0 <= e <= math.pi / 2 + 1e-12
        assert math.isclose(e, axis_error(b, a), abs_tol=1e-12)
        assert math.isclose(e, axis_error(a + math.pi, b), abs_tol=1e-9)
        assert math.isclose(e, axis_error(a, b - 3 * math.pi), abs_tol=1e-9)
        assert math.isclose(math.degrees(e), axis_diff_deg(a, b), abs_tol=1e-7)
    assert axis_error(0.0, math.pi) < 1e-12
    assert math.isclose(axis_error(0.1, math.pi - 0.1), 0.2, abs_tol=1e-12)
    assert math.isclose(axis_error(0.0, math.pi / 2), math.pi / 2, abs_tol=1e-12)


def test_wrap_pi_range() -> None:
    for a in np.linspace(-10, 10, 101):
        w = wrap_pi(float(a))
        assert 0.0 <= w < math.pi
        assert math.isclose(math.cos(2 * w), math.cos(2 * a), abs_tol=1e-9)


def test_match_reports_the_inclination_error() -> None:
    from cell.vision.evaluate import match
    from cell.vision.pose import Detection

    truth = [{"id": 1, "state": "slant", "position": [0.0, 0.0, 0.02], "inclination": 0.7,
              "quat": [0.0, 0.0, 0.0, 1.0], "touching": [2]}]
    slant = Detection("slant", (0.0, 0.0), (0.001, 0.0, 0.02), 0.0, 0.65, True, "heuristic", 1.0)
    flat = Detection("sleeping", (0.0, 0.0), (0.001, 0.0, 0.01), 0.0, 0.0, True, "heuristic", 1.0)
    (m,), missed, false = match([slant], truth)
    assert not missed and false == 0
    assert math.isclose(m.inclination_error_deg, math.degrees(0.05), abs_tol=1e-9)
    (m,), _, _ = match([flat], truth)
    assert math.isclose(m.inclination_error_deg, math.degrees(0.7), abs_tol=1e-9)


def test_one_silhouette_is_the_batched_one() -> None:
    """A cylinder alone (scalar frame) gets exactly the polygon it gets in a batch."""
    cam = CameraModel(intrinsics(640, 480, 60.0), np.zeros(5), look_at([0, 0, 0.4], [0, 0, 0]))
    rng = np.random.default_rng(1)
    centers = rng.normal(0.0, 0.08, (40, 3))
    axes = rng.normal(0.0, 1.0, (40, 3))
    axes[::4, :2] *= 0.01  # nearly vertical: the other branch of the rim's frame
    batched = silhouettes(cam, centers, axes, 0.02, 0.03)
    for c, a, poly in zip(centers, axes, batched, strict=True):
        alone = silhouettes(cam, c, a, 0.02, 0.03)[0]
        assert alone.dtype == poly.dtype and np.array_equal(alone, poly)


def test_edge_lines_pad_short_polygons() -> None:
    """Padded edges never hold a point outside; real edges are the polygon's own."""
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    triangle = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    nrm, off = edge_lines([square, triangle])
    assert nrm.shape == (2, 4, 2) and off.shape == (2, 4)
    assert np.isinf(off[1]).sum() == 1 and np.isfinite(off[0]).all()  # the one padding edge
    inside, outside = np.array([0.3, 0.3]), np.array([0.9, 0.9])
    depth = (nrm @ inside - off).max(axis=1)  # signed distance: inside, to the nearest edge
    assert depth.tolist() == pytest.approx([-0.3, (0.3 + 0.3 - 1) / math.sqrt(2)])
    assert (nrm[1] @ outside - off[1]).max() > 0
