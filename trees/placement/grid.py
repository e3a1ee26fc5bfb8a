"""Grid making (paper §3.4.2): the next free slot of a rows × cols tray, set down upright.

The tray is looked at from above once, before the first pellet; after each pellet is let
go, the arm goes straight up and to that view again, and the frame then against the one
before (perception/seat) tells whether it stands in its pocket. One that tipped out over
the ribs fails the stage `not_seated`: its pocket counts as taken, the pellet is reported
failed, never placed. Each such frame is the next check's frame before; after a pellet
that tipped out, the tray is looked at anew before the next one (it may still roll).
"""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.common import Status

from cell.config import CellConfig
from cell.geometry import view_tcp
from cell.stations import Stations
from trees import board
from trees.common import (
    APPROACH_DZ,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Condition,
    Emit,
    Stage,
    StillHeld,
    blended,
    down,
    release_width,
    view,
)
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Seat, keep_frame
from trees.placement import seat
from trees.plan import out_of_play

SLOT: board.Key[int] = board.Key("/place/slot")  # the pocket being filled
FILLED: board.Key[list[int]] = board.Key("/place/filled")  # pockets filled so far
BEFORE: board.Key[bytes] = board.Key("/place/grid_before")  # the last view of the tray
BEFORE_HEADER: board.Key[dict[str, Any]] = board.Key("/place/grid_before_header")  # its header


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


def tray_view(cfg: CellConfig) -> dict[str, Any]:
    """The move body of the view of the whole tray from above: the seat checks' view."""
    return view(view_tcp(cfg, *Stations.from_config(cfg).grid.centre))


def _remember(bb: Any) -> str | None:
    keep_frame(bb, BEFORE, BEFORE_HEADER)
    return None


def know_the_tray(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """A view of the tray to check the next placement against, taken unless there is one."""
    return py_trees.composites.Selector("KnowTheTray", memory=True, children=[
        Condition("TraySeen", lambda bb: BEFORE.get(bb, None) is not None, reads=(BEFORE,)),
        py_trees.composites.Sequence("LookAtTray", memory=True, children=[
            Moves("LookAtGrid", lambda bb: [tray_view(cfg)]),
            Capture("CaptureGrid", view="grid"),
            Compute("RememberTray", _remember, reads=(board.FRAME, board.HEADER),
                    writes=(BEFORE, BEFORE_HEADER)),
        ]),
    ])


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Lower the upright pellet into the next pocket, let go, and check it stands there."""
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

    look = tray_view(cfg)

    def up(bb: Any) -> list[dict[str, Any]]:
        # straight up out of the pocket, then the view of the tray: the seat check's
        x, y = tray.slot_xy(SLOT.read(bb))
        return blended(down(x, y, SAFE_Z, 0.0, linear=True, free_yaw=True), look)

    def mark(bb: Any) -> str | None:
        FILLED.write(bb, [*FILLED.get(bb, []), SLOT.read(bb)])
        return None

    def unmark(bb: Any) -> None:  # the pellet never left the fingers: the pocket is free
        FILLED.write(bb, FILLED.get(bb, [])[:-1])


    return py_trees.composites.Sequence(
        "PlaceInGrid",
        memory=True,
        children=[
            NextSlot("NextSlot", cfg),
            know_the_tray(cfg),  # seen before the pick (placement.ready), but after a restart
            Moves("IntoPocket", targets, reads=(SLOT,)),
            StillHeld("StillHeld"),  # a pellet that fell on the way is no placement
            Gripper("Release", "open", expect_holding=False, width=release_width(cfg)),
            # the pocket is taken and the pellet out of play, whether it stands or tipped
            Compute("MarkFilled", mark, reads=(SLOT,), writes=(FILLED,)),
            Compute("OutOfPlay", out_of_play, reads=(board.TRACKS,), writes=(board.TRACKS,)),
            Moves("Up", up, reads=(SLOT,)),
            Capture("CaptureSeat", view="seat"),
            seat.checked(cfg, Seat("SeatCheck", "grid", BEFORE, BEFORE_HEADER,
                                   lambda bb: list(tray.slot_xy(SLOT.read(bb))),
                                   lambda bb: [list(tray.slot_xy(i))
                                               for i in FILLED.get(bb, [])[:-1]],
                                   reads=(SLOT, FILLED), chain=True),
                         unmark, (FILLED,)),
            Emit(
                "PlacedEvent",
                "place.done",
                lambda bb: {"mode": "grid", "slot": SLOT.read(bb)},
                reads=(SLOT,),
            ),
        ],
    )
