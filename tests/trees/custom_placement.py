"""A placement of one's own (the README's example): lower the pellet into the bin, not drop it."""

from __future__ import annotations

from typing import Any

import py_trees

from cell.config import CellConfig
from cell.stations import Stations
from trees.common import SAFE_Z, STANDING_GRIP_DOWN, Emit, down
from trees.motion import Gripper, Moves


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Starts holding the pellet upright at transit height; ends with the gripper open."""
    bin_ = Stations.from_config(cfg).bin  # the stations' geometry, as the sim builds it
    x, y = bin_.centre
    z = bin_.floor_z + cfg.pellet.length - STANDING_GRIP_DOWN + 0.005  # foot 5 mm above the floor

    def lower(bb: Any) -> list[dict[str, Any]]:
        return [down(x, y, z, 0.0, linear=True, speed=0.5, free_yaw=True)]

    def rise(bb: Any) -> list[dict[str, Any]]:
        return [down(x, y, SAFE_Z, 0.0, linear=True, free_yaw=True)]

    return py_trees.composites.Sequence(
        "LowerIntoBin",
        memory=True,
        children=[
            Moves("OverBin", lambda bb: [down(x, y, SAFE_Z, 0.0, free_yaw=True)]),
            Moves("Lower", lower),
            Gripper("Release", "open", expect_holding=False),
            Moves("Rise", rise),
            Emit("PlacedEvent", "place.done", lambda bb: {"mode": "lowered_into_bin"}),
        ],
    )


def drop_as_held(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Over the bin and open, whatever the grasp: no change-over before it."""
    x, y = Stations.from_config(cfg).bin.centre
    return py_trees.composites.Sequence("DropAsHeld", memory=True, children=[
        Moves("OverBin", lambda bb: [down(x, y, SAFE_Z, 0.0, free_yaw=True)]),
        Gripper("Drop", "open", expect_holding=False),
    ])


drop_as_held.needs_upright = False  # type: ignore[attr-defined]


def not_a_factory() -> None:
    """Present but not returning a tree (the loader only checks it is callable)."""


NOT_CALLABLE = 42
