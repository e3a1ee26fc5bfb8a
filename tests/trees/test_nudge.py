"""The nudge that stirs a blocked clutter: one pellet at a time, towards the tray centre."""

from __future__ import annotations

import numpy as np
import py_trees
from py_trees.common import Access, Status

from cell.config import CellConfig
from tests.trees.conftest import FakeDriver, make_tree, tick_until_done
from trees.bus_action import Context
from trees.plan import MAX_NUDGES, nudge_plan


def test_each_nudge_pushes_one_pellet_towards_the_centre() -> None:
    cfg = CellConfig()
    dets = [{"position": [0.08, 0.05, 0.01]}, {"position": [-0.10, 0.06, 0.01]},
            {"position": [0.0, -0.11, 0.01]}]
    by_distance = sorted((np.array(d["position"][:2]) for d in dets),
                         key=lambda q: -float(np.linalg.norm(q)))
    for attempt in range(1, MAX_NUDGES + 1):
        plan = nudge_plan(cfg, dets, attempt)
        target = by_distance[(attempt - 1) % len(dets)]
        start = np.array(plan["path"][0])
        end = np.array([plan["grasp"]["x"], plan["grasp"]["y"]])
        u = (end - start) / np.linalg.norm(end - start)
        # the sweep runs through its pellet, and (clipped to the tray at most a little
        # askew) towards the centre
        d = target - start
        off_line = abs(float(u[0] * d[1] - u[1] * d[0]))
        assert off_line < 0.006
        assert float(u @ target) / float(np.linalg.norm(target)) < -0.95
        half = cfg.layout.pick_area_size / 2
        assert np.all(np.abs(start) < half) and np.all(np.abs(end) < half)
        assert plan["push_only"] and plan["case"] == "nudge"


def _push_only_plan(case: str) -> dict[str, object]:
    return {"index": -1, "target": None, "case": case, "track": None, "push_only": True,
            "grasp": {"x": 0.0, "y": 0.0, "z": 0.012, "yaw": 0.0},
            "path": [[-0.05, 0.0]], "pushes": [], "reason": case}


def test_a_nudge_sweeps_with_nearly_closed_fingers_a_push_with_open_ones(
    driver: FakeDriver, ctx: Context
) -> None:
    from trees.common import grasp_width
    from trees.pick import NUDGE_GAP, create_push_only

    writer = py_trees.blackboard.Client(name="test-plan")
    writer.register_key("/plan/pick", access=Access.WRITE)
    for case, width in (("nudge", NUDGE_GAP), ("2b", grasp_width(ctx.cfg))):
        writer.set("/plan/pick", _push_only_plan(case))
        driver.grips.clear()
        tree = make_tree(create_push_only(ctx.cfg), ctx)
        assert tick_until_done(tree) == Status.SUCCESS
        assert driver.grips == [{"command": "open", "width": width}]
        assert len(driver.moves) >= 3  # approach, the sweep, back up
