"""The tree factory: the whole pick cycle from config (`cell tree --render` prints it)."""

from __future__ import annotations

from typing import Any

import py_trees

from cell.config import CellConfig
from cell.geometry import view_tcp
from trees import changeover, pick, placement
from trees.calibrate import Calibrate
from trees.common import Compute, Condition, get, view
from trees.loop import EstopTolerant, UntilClear, WaitForPeers
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Pose, Segment
from trees.plan import PlanPick, finish_cycle


def _home(cfg: CellConfig) -> Any:
    return lambda bb: [{"joints": list(cfg.robot.home)}]


def _view(cfg: CellConfig) -> Any:
    return lambda bb: [view(view_tcp(cfg, 0.0, 0.0))]


def _clear_or_stuck(bb: Any) -> bool:
    return bool(get(bb, "/cell/clear") or get(bb, "/cell/stuck"))


def create_cycle(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """One pick cycle: capture → segment → pose → plan → push → pick → change over → place."""
    work = py_trees.composites.Sequence(
        "PickAndPlace",
        memory=True,
        children=[
            # a push-only plan whose push failed must fail the cycle, not fall through to a pick
            Condition("PickPlanned", lambda bb: not get(bb, "/plan/pick", {}).get("push_only"),
                      reads=("/plan/pick",)),
            pick.create(cfg),
            changeover.create(cfg),
            placement.create(cfg),
            Compute(
                "Verify",
                finish_cycle,
                reads=("/plan/pick", "/robot/holding"),
                writes=("/cell/placed",),
            ),
        ],
    )
    act = py_trees.composites.Selector(
        "PickOrDone",
        memory=True,
        children=[
            Condition("ClearOrStuck", _clear_or_stuck, reads=("/cell/clear", "/cell/stuck")),
            pick.create_push_only(cfg),
            work,
        ],
    )
    return py_trees.composites.Sequence(
        "Cycle",
        memory=True,
        children=[
            WaitForPeers("Peers", ["driver", "perception"], cfg.tree.timeout_s),
            Moves("ToPickView", _view(cfg)),
            Capture("Capture", view="pick_area"),
            Segment("Segment"),
            Pose("Pose"),
            PlanPick("Plan", cfg),
            act,
        ],
    )


def create_root(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The cell's tree: calibrate once, then cycles until the pick area is clear."""
    return py_trees.composites.Sequence(
        "Cell",
        memory=True,
        children=[
            WaitForPeers("DriverUp", ["driver"], cfg.tree.timeout_s),
            EstopTolerant(Gripper("OpenAtStart", "open")),
            EstopTolerant(Moves("Home", _home(cfg))),
            Calibrate("Calibrate"),
            UntilClear("UntilClear", create_cycle(cfg), cfg.tree.retries),
            EstopTolerant(Moves("HomeAtEnd", _home(cfg))),
        ],
    )
