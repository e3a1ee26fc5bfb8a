"""Change-over (paper §3.3.1): set a lying pellet down standing, look, re-grasp it upright.

A sleeping pellet is held across its diameter with its axis along the TCP's x axis.
Turning the tool a quarter turn about the closing axis (TCP y) stands the axis up; the
tool then points sideways (`tree.changeover_tool_yaw_deg`) over the change-over
pedestal. A slant pellet is held at its (estimated) inclination: like the paper, which
lays an inclined pellet down "horizontally like a Sleeping pellet" when it is not near
upright, it is first laid flat on the pedestal with the tool down, so the second
attempt stands it up as a sleeping one — turning by the estimated π/2 − θ instead
would carry the estimate's error into the standing pellet. After each release a fresh
capture of the pedestal tells (Hough circles of the top face) whether the pellet stands
or lies; a standing one is gripped upright, a lying one as it lies, and the change-over
is tried again (bounded).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import py_trees
from scipy.spatial.transform import Rotation

from cell.config import CellConfig
from cell.geometry import view_tcp
from trees.common import (
    APPROACH_DZ,
    DESCENT_SPEED,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Condition,
    Emit,
    base_yaw,
    down,
    get,
    release_width,
    view,
)
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Pose, Segment

RETREAT = 0.075  # m back along the tool axis after release
PLACE_GAP = 0.002  # m above the pedestal when the pellet is let go
ATTEMPTS = 3


LAY_DOWN_ABOVE = math.radians(10.0)  # held inclinations above this are laid flat first


def lays_down(held: dict[str, Any]) -> bool:
    """A slant pellet is laid flat on the pedestal before it is stood up."""
    return float(held.get("incl", 0.0)) > LAY_DOWN_ABOVE


def place_orientation(held: dict[str, Any], transport_yaw: float) -> np.ndarray:
    """TCP rotation at the pedestal: a quarter turn stands a lying pellet up; none lays one."""
    phi = 0.0 if lays_down(held) else float(held.get("sign", 1.0)) * math.pi / 2
    R_down = Rotation.from_euler("z", transport_yaw) * Rotation.from_euler("x", math.pi)
    return (R_down * Rotation.from_euler("y", phi)).as_matrix()


def place_point(cfg: CellConfig, held: dict[str, Any]) -> np.ndarray:
    """Where the TCP lets go: the pellet's lower end (or side) just above the pedestal."""
    cx, cy = cfg.layout.changeover
    top = cfg.layout.changeover_height
    L, d = cfg.pellet.length, cfg.pellet.diameter
    if lays_down(held):
        incl = float(held["incl"])
        return np.array([cx, cy, top + L / 2 * math.sin(incl) + d / 2 * math.cos(incl) + PLACE_GAP])
    return np.array([cx, cy, top + L / 2 + PLACE_GAP])


def _transport_yaw(cfg: CellConfig, held: dict[str, Any]) -> float:
    """TCP yaw while carrying, so the tool ends up pointing along `changeover_tool_yaw_deg`."""
    return math.radians(cfg.tree.changeover_tool_yaw_deg)


def _pose(p: np.ndarray, R: np.ndarray, linear: bool = False, speed: float = 1.0) -> dict[str, Any]:
    body: dict[str, Any] = {"pose": [*p.tolist(), *Rotation.from_matrix(R).as_quat().tolist()]}
    if linear:
        body["linear"] = True
    if speed < 1.0:
        body["speed"] = speed
    return body


def make_targets(cfg: CellConfig) -> dict[str, Any]:
    """The target functions of the change-over moves, closed over the config."""
    cx, cy = cfg.layout.changeover
    top = cfg.layout.changeover_height

    def to_pedestal(bb: Any) -> list[dict[str, Any]]:
        held = bb.get("/plan/held")
        yaw = _transport_yaw(cfg, held)
        R = place_orientation(held, yaw)
        tool = R[:, 2]
        place = place_point(cfg, held)
        above = place + np.array([0, 0, APPROACH_DZ]) - tool * (0.0 if lays_down(held) else 0.02)
        return [
            down(cx, cy, max(SAFE_Z, top + 0.12), yaw),
            _pose(above, R),
            _pose(place, R, speed=DESCENT_SPEED),  # a short joint move: no wrist singularity
        ]

    def retreat(bb: Any) -> list[dict[str, Any]]:
        held = bb.get("/plan/held")
        yaw = _transport_yaw(cfg, held)
        R = place_orientation(held, yaw)
        place = place_point(cfg, held)
        if lays_down(held):  # the tool points down: straight up
            return [_pose(place + [0, 0, 0.10], R, speed=DESCENT_SPEED)]
        back = place - R[:, 2] * RETREAT
        return [_pose(back, R, speed=DESCENT_SPEED), _pose(back + [0, 0, 0.08], R)]

    def look(bb: Any) -> list[dict[str, Any]]:
        return [view(view_tcp(cfg, cx, cy, top + cfg.camera.capture_height - 0.05))]

    def regrasp(bb: Any) -> list[dict[str, Any]]:
        g = bb.get("/plan/regrasp")
        free = bool(g.get("upright"))
        return [
            down(g["x"], g["y"], g["z"] + APPROACH_DZ, g["yaw"], free_yaw=free),
            down(g["x"], g["y"], g["z"], g["yaw"], linear=True, speed=DESCENT_SPEED, free_yaw=free),
        ]

    def lift(bb: Any) -> list[dict[str, Any]]:
        g = bb.get("/plan/regrasp")
        return [
            down(
                g["x"],
                g["y"],
                max(SAFE_Z, top + 0.12),
                g["yaw"],
                linear=True,
                free_yaw=bool(g.get("upright")),
            )
        ]

    return {
        "to_pedestal": to_pedestal,
        "retreat": retreat,
        "look": look,
        "regrasp": regrasp,
        "lift": lift,
        "quarter_turn": quarter_turn,
    }


def quarter_turn(bb: Any) -> list[dict[str, Any]]:
    """The TCP where it is, turned 90° about the tool axis (to centre an upright pellet)."""
    tcp = bb.get("/robot/state")["tcp"]
    R = Rotation.from_quat(tcp[3:7]) * Rotation.from_euler("z", math.pi / 2)
    # a straight-line move: the TCP stays put (a joint move may dip it on the way)
    return [{"pose": [*tcp[:3], *R.as_quat().tolist()], "linear": True, "speed": DESCENT_SPEED}]


def centre_upright(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Close, open, turn a quarter, close again: the fingers centre the pellet both ways.

    One parallel grip centres a pellet only across the fingers; the pedestal's detection
    can be a few mm off along them, too much for a pocket or a pipe.
    """
    force = cfg.robot.gripper_default_force
    return py_trees.composites.Selector(
        "CentreIfUpright",
        memory=True,
        children=[
            Condition(
                "Lying",
                lambda bb: not get(bb, "/plan/regrasp", {}).get("upright"),
                reads=("/plan/regrasp",),
            ),
            py_trees.composites.Sequence(
                "Centre",
                memory=True,
                children=[
                    Gripper("OpenToTurn", "open", width=release_width(cfg)),
                    Moves("QuarterTurn", quarter_turn, reads=("/robot/state",)),
                    Gripper("CloseCentred", "close", force=force, expect_holding=True),
                ],
            ),
        ],
    )


def decide_regrasp(cfg: CellConfig) -> Any:
    """From the pedestal detections: grip upright (standing) or as it lies (lying)."""
    cx, cy = cfg.layout.changeover
    top = cfg.layout.changeover_height
    L, d = cfg.pellet.length, cfg.pellet.diameter

    def fn(bb: Any) -> str | None:
        dets = [
            p
            for p in get(bb, "/perception/detections", [])
            if np.hypot(p["position"][0] - cx, p["position"][1] - cy) < 0.07
        ]
        if not dets:
            return "changeover_lost: no pellet seen on the change-over pedestal"
        p = min(dets, key=lambda q: np.hypot(q["position"][0] - cx, q["position"][1] - cy))
        x, y = p["position"][:2]
        if p["state"] == "standing":
            yaw = base_yaw(cfg, cx, cy)
            bb.set(
                "/plan/regrasp",
                {"x": x, "y": y, "z": top + L - STANDING_GRIP_DOWN, "yaw": yaw, "upright": True},
            )
            bb.set("/plan/held", {"upright": True, "incl": math.pi / 2, "sign": 1.0})
        else:
            yaw = float(p["yaw"] or 0.0)
            bb.set(
                "/plan/regrasp", {"x": x, "y": y, "z": top + d / 2, "yaw": yaw, "upright": False}
            )
            bb.set("/plan/held", {"upright": False, "incl": 0.0, "sign": 1.0})
        return None

    return fn


def _upright(bb: Any) -> str | None:
    held = get(bb, "/plan/held", {})
    return (
        None
        if held.get("upright")
        else "changeover_lying: the pellet lay down on the pedestal; trying again"
    )


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """ChangeOver: skipped for pellets already held upright."""
    t = make_targets(cfg)
    force = cfg.robot.gripper_default_force
    attempt = py_trees.composites.Sequence(
        "ChangeOverAttempt",
        memory=True,
        children=[
            Moves("ToPedestal", t["to_pedestal"], reads=("/plan/held",)),
            Gripper("Release", "open", width=release_width(cfg)),
            Moves("Retreat", t["retreat"], reads=("/plan/held",)),
            Moves("LookAtPedestal", t["look"]),
            Capture("CapturePedestal", view="changeover"),
            Segment("SegmentPedestal", plane_z=cfg.layout.changeover_height),
            Pose("PosePedestal", plane_z=cfg.layout.changeover_height),
            Compute(
                "DecideRegrasp",
                decide_regrasp(cfg),
                reads=("/perception/detections",),
                writes=("/plan/regrasp", "/plan/held"),
            ),
            Moves("Regrasp", t["regrasp"], reads=("/plan/regrasp",)),
            Gripper("CloseOnPedestal", "close", force=force, expect_holding=True),
            centre_upright(cfg),
            Moves("LiftFromPedestal", t["lift"], reads=("/plan/regrasp",)),
            Compute("HeldUpright", _upright, reads=("/plan/held",)),
            Emit("ChangeoverEvent", "changeover", lambda bb: {"upright": True}),
        ],
    )
    return py_trees.composites.Selector(
        "ChangeOver",
        memory=True,
        children=[
            Condition(
                "AlreadyUpright",
                lambda bb: bool(get(bb, "/plan/held", {}).get("upright")),
                reads=("/plan/held",),
            ),
            py_trees.decorators.Retry("ChangeOverRetry", attempt, ATTEMPTS),
        ],
    )
