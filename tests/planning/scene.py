"""Synthetic detections for the planning tests, placed in a selected pellet's frame."""

from __future__ import annotations

import math

from cell.planning import Obs, PlanParams

PARAMS = PlanParams()
D, L = PARAMS.diameter, PARAMS.length
# Section centre offsets of a sleeping pellet with the default footprint (16 x 58 mm).
CU = L / 2 + PARAMS.end_gap + PARAMS.finger_depth / 2  # 0.032
CV = D / 2 + (PARAMS.open_span + 2 * PARAMS.finger_width) / 2  # 0.039


def sleeping(x: float, y: float, yaw: float, score: float = 0.9) -> Obs:
    """A sleeping pellet lying on the table."""
    return Obs("sleeping", (x, y, D / 2), yaw % math.pi, 0.0, False, score)


def standing(x: float, y: float, score: float = 0.9) -> Obs:
    """A standing pellet."""
    return Obs("standing", (x, y, L / 2), None, math.pi / 2, False, score)


def slant(x: float, y: float, yaw: float, incl: float, score: float = 0.9,
          rise_yaw: float | None = None) -> Obs:
    """A slant pellet with its centre at the height it would have leaning at incl."""
    z = D / 2 * math.cos(incl) + L / 2 * math.sin(incl)
    return Obs("slant", (x, y, z), yaw % math.pi, incl, True, score, rise_yaw)


def at(origin: tuple[float, float], yaw: float, u: float, v: float) -> tuple[float, float]:
    """World xy of a point given in the frame of a pellet at origin with axis yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    return origin[0] + u * c - v * s, origin[1] + u * s + v * c
