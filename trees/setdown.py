"""A held pellet set back down in the pick area: no cycle starts, and no job ends, with one in hand.

A cycle that failed after its pick (a move refused at a pipe, a change-over given up) and
a controller restarted while the gripper held a pellet leave the pellet in the fingers;
the next pick would open them at its approach, high over the tray, and drop it. Instead
the cell looks at the pick area (the held pellet hangs under the tool, out of the wrist
camera's view, which sits beside the tool), takes the point of the tray farthest from
every pellet it sees, lowers the pellet there to just above the floor as it is held
(upright or lying), lets go and moves up. The next look finds it where it was set down,
under its own track.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import py_trees
from py_trees.blackboard import Client
from py_trees.common import Status

from cell.config import CellConfig
from trees import board
from trees.common import (
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Condition,
    Emit,
    blended,
    down,
    end_gripped,
    holding,
    let_go_width,
    pick_view,
)
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Detect
from trees.plan import in_pick_area, tracks_of

GAP = 0.004  # m: the pellet's lowest point above the tray floor when it is let go
RIM_KEEP = 0.035  # m: a set-down spot stays this far inside the tray's rim
GRID_STEP = 0.005  # m between the candidate spots
SPOT: board.Key[tuple[float, float]] = board.Key("/plan/set_down")  # where it goes


def free_spot(occupied: Sequence[Sequence[float]], half: float,
              step: float = GRID_STEP) -> tuple[float, float]:
    """The point of the square [-half, half]² farthest from every occupied xy (centre if none).

    Of equally free points, the one nearest the centre.
    """
    n = max(1, int(math.floor(half / step)))
    axis = np.arange(-n, n + 1) * step
    gx, gy = np.meshgrid(axis, axis)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    if len(occupied):
        occ = np.asarray(occupied, dtype=float)[:, :2]
        clearance = np.min(np.linalg.norm(pts[:, None, :] - occ[None, :, :], axis=2), axis=1)
    else:
        clearance = np.zeros(len(pts))
    score = clearance - 1e-6 * np.linalg.norm(pts, axis=1)
    best = pts[int(np.argmax(score))]
    return float(best[0]), float(best[1])


def set_down_height(cfg: CellConfig, bb: Client) -> float:
    """TCP z that puts the held pellet's lowest point `GAP` above the floor.

    Held as picked lying: its axis is across the tool, its side lowest. Upright, or not
    known (a restarted controller): held `STANDING_GRIP_DOWN` below its top.
    """
    held = board.HELD.get(bb, None)
    if held is not None and not held.upright:
        return cfg.pellet.diameter / 2 + GAP
    return cfg.pellet.length - STANDING_GRIP_DOWN + GAP


def choose_spot(cfg: CellConfig) -> Any:
    """From the look: the free spot of the tray, written to SPOT."""
    half = cfg.layout.pick_area_size / 2 - RIM_KEEP

    def fn(bb: Client) -> str | None:
        seen = [p.position[:2] for p in board.DETECTIONS.get(bb, []) if in_pick_area(cfg, p)]
        SPOT.write(bb, free_spot(seen, half))
        return None

    return fn


def _set_down(cfg: CellConfig, name: str) -> py_trees.behaviour.Behaviour:
    """Look, set the held pellet down on the tray's freest spot, let go, go up."""

    def targets(bb: Client) -> list[dict[str, Any]]:
        x, y = SPOT.read(bb)
        z = set_down_height(cfg, bb)
        return blended(down(x, y, SAFE_Z, 0.0, free_yaw=True),
                       down(x, y, z, 0.0, linear=True, speed=0.5, free_yaw=True))

    def up(bb: Client) -> list[dict[str, Any]]:
        tcp = board.ROBOT_STATE.read(bb)["tcp"]
        return [{"pose": [tcp[0], tcp[1], SAFE_Z, *tcp[3:7]], "linear": True}]

    def event(bb: Client) -> dict[str, Any]:
        tracks = board.TRACKS.get(bb, None)
        track = tracks.current if tracks is not None and tracks.held else None
        return {"track": track, "position": [round(v, 4) for v in SPOT.read(bb)]}

    def forget(bb: Client) -> str | None:
        tracks_of(bb).set_down(SPOT.read(bb))
        return None

    return py_trees.composites.Sequence(name, memory=True, children=[
        Moves(f"ViewTo{name}", lambda bb: [pick_view(cfg)]),
        Capture(f"CaptureTo{name}"),
        Detect(f"DetectTo{name}"),
        Compute(f"ChooseSpotTo{name}", choose_spot(cfg), reads=(board.DETECTIONS,),
                writes=(SPOT,)),
        Moves(f"LowerTo{name}", targets, reads=(SPOT, board.HELD)),
        Gripper(f"LetGoTo{name}", "open", width=let_go_width(cfg), reads=(board.PICK,)),
        Moves(f"UpFrom{name}", up, reads=(board.ROBOT_STATE,)),
        Emit(f"{name}Event", "set_down", event, reads=(SPOT, board.TRACKS)),
        Compute(f"ForgetAfter{name}", forget, reads=(SPOT,), writes=(board.TRACKS,)),
    ])


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """SetDownIfHolding: nothing with an empty hand; else look, set it down, let go, go up."""
    return py_trees.composites.Selector("SetDownIfHolding", memory=True, children=[
        Condition("HandEmpty", lambda bb: not holding(bb), reads=(board.ROBOT_STATE,)),
        _set_down(cfg, "SetDown"),
    ])


def aside(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """A pellet picked by its end faces, where the placement needs it upright: set down
    in the open and picked again across its diameter by the next cycle.

    The change-over stands up a pellet held across its diameter by turning the tool about
    the closing axis; one held by its end faces has its axis along the closing axis, and
    no turn of a tool pointing down stands it up. Gripped by its ends, it came from the
    rim or from between two others; set down on the tray's freest spot, it has room on
    every side.
    """
    return py_trees.composites.Sequence("EndGripped", memory=True, children=[
        Condition("ByItsEnds", end_gripped, reads=(board.PICK,)),
        _set_down(cfg, "SetAside"),
    ])


class KnowsHolding(py_trees.behaviour.Behaviour):
    """SUCCESS if the gripper holds something, FAILURE if not; RUNNING until a robot/state says.

    Past `timeout_s` with no state it says FAILURE (not holding, as far as anyone knows).
    """

    def __init__(self, name: str, timeout_s: float) -> None:
        super().__init__(name)
        self.timeout_s = timeout_s
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.ROBOT_STATE,))
        self._deadline = 0.0

    def initialise(self) -> None:
        """Start the wait for a state."""
        self._deadline = time.monotonic() + self.timeout_s
        self.feedback_message = "waiting for a robot/state"

    def update(self) -> Status:
        """Answer from the last state once there is one."""
        if board.ROBOT_STATE.get(self.bb, None) is None:
            return Status.RUNNING if time.monotonic() < self._deadline else Status.FAILURE
        held = holding(self.bb)
        self.feedback_message = "holding" if held else "empty"
        return Status.SUCCESS if held else Status.FAILURE
