"""Hole insertion (paper §3.4.3): look at the hole plate, find the pipes, insert one per hole.

Openings found outside the plate's footprint (the station layout) are ignored. Before
each insertion the camera looks straight down at the chosen pipe from closer: the
opening found there (the nearest within REFINE_GATE) is where the pellet goes, so the
perspective of the first, wide view does not bias the insertion.
"""

from __future__ import annotations

import math
from typing import Any

import py_trees

from cell.config import CellConfig
from cell.geometry import view_tcp
from cell.stations import hole_plate
from trees import board
from trees.common import (
    APPROACH_DZ,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Emit,
    base_yaw,
    down,
    get,
    release_width,
    view,
)
from trees.loop import RetryOnCode
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Holes

INSERT_DEPTH = 0.012  # m of the pellet inside the pipe when it is let go
INSERT_SPEED = 0.3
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


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Capture the plate, choose a free hole, lower the pellet into it and let go."""
    hx, hy = hole_plate(cfg).centre
    L = cfg.pellet.length

    def look(bb: Any) -> list[dict[str, Any]]:
        return [view(view_tcp(cfg, hx, hy))]

    def unused(points: list[list[float]], used: list[list[float]]) -> list[list[float]]:
        return [p for p in points
                if all(math.hypot(p[0] - u[0], p[1] - u[1]) > USED_GAP for u in used)]

    def choose(bb: Any) -> str | None:
        used = get(bb, "/place/holes_used", [])
        seen = [h.position for h in board.HOLES.get(bb, []) if on_plate(cfg, h.position)]
        free = unused(seen, used)
        # the wide view can miss an opening at the plate's far edge: then look closely
        # where the layout has a pipe not filled yet (the close look must confirm it)
        guess = not free
        if guess:
            free = unused(plate_pipes(cfg), used)
        if not free:
            return "holes_full: no free hole left on the plate"
        bb.set("/place/hole", min(free, key=lambda p: (p[0], p[1])))
        bb.set("/place/hole_guessed", guess)
        return None

    def close_look(bb: Any) -> list[dict[str, Any]]:
        x, y, _ = bb.get("/place/hole")
        return [view(view_tcp(cfg, x, y, cfg.camera.capture_height - REFINE_DROP))]

    def refine(bb: Any) -> str | None:
        chosen = bb.get("/place/hole")
        near = [h.position for h in board.HOLES.get(bb, [])
                if math.hypot(h.position[0] - chosen[0], h.position[1] - chosen[1])
                <= REFINE_GATE]
        if near:  # else the wide view's opening stands
            bb.set("/place/hole", min(near, key=lambda p: math.hypot(p[0] - chosen[0],
                                                                      p[1] - chosen[1])))
        elif get(bb, "/place/hole_guessed"):
            bb.set("/place/holes_used", [*get(bb, "/place/holes_used", []), chosen])
            return f"no_holes: no opening seen at the layout's pipe {chosen[:2]}"
        return None

    def insert(bb: Any) -> list[dict[str, Any]]:
        x, y, top = bb.get("/place/hole")
        yaw = base_yaw(cfg, x, y)
        z = top - INSERT_DEPTH + (L - STANDING_GRIP_DOWN)
        return [
            down(x, y, z + APPROACH_DZ, yaw, free_yaw=True),
            down(x, y, z, yaw, linear=True, speed=INSERT_SPEED, free_yaw=True),
        ]

    def up(bb: Any) -> list[dict[str, Any]]:
        x, y, _ = bb.get("/place/hole")
        return [down(x, y, SAFE_Z, base_yaw(cfg, x, y), linear=True, free_yaw=True)]

    def mark(bb: Any) -> str | None:
        bb.set("/place/holes_used", [*get(bb, "/place/holes_used", []), bb.get("/place/hole")])
        return None

    return py_trees.composites.Sequence(
        "InsertInHole",
        memory=True,
        children=[
            Moves("LookAtHoles", look),
            Capture("CaptureHoles", view="holes"),
            Holes("FindHoles"),
            # a layout pipe the close look does not confirm is marked and the next tried
            RetryOnCode(
                "UntilAHoleIsSeen",
                py_trees.composites.Sequence(
                    "LocateHole",
                    memory=True,
                    children=[
                        Compute(
                            "ChooseHole",
                            choose,
                            reads=(board.HOLES, "/place/holes_used"),
                            writes=("/place/hole", "/place/hole_guessed"),
                        ),
                        Moves("LookAtHole", close_look, reads=("/place/hole",)),
                        Capture("CaptureHole", view="hole"),
                        Holes("FindHole"),
                        Compute(
                            "RefineHole",
                            refine,
                            reads=(board.HOLES, "/place/hole", "/place/hole_guessed"),
                            writes=("/place/hole", "/place/holes_used"),
                        ),
                    ],
                ),
                code="no_holes",
                attempts=hole_plate(cfg).count + 1,
            ),
            Moves("Insert", insert, reads=("/place/hole",)),
            Gripper("Release", "open", expect_holding=False, width=release_width(cfg)),
            Moves("Up", up, reads=("/place/hole",)),
            Compute(
                "MarkUsed",
                mark,
                reads=("/place/hole", "/place/holes_used"),
                writes=("/place/holes_used",),
            ),
            Emit(
                "PlacedEvent",
                "place.done",
                lambda bb: {"mode": "hole", "hole": bb.get("/place/hole")},
                reads=("/place/hole",),
            ),
        ],
    )
