"""Bin dropping (paper §3.4.1): over the bin, open.

Drops go round a pattern of nine points over the bin floor, so the pellets spread out
instead of piling up in the middle (a pellet dropped on a pile can bounce out).
"""

from __future__ import annotations

from typing import Any

import py_trees

from cell.config import CellConfig
from cell.stations import Stations
from trees import board
from trees.common import Emit, StillHeld, base_yaw, down, let_go_width
from trees.motion import Gripper, Moves

SPREAD = 0.035  # m from the bin centre: 9 drop points, a pellet length inside the walls
PATTERN = ((0, 0), (1, 1), (-1, -1), (1, -1), (-1, 1), (1, 0), (-1, 0), (0, 1), (0, -1))


def drop_z(cfg: CellConfig) -> float:
    """TCP height over the bin where the pellet is let go."""
    return (Stations.from_config(cfg).bin.wall_height + cfg.placement.bin.drop_height * 0.5
            + cfg.pellet.length)


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Move over the bin and let go."""
    x, y = Stations.from_config(cfg).bin.centre
    z = drop_z(cfg)

    def over_bin(bb: Any) -> list[dict[str, Any]]:
        i, j = PATTERN[board.PLACED.get(bb, 0) % len(PATTERN)]
        px, py = x + i * SPREAD, y + j * SPREAD
        return [down(px, py, z, base_yaw(cfg, px, py), free_yaw=True)]

    return py_trees.composites.Sequence(
        "PlaceInBin",
        memory=True,
        children=[
            Moves("OverBin", over_bin, reads=(board.PLACED,)),
            # just wide enough to let go: the next pick opens only a little wider
            StillHeld("StillHeld"),  # a pellet that fell on the way is no placement
            Gripper("Drop", "open", expect_holding=False, width=let_go_width(cfg),
                    reads=(board.PICK,)),
            Emit("PlacedEvent", "place.done", lambda bb: {"mode": "bin"}),
        ],
    )
