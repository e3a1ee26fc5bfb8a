"""Motion primitives of the tree: move along targets, open and close the gripper."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

from py_trees.blackboard import Client

from cell.bus import keys
from trees import board
from trees.board import KeyLike
from trees.bus_action import BusAction, Failure, Reply, Request

logger = logging.getLogger(__name__)

Target = dict[str, Any]  # a robot/move request body
TargetsFn = Callable[[Client], Sequence[Target]]  # blackboard client -> move bodies

MOVE_TIMEOUT_S = 60.0
# robot/move error codes that refuse a target the arm cannot take from where it stands
# (nothing moved): another way there may work
REFUSALS = frozenset({"out_of_limits", "unreachable", "outside_workspace", "self_collision"})


class Moves(BusAction):
    """Sends robot/move requests one after another; targets are computed at initialise.

    `targets(bb)` reads the blackboard (keys named in `reads`) and returns the move bodies
    ({"pose": [7], "linear": bool, "speed": s} or {"joints": [7]}). An empty list succeeds.
    A body marked `"blend": True` (`trees.common.blended`) goes with the next one in one
    request (robot/move's `then`): the arm passes through it without stopping.
    A target function that raises ValueError (no target for this data) fails the stage
    as `no_target`; any other exception is a bug and propagates.
    """

    def __init__(self, name: str, targets: TargetsFn, reads: Sequence[KeyLike] = ()) -> None:
        super().__init__(name)
        self.targets_fn = targets
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads, (board.LAST_MOVE_S,))
        self._queue: list[Target] = []
        self._total = 0

    def first_request(self) -> Request | None:
        try:
            self._queue = list(self.targets_fn(self.bb))
        except ValueError as exc:
            raise Failure("no_target", f"{self.name}: {exc}") from exc
        self._total = len(self._queue)
        board.LAST_MOVE_S.write(self.bb, 0.0)
        return self._next() if self._queue else None

    def on_reply(self, reply: Reply) -> Request | None:
        body = reply.body or {}
        duration = float(body.get("duration", 0.0))
        fastest = float(body.get("min_duration") or 0.0)
        logger.debug("%s move %d/%d: %.3f s (fastest %.3f s)", self.name,
                     self._total - len(self._queue), self._total, duration, fastest)
        board.LAST_MOVE_S.write(self.bb, board.LAST_MOVE_S.read(self.bb) + duration)
        if self.ctx is not None and self.ctx.timing is not None:
            self.ctx.timing.on_motion(duration, fastest)
        return self._next() if self._queue else None

    def _next(self) -> Request:
        group = [self._queue.pop(0)]
        while group[-1].get("blend") and self._queue:  # one motion through them: no stop
            group.append(self._queue.pop(0))
        first, *then = ({k: v for k, v in t.items() if k != "blend"} for t in group)
        done = self._total - len(self._queue)
        req = Request.json(keys.ROBOT_MOVE, {**first, "then": then} if then else first,
                           timeout=MOVE_TIMEOUT_S)
        self.feedback_message = f"move {done}/{self._total}"
        return req


class TryMoves(Moves):
    """Moves whose refusal the tree expects and handles (another way there): no error event."""

    def reports(self, failure: Failure) -> bool:
        """Only what is not a refusal of the target is an error to report."""
        return failure.code not in REFUSALS


class Gripper(BusAction):
    """Opens, or closes with a force; `expect_holding` makes an empty close a failure.

    `max_width` makes a close that holds something wider a failure too (`crowded_grasp`):
    fingers that closed on one pellet across its diameter stop at that diameter, and a
    pellet caught with it (one leaning on it, seen lying) holds them further apart. It may
    be a function of the blackboard (keys in `reads`): the limit of this grasp, or None.
    So may `width`, the opening of an open.
    """

    def __init__(
        self,
        name: str,
        command: str,
        force: float | None = None,
        expect_holding: bool | None = None,
        width: float | Callable[[Client], float] | None = None,
        max_width: float | Callable[[Client], float | None] | None = None,
        reads: Sequence[KeyLike] = (),
    ) -> None:
        super().__init__(name)
        self.command = command
        self.max_width = max_width
        self._limit: float | None = None
        self.force = force
        self.width = width
        self.expect_holding = expect_holding
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads, (board.HOLDING,))

    def first_request(self) -> Request:
        limit = self.max_width
        self._limit = limit(self.bb) if callable(limit) else limit
        body: dict[str, Any] = {"command": self.command}
        if self.force is not None:
            body["force"] = self.force
        if self.width is not None:
            body["width"] = self.width(self.bb) if callable(self.width) else self.width
        return Request.json(keys.ROBOT_GRIPPER, body, timeout=15.0)

    def on_reply(self, reply: Reply) -> Request | None:
        body = reply.body or {}
        holding = bool(body.get("holding"))
        board.HOLDING.write(self.bb, holding)
        if self.expect_holding is True and not holding:
            raise Failure(
                "grasp_failed", f"the gripper closed on nothing (width {body.get('width')})"
            )
        if self.expect_holding is False and holding:
            raise Failure("still_holding", "the gripper still holds something")
        width = body.get("width")
        if (self._limit is not None and holding and isinstance(width, int | float)
                and width > self._limit):
            raise Failure(
                "crowded_grasp",
                f"the fingers closed at {width * 1e3:.1f} mm, wider than one pellet "
                f"({self._limit * 1e3:.1f} mm at most): another is caught with it",
            )
        return None
