"""Small behaviours and pose helpers the stages share."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import py_trees
from py_trees.blackboard import Client
from py_trees.common import Status

from cell.config import CellConfig
from cell.geometry import tool_down, view_tcp
from trees import board
from trees.board import KeyLike
from trees.bus_action import Context, record_failure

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


def end_gripped(bb: Client) -> bool:
    """The planned pick grips the pellet by its end faces (PICK's `end_grip`)."""
    plan = board.PICK.get(bb, None)
    return plan is not None and plan.end_grip


def for_the_grip(across: float, ends: float) -> Callable[[Client], float]:
    """A finger width of the planned grip: `across` a diameter, or over the `ends` of an
    end grip (a function of the blackboard: reads PICK)."""
    return lambda bb: ends if end_gripped(bb) else across


def open_width(cfg: CellConfig) -> Callable[[Client], float]:
    """Finger opening for the planned grasp: across the diameter, or over the end faces."""
    from cell.planning.model import PlanParams

    return for_the_grip(grasp_width(cfg), PlanParams.from_config(cfg).end_span)


def let_go_width(cfg: CellConfig) -> Callable[[Client], float]:
    """`release_width`, or as much wider than the pellet's length for an end grip."""
    return for_the_grip(release_width(cfg), cfg.pellet.length * (1 + cfg.pellet.tolerance)
                        + 2 * RELEASE_MARGIN)


# m the fingers' pads and joints give under the grasp force, beyond the pellet's own size
PAD_GIVE = 0.0003


def one_pellet_width(cfg: CellConfig) -> float:
    """The widest the fingers stop when they close on one pellet across its diameter."""
    return cfg.pellet.diameter * (1 + cfg.pellet.tolerance) + PAD_GIVE


def one_pellet_length(cfg: CellConfig) -> float:
    """The widest the fingers stop when they close on one pellet's end faces."""
    return cfg.pellet.length * (1 + cfg.pellet.tolerance) + PAD_GIVE


def base_yaw(cfg: CellConfig, x: float, y: float) -> float:
    """Direction from the robot base to a point on the table."""
    bx, by = cfg.layout.robot_base
    return math.atan2(y - by, x - bx)


def move(
    pose: list[float], linear: bool = False, speed: float = 1.0, free_yaw: bool = False
) -> dict[str, Any]:
    """A robot/move body to a TCP pose [x, y, z, qx, qy, qz, qw].

    `free_yaw` lets the driver turn the tool about its axis to reach (an upright pellet
    does not care; a camera view does).
    """
    body: dict[str, Any] = {"pose": list(pose)}
    if linear:
        body["linear"] = True
    if speed < 1.0:
        body["speed"] = speed
    if free_yaw:
        body["free_yaw"] = True
    return body


def blended(*targets: dict[str, Any]) -> list[dict[str, Any]]:
    """Move bodies the arm passes through without stopping, to a stop at the last one.

    For a way in to a straight line whose first part is clear of everything (a descent
    from above): the corner between two moves is cut, only within the first half of
    the next one, so the line's last half is exact.
    """
    return [*({**t, "blend": True} for t in targets[:-1]), *targets[-1:]]


def down(
    x: float,
    y: float,
    z: float,
    yaw: float,
    linear: bool = False,
    speed: float = 1.0,
    free_yaw: bool = False,
) -> dict[str, Any]:
    """A robot/move body: the TCP straight down at (x, y, z) with a yaw."""
    return move(tool_down(x, y, z, yaw), linear, speed, free_yaw)


def pick_view(cfg: CellConfig, side: tuple[float, float] = (0.0, 0.0)) -> dict[str, Any]:
    """A robot/move body to the view of the whole pick area (`side`: a side view's
    direction, `camera.side_view_offset` along it)."""
    d = cfg.camera.side_view_offset
    return view(view_tcp(cfg, side[0] * d, side[1] * d))


def view(pose: list[float]) -> dict[str, Any]:
    """A robot/move body to a camera view.

    Not `free_yaw`: the camera sits beside the tool axis, so turning about that axis
    would swing the view away.
    """
    return {"pose": pose}


def _client(
    node: py_trees.behaviour.Behaviour, reads: tuple[KeyLike, ...], writes: tuple[KeyLike, ...]
) -> Client:
    bb = node.attach_blackboard_client(name=node.name)
    board.register(bb, reads, writes)
    return bb


class Step(py_trees.behaviour.Behaviour):
    """A blackboard step with the bus context: declared keys, events, and `fail`.

    The base of the stages that need no peer: Compute, Emit and Stage.
    """

    def __init__(
        self, name: str, reads: tuple[KeyLike, ...] = (), writes: tuple[KeyLike, ...] = ()
    ) -> None:
        super().__init__(name)
        self.bb = _client(self, reads, (*writes, board.ERROR))
        self.ctx: Context | None = None

    def setup(self, **kwargs: Any) -> None:
        """Keep the context for events."""
        self.ctx = kwargs.get("context")

    def emit(self, kind: str, **fields: Any) -> None:
        """Publish an event (none without a context)."""
        if self.ctx is not None:
            self.ctx.emit(kind, **fields)

    def fail(self, code: str, message: str) -> Status:
        """Fail the step with an error (`record_failure`)."""
        self.feedback_message = f"{code}: {message}"
        record_failure(self.bb, self.ctx, self.name, code, message)
        return Status.FAILURE


class Compute(Step):
    """A pure step on the blackboard (no bus): `fn(bb)` returns None, or "code: message".

    A returned error fails the stage through `record_failure` (blackboard and event).
    """

    def __init__(
        self,
        name: str,
        fn: Callable[[Client], str | None],
        reads: tuple[KeyLike, ...] = (),
        writes: tuple[KeyLike, ...] = (),
    ) -> None:
        super().__init__(name, reads, writes)
        self.fn = fn

    def update(self) -> Status:
        """Run the function once."""
        error = self.fn(self.bb)
        if error is None:
            self.feedback_message = "done"
            return Status.SUCCESS
        code, _, message = error.partition(": ")
        status = self.fail(code, message)
        self.feedback_message = error
        return status


def holding(bb: Client) -> bool:
    """The last robot/state says the gripper holds something."""
    state = board.ROBOT_STATE.get(bb, None)
    return bool(state and state.get("gripper", {}).get("holding"))


class StillHeld(Step):
    """Before a placement lets go: the gripper still holds (else `dropped`: it fell on the way).

    With no robot/state yet there is no evidence of a drop: it passes.
    """

    def __init__(self, name: str) -> None:
        super().__init__(name, reads=(board.ROBOT_STATE,))

    def update(self) -> Status:
        """Fail as `dropped` when the last state says the fingers hold nothing."""
        if board.ROBOT_STATE.get(self.bb, None) is not None and not holding(self.bb):
            return self.fail("dropped", "the pellet left the gripper on the way")
        return Status.SUCCESS


class Condition(py_trees.behaviour.Behaviour):
    """SUCCESS if `test(bb)` holds, else FAILURE (a branch choice, not an error)."""

    def __init__(
        self, name: str, test: Callable[[Client], bool], reads: tuple[KeyLike, ...] = ()
    ) -> None:
        super().__init__(name)
        self.test = test
        self.bb = _client(self, reads, ())

    def update(self) -> Status:
        """Evaluate the test."""
        return Status.SUCCESS if self.test(self.bb) else Status.FAILURE


class Emit(Step):
    """Publishes an event built from the blackboard, then succeeds."""

    def __init__(
        self,
        name: str,
        kind: str,
        fields: Callable[[Client], dict[str, Any]],
        reads: tuple[KeyLike, ...] = (),
    ) -> None:
        super().__init__(name, reads)
        self.kind = kind
        self.fields = fields

    def update(self) -> Status:
        """Publish and succeed."""
        self.emit(self.kind, **self.fields(self.bb))
        return Status.SUCCESS


def get(bb: Any, key: str, default: Any = None) -> Any:
    """A blackboard value, or a default if it is not set yet."""
    try:
        return bb.get(key)
    except KeyError:
        return default


class Stage(Step):
    """A blackboard step that knows the config; `run()` decides.

    Subclasses name their keys in `reads` and `writes` and return SUCCESS, FAILURE (a
    branch not taken) or `self.fail(code, message)` (an error the cycle recovers from).
    """

    reads: tuple[KeyLike, ...] = ()
    writes: tuple[KeyLike, ...] = ()

    def __init__(self, name: str, cfg: CellConfig) -> None:
        super().__init__(name, self.reads, self.writes)
        self.cfg = cfg

    def run(self) -> Status:
        """The step; SUCCESS by default."""
        return Status.SUCCESS

    def update(self) -> Status:
        """Run the step once."""
        return self.run()
