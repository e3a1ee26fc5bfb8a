"""Hole insertion (paper §3.4.3): look at the hole plate, find the pipes, insert one per hole."""

from __future__ import annotations

import math
from typing import Any

import py_trees

from cell.config import CellConfig
from cell.geometry import view_tcp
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
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Holes

INSERT_DEPTH = 0.012  # m of the pellet inside the pipe when it is let go
INSERT_SPEED = 0.3
USED_GAP = 0.01  # m: a detected hole this close to a filled one is that one


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Capture the plate, choose a free hole, lower the pellet into it and let go."""
    hx, hy = cfg.sim.layout.holes
    L = cfg.pellet.length

    def look(bb: Any) -> list[dict[str, Any]]:
        return [view(view_tcp(cfg, hx, hy))]

    def choose(bb: Any) -> str | None:
        used = get(bb, "/place/holes_used", [])
        free = [
            h["position"]
            for h in get(bb, "/perception/holes", [])
            if all(
                math.hypot(h["position"][0] - u[0], h["position"][1] - u[1]) > USED_GAP
                for u in used
            )
        ]
        if not free:
            return "holes_full: no free hole left on the plate"
        bb.set("/place/hole", min(free, key=lambda p: (p[0], p[1])))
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
            Compute(
                "ChooseHole",
                choose,
                reads=("/perception/holes", "/place/holes_used"),
                writes=("/place/hole",),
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
