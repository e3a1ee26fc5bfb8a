"""Hole insertion (paper §3.4.3): look at the hole plate, find the pipes, insert one per hole.

Openings found outside the plate's footprint (the station layout) are ignored. The plate
does not move, so its wide view is taken once, at the first insertion, and remembered.
Before each insertion the camera looks straight down at the chosen pipe from closer:
the opening found there (the nearest within REFINE_GATE) is where the pellet goes, so
the perspective of the wide view does not bias the insertion. The descent into the pipe
is guarded: a pellet that lands on the rim is re-centred and lowered again, and one that
still does not go in is lifted out `jammed`, never let go (`trees/placement/insert.py`).
After letting go, the arm
goes straight up and back to that close look: the frame then against the frame before
(perception/seat) tells whether the pellet went in. One that tipped over the rim or fell
beside the pipe fails the stage `not_seated`: the pipe counts as taken, the pellet is
reported failed, never placed. One that stayed in the fingers is set down and picked
again (`trees/placement/seat.py`).

A seated pellet leaves the arm over the plate with nothing in hand, a pipe pitch from
the next free pipe: the next pipe is located there and then (`locate_next`), not from the
pick area before the next pick, which cost a trip to the plate and back each pellet.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import py_trees
from py_trees.blackboard import Client
from py_trees.common import Status

from cell.config import CellConfig
from cell.geometry import view_tcp
from cell.stations import hole_plate
from trees import board
from trees.common import (
    SAFE_Z,
    Compute,
    Condition,
    Emit,
    Stage,
    StillHeld,
    base_yaw,
    blended,
    down,
    release_width,
    view,
)
from trees.loop import RetryOnCode
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Holes, Seat, keep_frame
from trees.placement import seat
from trees.placement.insert import guarded_insertion
from trees.plan import out_of_play

USED_GAP = 0.01  # m: a detected hole this close to a filled one is that one
REFINE_DROP = 0.12  # m: the close look is this much lower than the plate view
REFINE_GATE = 0.008  # m: the close look's opening must be this near the chosen one


def on_plate(cfg: CellConfig, position: list[float]) -> bool:
    """A detected opening within the hole plate's pipe grid (plus half a pitch around it)."""
    plate = hole_plate(cfg)
    hx, hy = plate.centre
    return (abs(position[0] - hx) <= plate.cols * plate.pitch / 2
            and abs(position[1] - hy) <= plate.rows * plate.pitch / 2)


def plate_pipes(cfg: CellConfig) -> list[list[float]]:
    """Where the layout puts the pipe openings (row by row, as the station is built)."""
    return [list(o) for o in hole_plate(cfg).openings]


HOLE: board.Key[list[float]] = board.Key("/place/hole")  # the opening [x, y, z] aimed at
HOLE_GUESSED: board.Key[bool] = board.Key("/place/hole_guessed")  # from the layout, not seen
HOLES_USED: board.Key[list[list[float]]] = board.Key("/place/holes_used")  # filled openings
PLATE: board.Key[list[list[float]]] = board.Key("/place/plate_holes")  # the wide view's, on it
LOOKED: board.Key[list[float]] = board.Key("/place/hole_looked")  # the close look's centre
BEFORE: board.Key[bytes] = board.Key("/place/hole_before")  # the close look's frame
BEFORE_HEADER: board.Key[dict[str, Any]] = board.Key("/place/hole_before_header")  # its header
READY: board.Key[bool] = board.Key("/place/hole_ready")  # HOLE located, its close look taken
JAMMED: board.Key[list[list[float]]] = board.Key("/place/holes_jammed")  # a pellet jammed there


def _unused(points: list[list[float]], used: list[list[float]]) -> list[list[float]]:
    return [p for p in points
            if all(math.hypot(p[0] - u[0], p[1] - u[1]) > USED_GAP for u in used)]


class ChooseHole(Stage):
    """The free opening to fill next (lowest x, then y); `holes_full` when none is left.

    The wide view can miss an opening at the plate's far edge: then the layout's next
    unfilled pipe is chosen, and the close look must confirm it. A pipe a pellet jammed
    in is chosen only when no other is free.
    """

    reads = (PLATE, HOLES_USED, JAMMED)
    writes = (HOLE, HOLE_GUESSED)

    def run(self) -> Status:
        used = HOLES_USED.get(self.bb, [])
        free = _unused(PLATE.get(self.bb, []), used)
        guess = not free
        if guess:
            free = _unused(plate_pipes(self.cfg), used)
        if not free:
            return self.fail("holes_full", "no free hole left on the plate")
        jammed = JAMMED.get(self.bb, [])
        HOLE.write(self.bb, min(free, key=lambda p: (not _unused([p], jammed), p[0], p[1])))
        HOLE_GUESSED.write(self.bb, guess)
        return Status.SUCCESS


def registered(cfg: CellConfig, seen: list[list[float]]) -> bool:
    """Openings seen where the layout has pipes: the plate stands where the layout says."""
    return any(math.hypot(p[0] - q[0], p[1] - q[1]) <= REFINE_GATE
               for p in seen for q in plate_pipes(cfg))


class RefineHole(Stage):
    """The close look's opening nearest the chosen one (within REFINE_GATE) is the target.

    Not seen up close, a pipe of the wide view stands as the wide view saw it, and a pipe
    of the layout (guessed: the wide view missed it) stands where the layout has it if
    the wide view saw other openings where the layout has pipes: the plate is where the
    layout says, and the hole detector, not the pipe, is what is missing (a harsh light
    leaves it only a pipe's lit inner wall). With nothing to register the layout by, a
    guessed pipe is marked used and fails with `no_holes`, so that the next one is tried.
    """

    reads = (board.HOLES, HOLE_GUESSED, PLATE)
    writes = (HOLE, HOLES_USED)

    def run(self) -> Status:
        chosen = HOLE.read(self.bb)

        def off(p: list[float]) -> float:
            return math.hypot(p[0] - chosen[0], p[1] - chosen[1])

        near = [h.position for h in board.HOLES.get(self.bb, []) if off(h.position) <= REFINE_GATE]
        if near:
            HOLE.write(self.bb, min(near, key=off))
        elif HOLE_GUESSED.get(self.bb, False) and not registered(self.cfg,
                                                                 PLATE.get(self.bb, [])):
            HOLES_USED.write(self.bb, [*HOLES_USED.get(self.bb, []), chosen])
            return self.fail("no_holes", f"no opening seen at the layout's pipe {chosen[:2]}")
        return Status.SUCCESS


def _remember_plate(cfg: CellConfig) -> Callable[[Client], str | None]:
    def fn(bb: Client) -> str | None:
        PLATE.write(bb, [h.position for h in board.HOLES.get(bb, [])
                         if on_plate(cfg, h.position)])
        return None

    return fn


def _remember_close_look(bb: Client) -> str | None:
    """The close look's frame, kept to tell after the insertion whether the pellet went in."""
    LOOKED.write(bb, HOLE.read(bb))
    keep_frame(bb, BEFORE, BEFORE_HEADER)
    return None


def _unmark(bb: Client) -> None:
    """The pipe marked last is free again: the pellet never left the fingers."""
    HOLES_USED.write(bb, HOLES_USED.get(bb, [])[:-1])


def _jammed_here(bb: Client) -> None:
    """The pipe a pellet jammed in is tried last; the next insertion locates its pipe anew."""
    JAMMED.write(bb, [*JAMMED.get(bb, []), HOLE.read(bb)])
    READY.write(bb, False)


def _mark_used(bb: Client) -> str | None:
    HOLES_USED.write(bb, [*HOLES_USED.get(bb, []), HOLE.read(bb)])
    READY.write(bb, False)  # the next insertion locates its pipe anew
    return None


def _targets(cfg: CellConfig) -> dict[str, Callable[[Client], list[dict[str, Any]]]]:
    """The move targets of the hole placement: views of the plate and the pipe, and up."""
    hx, hy = hole_plate(cfg).centre

    def close_look(bb: Client) -> list[dict[str, Any]]:
        x, y, _ = HOLE.read(bb)
        return [view(view_tcp(cfg, x, y, cfg.camera.capture_height - REFINE_DROP))]

    def up(bb: Client) -> list[dict[str, Any]]:
        # straight up out of the pipe, then the close look again: the seat check's view
        x, y, _ = HOLE.read(bb)
        lx, ly, _ = LOOKED.read(bb)
        return blended(down(x, y, SAFE_Z, base_yaw(cfg, x, y), linear=True, free_yaw=True),
                       view(view_tcp(cfg, lx, ly, cfg.camera.capture_height - REFINE_DROP)))

    return {"look": lambda bb: [view(view_tcp(cfg, hx, hy))], "close_look": close_look,
            "up": up}


def know_the_hole(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The plate seen, the next pipe chosen and looked at closely, unless that is done.

    Run before the pick, with nothing in hand (`placement.ready`): a view's fixed camera
    yaw turns the tool, and a turn about a held upright pellet's axis creeps it over in
    the fingers (a pellet jammed in its pipe in test_a_full_plate_is_a_normal_end).
    """
    t = _targets(cfg)
    locate = py_trees.composites.Sequence("LocateHole", memory=True, children=[
        ChooseHole("ChooseHole", cfg),
        Moves("LookAtHole", t["close_look"], reads=(HOLE,)),
        Capture("CaptureHole", view="hole"),
        Compute("RememberCloseLook", _remember_close_look,
                reads=(HOLE, board.FRAME, board.HEADER), writes=(LOOKED, BEFORE, BEFORE_HEADER)),
        # seeing no opening up close is no failure: the wide view's one stands
        Holes("FindHole", required=False),
        RefineHole("RefineHole", cfg),
    ])
    look_at_plate = py_trees.composites.Sequence("LookAtPlate", memory=True, children=[
        Moves("LookAtHoles", t["look"]),
        Capture("CaptureHoles", view="holes"),
        Holes("FindHoles"),
        Compute("RememberPlate", _remember_plate(cfg), reads=(board.HOLES,), writes=(PLATE,)),
    ])
    return py_trees.composites.Sequence("KnowTheHole", memory=True, children=[
        py_trees.composites.Selector("KnowThePlate", memory=True, children=[
            Condition("PlateSeen", lambda bb: PLATE.get(bb, None) is not None, reads=(PLATE,)),
            look_at_plate,
        ]),
        py_trees.composites.Selector("HoleLocated", memory=True, children=[
            Condition("HoleReady", lambda bb: READY.get(bb, False), reads=(READY,)),
            py_trees.composites.Sequence("Locate", memory=True, children=[
                # a layout pipe the close look does not confirm is marked and the next tried
                RetryOnCode("UntilAHoleIsSeen", locate, code="no_holes",
                            attempts=hole_plate(cfg).count + 1),
                Compute("HoleIsReady", lambda bb: READY.write(bb, True), writes=(READY,)),
            ]),
        ]),
    ])


def _more_to_insert(cfg: CellConfig) -> Callable[[Client], bool]:
    """A pipe free (by the wide view, else the layout) and a pellet still in play."""

    def fn(bb: Client) -> bool:
        used = HOLES_USED.get(bb, [])
        free = _unused(PLATE.get(bb, []), used) or _unused(plate_pipes(cfg), used)
        tracks = board.TRACKS.get(bb, None)
        return bool(free) and tracks is not None and any(t.in_play for t in tracks.tracks)

    return fn


def locate_next(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The next pipe located from over the plate, when one is free and a pellet is left.

    Never a failure of the placement just made: a pipe not located here is located
    before the next pick (`know_the_hole` as `placement.ready`), as after a restart.
    """
    return py_trees.composites.Selector("NextHoleOrLater", memory=True, children=[
        py_trees.composites.Sequence("LocateNextHole", memory=True, children=[
            Condition("MoreToInsert", _more_to_insert(cfg),
                      reads=(PLATE, HOLES_USED, board.TRACKS)),
            know_the_hole(cfg),
        ]),
        py_trees.behaviours.Success("BeforeTheNextPick"),
    ])


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Lower the pellet into the pipe located (before the pick), let go, check the seat."""
    t = _targets(cfg)
    return py_trees.composites.Sequence("InsertInHole", memory=True, children=[
        know_the_hole(cfg),  # done before the pick (placement.ready), but after a restart
        # guarded: re-centred on contact, or lifted out `jammed`, never let go half in
        guarded_insertion(cfg, HOLE.read, _jammed_here, reads=(HOLE, JAMMED),
                          jam_writes=(JAMMED, READY)),
        StillHeld("StillHeld"),  # a pellet that fell on the way is no placement
        Gripper("Release", "open", expect_holding=False, width=release_width(cfg)),
        # the pipe is taken and the pellet out of play, whether it went in or jammed
        Compute("MarkUsed", _mark_used, reads=(HOLE, HOLES_USED), writes=(HOLES_USED, READY)),
        Compute("OutOfPlay", out_of_play, reads=(board.TRACKS,), writes=(board.TRACKS,)),
        Moves("Up", t["up"], reads=(HOLE, LOOKED)),
        Capture("CaptureSeat", view="seat"),
        # else `not_seated`, never reported placed, or `still_holding`: the pipe is free
        seat.checked(cfg, Seat("SeatCheck", "hole", BEFORE, BEFORE_HEADER, HOLE.read,
                               lambda bb: HOLES_USED.get(bb, [])[:-1], reads=(HOLE, HOLES_USED)),
                     _unmark, (HOLES_USED,)),
        Emit("PlacedEvent", "place.done", lambda bb: {"mode": "hole", "hole": HOLE.read(bb)},
             reads=(HOLE,)),
        locate_next(cfg),  # the next pipe, while the arm is over the plate with nothing in hand
    ])
