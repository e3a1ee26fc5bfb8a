"""Pellet facts: perception, the change-over and the ground truth draw the same lines."""

from __future__ import annotations

import math

import cv2
import numpy as np

from cell.bus.messages import HeldPellet
from cell.pellet import SLANT_MIN, SLANT_MIN_DEG
from cell.vision.camera import CameraModel
from cell.vision.geometry import axis_vector, silhouette
from cell.vision.pose import PelletSpec, single_area_px
from sim.render import intrinsics, look_at
from sim.truth import state_of
from trees.changeover import lays_down

EPS = math.radians(0.5)


def test_threshold_is_one_fact() -> None:
    assert math.isclose(SLANT_MIN, math.radians(SLANT_MIN_DEG))


def test_truth_and_change_over_split_at_the_slant_threshold() -> None:
    assert state_of(SLANT_MIN - EPS) == "sleeping"
    assert state_of(SLANT_MIN + EPS) == "slant"
    # (a slant pellet whose rising end is seen is stood up at once: laid flat only unseen)
    below = HeldPellet(upright=False, inclination=SLANT_MIN - EPS, sign=1.0, sign_known=False)
    above = HeldPellet(upright=False, inclination=SLANT_MIN + EPS, sign=1.0, sign_known=False)
    assert not lays_down(below) and lays_down(above)


def test_single_area_is_a_sleeping_pellets_silhouette() -> None:
    spec = PelletSpec(0.02, 0.04)
    cam = CameraModel(intrinsics(640, 480, 50.0), np.zeros(5), look_at([0, 0, 0.4], [0, 0, 0]))
    poly = silhouette(cam, np.array([0.0, 0.0, spec.diameter / 2]), axis_vector(0.0, 0.0),
                      spec.diameter, spec.length)
    drawn = float(cv2.contourArea(poly.astype(np.float32)))
    # d × L at the axis's depth; the rims' perspective adds a few per cent
    assert 0.95 < drawn / single_area_px(cam, spec) < 1.1
