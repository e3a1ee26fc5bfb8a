"""The nudge that stirs a blocked clutter: inwards first, then turned, never outwards."""

from __future__ import annotations

import math

import numpy as np

from cell.config import CellConfig
from trees.plan import MAX_NUDGES, nudge_plan


def test_nudges_turn_and_never_push_outwards() -> None:
    cfg = CellConfig()
    dets = [{"position": [0.08, 0.05, 0.01]}, {"position": [0.10, 0.06, 0.01]}]
    centroid = np.array([0.09, 0.055])
    dirs = []
    for attempt in range(1, MAX_NUDGES + 1):
        plan = nudge_plan(cfg, dets, attempt)
        start = np.array(plan["path"][0])
        end = np.array([plan["grasp"]["x"], plan["grasp"]["y"]])
        u = (end - start) / np.linalg.norm(end - start)
        # the sweep never heads for the rim (clipping to the tray may tilt it a few degrees)
        assert float(u @ centroid) / float(np.linalg.norm(centroid)) < math.sin(math.radians(10))
        half = cfg.sim.layout.pick_area_size / 2
        assert np.all(np.abs(start) < half) and np.all(np.abs(end) < half)
        assert plan["push_only"] and plan["case"] == "nudge"
        dirs.append(math.atan2(u[1], u[0]))
    assert len({round(d, 3) for d in dirs}) == MAX_NUDGES  # each one another way
