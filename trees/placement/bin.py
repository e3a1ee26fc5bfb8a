"""Bin dropping (paper §3.4.1): over the bin, open."""

from __future__ import annotations

from typing import Any

import py_trees

from cell.config import CellConfig
from trees.common import Emit, base_yaw, down
from trees.motion import Gripper, Moves

BIN_WALL_TOP = 0.08


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Move over the bin and let go."""
    x, y = cfg.sim.layout.bin
    z = BIN_WALL_TOP + cfg.placement.bin.drop_height * 0.5 + cfg.pellet.length

    def over_bin(bb: Any) -> list[dict[str, Any]]:
        return [down(x, y, z, base_yaw(cfg, x, y), free_yaw=True)]

    return py_trees.composites.Sequence(
        "PlaceInBin",
        memory=True,
        children=[
            Moves("OverBin", over_bin),
            Gripper("Drop", "open", expect_holding=False),
            Emit("PlacedEvent", "place.done", lambda bb: {"mode": "bin"}),
        ],
    )
