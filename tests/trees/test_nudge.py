"""The nudge that stirs a blocked clutter: inwards first, then turned, never outwards."""

from __future__ import annotations

import math

import numpy as np
import py_trees
from py_trees.common import Access, Status

from cell.config import CellConfig
from tests.trees.conftest import FakeDriver, make_tree, tick_until_done
from trees.bus_action import Context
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


def _push_only_plan(case: str) -> dict[str, object]:
    return {"index": -1, "target": None, "case": case, "track": None, "push_only": True,
            "grasp": {"x": 0.0, "y": 0.0, "z": 0.012, "yaw": 0.0},
            "path": [[-0.05, 0.0]], "pushes": [], "reason": case}


def test_a_nudge_sweeps_with_closed_fingers_a_push_with_open_ones(
    driver: FakeDriver, ctx: Context
) -> None:
    from trees.pick import create_push_only

    writer = py_trees.blackboard.Client(name="test-plan")
    writer.register_key("/plan/pick", access=Access.WRITE)
    for case, command in (("nudge", "close"), ("2b", "open")):
        writer.set("/plan/pick", _push_only_plan(case))
        driver.grips.clear()
        tree = make_tree(create_push_only(ctx.cfg), ctx)
        assert tick_until_done(tree) == Status.SUCCESS
        assert [g["command"] for g in driver.grips] == [command]
        assert len(driver.moves) >= 3  # approach, the sweep, back up
