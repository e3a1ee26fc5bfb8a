"""Axis-angle arithmetic of symmetric pellets."""

from __future__ import annotations

import math

import numpy as np

from cell.vision.evaluate import axis_diff_deg
from cell.vision.geometry import axis_error, wrap_pi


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
