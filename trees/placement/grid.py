"""Grid making (paper §3.4.2): the next free slot of a rows × cols tray, set down upright."""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.common import Access, Status

from cell.config import CellConfig
from trees.common import (
    APPROACH_DZ,
    DESCENT_SPEED,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Emit,
    down,
    get,
    release_width,
)
from trees.motion import Gripper, Moves

GRID_BASE = 0.004  # m: the tray's base under the pockets
POCKET_DEPTH = 0.008


def slot_xy(cfg: CellConfig, index: int) -> tuple[float, float]:
    """Centre of slot `index` (row-major) of the grid tray."""
    rows, cols, pitch = cfg.placement.grid.rows, cfg.placement.grid.cols, cfg.layout.grid_pitch
    cx, cy = cfg.layout.grid
    r, c = divmod(index, cols)
    return cx + (c - (cols - 1) / 2) * pitch, cy + (r - (rows - 1) / 2) * pitch


class NextSlot(py_trees.behaviour.Behaviour):
    """Chooses the next free slot (/place/slot); FAILURE when the tray is full."""

    def __init__(self, name: str, cfg: CellConfig) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.bb = self.attach_blackboard_client(name=name)
        self.bb.register_key("/place/filled", access=Access.WRITE)
        self.bb.register_key("/place/slot", access=Access.WRITE)
        for key in ("/errors/code", "/errors/message", "/errors/stage"):
            self.bb.register_key(key, access=Access.WRITE)

    def update(self) -> Status:
        """Pick the lowest free index."""
        filled = set(get(self.bb, "/place/filled", []))
        total = self.cfg.placement.grid.rows * self.cfg.placement.grid.cols
        free = [i for i in range(total) if i not in filled]
        if not free:
            self.bb.set("/errors/code", "grid_full")
            self.bb.set("/errors/message", f"all {total} grid slots are filled")
            self.bb.set("/errors/stage", self.name)
            return Status.FAILURE
        self.bb.set("/place/slot", free[0])
        self.feedback_message = f"slot {free[0]}"
        return Status.SUCCESS


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Lower the upright pellet into the next pocket and let go."""
    L = cfg.pellet.length
    z_floor = GRID_BASE + 0.0005

    def targets(bb: Any) -> list[dict[str, Any]]:
        x, y = slot_xy(cfg, bb.get("/place/slot"))
        z = z_floor + L - STANDING_GRIP_DOWN + 0.002
        return [
            down(x, y, z + APPROACH_DZ, 0.0, free_yaw=True),
            down(x, y, z, 0.0, linear=True, speed=DESCENT_SPEED, free_yaw=True),
        ]

    def up(bb: Any) -> list[dict[str, Any]]:
        x, y = slot_xy(cfg, bb.get("/place/slot"))
        return [down(x, y, SAFE_Z, 0.0, linear=True, free_yaw=True)]

    def mark(bb: Any) -> str | None:
        bb.set("/place/filled", [*get(bb, "/place/filled", []), bb.get("/place/slot")])
        return None

    return py_trees.composites.Sequence(
        "PlaceInGrid",
        memory=True,
        children=[
            NextSlot("NextSlot", cfg),
            Moves("IntoPocket", targets, reads=("/place/slot",)),
            Gripper("Release", "open", expect_holding=False, width=release_width(cfg)),
            Moves("Up", up, reads=("/place/slot",)),
            Compute("MarkFilled", mark, reads=("/place/slot",), writes=("/place/filled",)),
            Emit(
                "PlacedEvent",
                "place.done",
                lambda bb: {"mode": "grid", "slot": bb.get("/place/slot")},
                reads=("/place/slot",),
            ),
        ],
    )
