"""Small behaviours and pose helpers the stages share."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import py_trees
from py_trees.common import Access, Status

from cell.config import CellConfig
from cell.geometry import tool_down

SAFE_Z = 0.16  # m: TCP height for transit over the cell
APPROACH_DZ = 0.06  # m: above a grasp or place pose before the straight-line descent
DESCENT_SPEED = 0.5
STANDING_GRIP_DOWN = 0.013  # m: TCP below the top of an upright pellet when held
RELEASE_MARGIN = 0.006  # m per side: how far the fingers open to let go of a pellet


def release_width(cfg: CellConfig) -> float:
    """Finger opening that lets go without reaching neighbours (grid pockets, pipes)."""
    return cfg.pellet.diameter + 2 * RELEASE_MARGIN


def grasp_width(cfg: CellConfig) -> float:
    """Finger opening for a grasp: the span the planner's sections assume."""
    from cell.planning.model import PlanParams

    return PlanParams.from_config(cfg).open_span


def base_yaw(cfg: CellConfig, x: float, y: float) -> float:
    """Direction from the robot base to a point on the table."""
    bx, by = cfg.layout.robot_base
    return math.atan2(y - by, x - bx)


def down(
    x: float,
    y: float,
    z: float,
    yaw: float,
    linear: bool = False,
    speed: float = 1.0,
    free_yaw: bool = False,
) -> dict[str, Any]:
    """A robot/move body: the TCP straight down at (x, y, z) with a yaw.

    `free_yaw` lets the driver turn the tool about its axis to reach (an upright pellet,
    or a camera view, does not care).
    """
    body: dict[str, Any] = {"pose": tool_down(x, y, z, yaw)}
    if linear:
        body["linear"] = True
    if speed < 1.0:
        body["speed"] = speed
    if free_yaw:
        body["free_yaw"] = True
    return body


def view(pose: list[float]) -> dict[str, Any]:
    """A robot/move body to a camera view.

    Not `free_yaw`: the camera sits beside the tool axis, so turning about that axis
    would swing the view away.
    """
    return {"pose": pose}


class Compute(py_trees.behaviour.Behaviour):
    """A pure step on the blackboard (no bus): `fn(bb)` returns None, or an error message."""

    def __init__(
        self,
        name: str,
        fn: Callable[[Any], str | None],
        reads: tuple[str, ...] = (),
        writes: tuple[str, ...] = (),
    ) -> None:
        super().__init__(name)
        self.fn = fn
        self.bb = self.attach_blackboard_client(name=name)
        for key in reads:
            if key not in writes:
                self.bb.register_key(key, access=Access.READ)
        for key in (*writes, "/errors/code", "/errors/message", "/errors/stage"):
            self.bb.register_key(key, access=Access.WRITE)
        self.ctx: Any = None

    def setup(self, **kwargs: Any) -> None:
        """Keep the context for events."""
        self.ctx = kwargs.get("context")

    def update(self) -> Status:
        """Run the function once."""
        error = self.fn(self.bb)
        if error is None:
            self.feedback_message = "done"
            return Status.SUCCESS
        code, _, message = error.partition(": ")
        self.bb.set("/errors/code", code)
        self.bb.set("/errors/message", message)
        self.bb.set("/errors/stage", self.name)
        self.feedback_message = error
        if self.ctx is not None:
            self.ctx.emit("error", stage=self.name, code=code, message=message)
        return Status.FAILURE


class Condition(py_trees.behaviour.Behaviour):
    """SUCCESS if `test(bb)` holds, else FAILURE (a branch choice, not an error)."""

    def __init__(self, name: str, test: Callable[[Any], bool], reads: tuple[str, ...] = ()) -> None:
        super().__init__(name)
        self.test = test
        self.bb = self.attach_blackboard_client(name=name)
        for key in reads:
            self.bb.register_key(key, access=Access.READ)

    def update(self) -> Status:
        """Evaluate the test."""
        return Status.SUCCESS if self.test(self.bb) else Status.FAILURE


class Emit(py_trees.behaviour.Behaviour):
    """Publishes an event built from the blackboard, then succeeds."""

    def __init__(
        self,
        name: str,
        kind: str,
        fields: Callable[[Any], dict[str, Any]],
        reads: tuple[str, ...] = (),
    ) -> None:
        super().__init__(name)
        self.kind = kind
        self.fields = fields
        self.bb = self.attach_blackboard_client(name=name)
        for key in reads:
            self.bb.register_key(key, access=Access.READ)
        self.ctx: Any = None

    def setup(self, **kwargs: Any) -> None:
        """Keep the context for events."""
        self.ctx = kwargs.get("context")

    def update(self) -> Status:
        """Publish and succeed."""
        if self.ctx is not None:
            self.ctx.emit(self.kind, **self.fields(self.bb))
        return Status.SUCCESS


def get(bb: Any, key: str, default: Any = None) -> Any:
    """A blackboard value, or a default if it is not set yet."""
    try:
        return bb.get(key)
    except KeyError:
        return default
