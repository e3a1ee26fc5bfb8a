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
