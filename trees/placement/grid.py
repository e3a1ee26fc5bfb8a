"""Grid making (paper §3.4.2): the next free slot of a rows × cols tray, set down upright."""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.common import Status

from cell.config import CellConfig
from cell.stations import Stations
from trees import board
from trees.common import (
    APPROACH_DZ,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Emit,
    Stage,
    StillHeld,
    blended,
    down,
    release_width,
)
from trees.motion import Gripper, Moves

SLOT: board.Key[int] = board.Key("/place/slot")  # the pocket being filled
FILLED: board.Key[list[int]] = board.Key("/place/filled")  # pockets filled so far


class NextSlot(Stage):
    """Chooses the next free slot (/place/slot); fails with `grid_full` when the tray is."""

    reads = (FILLED,)
    writes = (SLOT,)

    def run(self) -> Status:
        """Pick the lowest free index."""
        filled = set(FILLED.get(self.bb, []))
        total = self.cfg.placement.grid.rows * self.cfg.placement.grid.cols
        free = [i for i in range(total) if i not in filled]
        if not free:
            return self.fail("grid_full", f"all {total} grid slots are filled")
        SLOT.write(self.bb, free[0])
        self.feedback_message = f"slot {free[0]}"
        return Status.SUCCESS


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Lower the upright pellet into the next pocket and let go."""
    L = cfg.pellet.length
    tray = Stations.from_config(cfg).grid
    z_floor = tray.base + 0.0005

    def targets(bb: Any) -> list[dict[str, Any]]:
        x, y = tray.slot_xy(SLOT.read(bb))
        z = z_floor + L - STANDING_GRIP_DOWN + 0.002
        return blended(
            down(x, y, z + APPROACH_DZ, 0.0, free_yaw=True),
            down(x, y, z, 0.0, linear=True, free_yaw=True),  # a straight line: full speed
        )

    def up(bb: Any) -> list[dict[str, Any]]:
        x, y = tray.slot_xy(SLOT.read(bb))
        return [down(x, y, SAFE_Z, 0.0, linear=True, free_yaw=True)]

    def mark(bb: Any) -> str | None:
        FILLED.write(bb, [*FILLED.get(bb, []), SLOT.read(bb)])
        return None

    return py_trees.composites.Sequence(
        "PlaceInGrid",
        memory=True,
        children=[
            NextSlot("NextSlot", cfg),
            Moves("IntoPocket", targets, reads=(SLOT,)),
            StillHeld("StillHeld"),  # a pellet that fell on the way is no placement
            Gripper("Release", "open", expect_holding=False, width=release_width(cfg)),
            Moves("Up", up, reads=(SLOT,)),
            Compute("MarkFilled", mark, reads=(SLOT,), writes=(FILLED,)),
            Emit(
                "PlacedEvent",
                "place.done",
                lambda bb: {"mode": "grid", "slot": SLOT.read(bb)},
                reads=(SLOT,),
            ),
        ],
    )
