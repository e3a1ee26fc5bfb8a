"""Push hurdles and pick: follow the planned path at push height, close, lift (paper §3.3)."""

from __future__ import annotations

from typing import Any

import py_trees

from cell.config import CellConfig
from trees.common import (
    APPROACH_DZ,
    DESCENT_SPEED,
    SAFE_Z,
    Condition,
    Emit,
    down,
    get,
    grasp_width,
)
from trees.motion import Gripper, Moves

PUSH_Z = 0.012  # m: TCP height while sweeping hurdles (fingertips 4 mm above the table)
NUDGE_GAP = 0.008  # m between the fingers for a nudge: a pusher no pellet can wedge into


def _grasp(bb: Any) -> dict[str, float]:
    plan = bb.get("/plan/pick")
    return dict(plan["grasp"])


def approach_targets(bb: Any) -> list[dict[str, Any]]:
    """Above the first point of the path (or the grasp) at transit height, then lower."""
    plan = bb.get("/plan/pick")
    g = _grasp(bb)
    first = plan["path"][0] if plan["path"] else [g["x"], g["y"]]
    z_first = PUSH_Z if plan["path"] else g["z"]
    return [down(first[0], first[1], max(z_first + APPROACH_DZ, 0.08), g["yaw"])]


def push_targets(bb: Any) -> list[dict[str, Any]]:
    """Descend at the first point, sweep through the path, end at the grasp pose."""
    plan = bb.get("/plan/pick")
    g = _grasp(bb)
    moves: list[dict[str, Any]] = []
    for x, y in plan["path"]:
        moves.append(down(x, y, PUSH_Z, g["yaw"], linear=True, speed=DESCENT_SPEED))
    if plan["path"]:
        moves.append(down(g["x"], g["y"], PUSH_Z, g["yaw"], linear=True, speed=DESCENT_SPEED))
    moves.append(down(g["x"], g["y"], g["z"], g["yaw"], linear=True, speed=DESCENT_SPEED))
    return moves


def lift_targets(bb: Any) -> list[dict[str, Any]]:
    """Straight up to transit height."""
    g = _grasp(bb)
    return [down(g["x"], g["y"], SAFE_Z, g["yaw"], linear=True)]


def _push_event(bb: Any) -> dict[str, Any]:
    plan = get(bb, "/plan/pick", {})
    return {"case": plan.get("case"), "path": plan.get("path"), "track": plan.get("track")}


def _nudging(bb: Any) -> bool:
    return get(bb, "/plan/pick", {}).get("case") == "nudge"


def _tool_for_sweep(cfg: CellConfig, name: str) -> py_trees.behaviour.Behaviour:
    """Fingers open to straddle the pellet; nearly closed for a nudge (no pellet fits between)."""
    return py_trees.composites.Selector(
        f"{name}Tool",
        memory=True,
        children=[
            py_trees.composites.Sequence(
                f"{name}Nudge",
                memory=True,
                children=[
                    Condition(f"{name}IsNudge", _nudging, reads=("/plan/pick",)),
                    Gripper(f"{name}Narrow", "open", width=NUDGE_GAP),
                ],
            ),
            Gripper(f"{name}Open", "open", width=grasp_width(cfg)),
        ],
    )


def _sweep(cfg: CellConfig, name: str) -> py_trees.behaviour.Behaviour:
    return py_trees.composites.Sequence(
        name,
        memory=True,
        children=[
            _tool_for_sweep(cfg, name),
            Moves(f"{name}Approach", approach_targets, reads=("/plan/pick",)),
            Emit(f"{name}Event", "push", _push_event, reads=("/plan/pick",)),
            Moves(f"{name}Path", push_targets, reads=("/plan/pick",)),
        ],
    )


def create_push_only(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """PushHurdles and back up: the next cycle looks again before it picks."""
    return py_trees.composites.Sequence(
        "PushThenLook",
        memory=True,
        children=[
            Condition(
                "PushFirst",
                lambda bb: bool(get(bb, "/plan/pick", {}).get("push_only")),
                reads=("/plan/pick",),
            ),
            _sweep(cfg, "PushHurdles"),
            Moves("BackUp", lift_targets, reads=("/plan/pick",)),
        ],
    )


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Pick: straight down (or along the path, when pushing first did not clear it), close, lift."""
    force = cfg.robot.gripper_default_force
    return py_trees.composites.Sequence(
        "Pick",
        memory=True,
        children=[
            _sweep(cfg, "Descend"),
            Gripper("Close", "close", force=force, expect_holding=True),
            Moves("Lift", lift_targets, reads=("/plan/pick",)),
            Gripper("StillHolding", "close", force=force, expect_holding=True),
            Emit(
                "PickedEvent",
                "pick.done",
                lambda bb: {"track": get(bb, "/plan/pick", {}).get("track")},
                reads=("/plan/pick",),
            ),
        ],
    )
