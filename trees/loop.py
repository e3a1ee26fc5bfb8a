"""The cycle loop and its guards: repeat until the pick area is clear, bounded retries."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import py_trees
from py_trees.common import Status

from trees import board
from trees.bus_action import Context, record_failure
from trees.motion import REFUSALS

logger = logging.getLogger(__name__)

NOT_COUNTED = {"estop"}  # failures that are not the cycle's fault


def failed_with(bb: py_trees.blackboard.Client, code: str) -> bool:
    """The last failure on the blackboard has this code."""
    error = board.ERROR.get(bb, None)
    return error is not None and error.code == code


class UntilClear(py_trees.decorators.Decorator):
    """Runs the pick cycle again and again until /cell/clear, /cell/stuck or /cell/full is set.

    A failed cycle is retried from a fresh capture; more than `retries` failures in a
    row fail the loop (a clear failure status and an `error` event). A cycle cut short
    by the e-stop is not counted. A cycle that failed on a refused move sets
    /robot/refused: the next one starts from home, not again from where the arm was
    refused (the same request from the same place is refused the same way).
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, retries: int) -> None:
        super().__init__(name=name, child=child)
        self.retries = retries
        self.failures = 0
        self.ctx: Context | None = None
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.CLEAR, board.STUCK, board.FULL),
                       writes=(board.ERROR, board.CYCLES, board.RETRIES, board.TRACKS,
                               board.REFUSED))

    def setup(self, **kwargs: Any) -> None:
        """Keep the context for events."""
        self.ctx = kwargs.get("context")
        board.CYCLES.write(self.bb, 0)
        board.RETRIES.write(self.bb, 0)

    def update(self) -> Status:
        """Decide after each cycle: again, done, or give up."""
        status = self.decorated.status
        if status == Status.RUNNING:
            self.feedback_message = f"cycle {board.CYCLES.read(self.bb) + 1}"
            return Status.RUNNING
        if status == Status.SUCCESS:
            self.failures = 0
            board.CYCLES.write(self.bb, board.CYCLES.read(self.bb) + 1)
            if any(k.get(self.bb, False) for k in (board.CLEAR, board.STUCK, board.FULL)):
                return Status.SUCCESS
            return Status.RUNNING  # next tick re-initialises the cycle: a fresh capture
        error = board.ERROR.get(self.bb, None) or board.StageError("?", "unknown", "")
        board.ERROR.write(self.bb, None)  # read once: a later failure must write its own
        stage, code, message = error.stage, error.code, error.message
        if code in NOT_COUNTED:
            return Status.RUNNING
        board.REFUSED.write(self.bb, code in REFUSALS)
        tracks = board.TRACKS.get(self.bb, None)
        if tracks is not None:
            tracks.pick_failed(dropped=code == "dropped")
        self.failures += 1
        board.RETRIES.write(self.bb, board.RETRIES.read(self.bb) + 1)
        if self.failures > self.retries:
            self.feedback_message = f"gave up after {self.failures} failed cycles: {stage}: {code}"
            if self.ctx is not None:
                self.ctx.emit(
                    "error",
                    stage=stage,
                    code="retries_exhausted",
                    message=f"{self.failures} failed cycles in a row; last {code}: {message}",
                )
            return Status.FAILURE
        self.feedback_message = f"retry {self.failures}/{self.retries} after {stage}: {code}"
        if self.ctx is not None:
            self.ctx.emit(
                "retry",
                attempt=self.failures,
                of=self.retries,
                stage=stage,
                code=code,
                message=message,
            )
        return Status.RUNNING


class EstopTolerant(py_trees.decorators.Decorator):
    """Runs its child again when the e-stop cut it short (outside the cycle loop, e.g. homing).

    The controller does not tick while the e-stop is engaged, so the child starts again
    on the first tick after release; any other failure passes through.
    """

    def __init__(self, child: py_trees.behaviour.Behaviour) -> None:
        super().__init__(name=f"{child.name}~", child=child)
        self.bb = self.attach_blackboard_client(name=self.name)
        board.register(self.bb, writes=(board.ERROR,))

    def update(self) -> Status:
        """RUNNING again after an e-stop failure, else the child's status."""
        status = self.decorated.status
        if status == Status.FAILURE and failed_with(self.bb, "estop"):
            board.ERROR.write(self.bb, None)
            self.feedback_message = "cut short by the e-stop: again after release"
            return Status.RUNNING
        return status


class RetryOnCode(py_trees.decorators.Decorator):
    """Runs its child again (at most `attempts` times in all) while it fails with `code`."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, code: str,
                 attempts: int) -> None:
        super().__init__(name=name, child=child)
        self.code, self.attempts, self.tries = code, attempts, 0
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.ERROR,))

    def initialise(self) -> None:
        """A fresh count."""
        self.tries = 0

    def update(self) -> Status:
        """RUNNING again after a failure with the code, while attempts remain."""
        status = self.decorated.status
        if status == Status.FAILURE and failed_with(self.bb, self.code):
            self.tries += 1
            if self.tries < self.attempts:
                self.feedback_message = f"{self.code}: try {self.tries + 1}/{self.attempts}"
                return Status.RUNNING
        return status


class WaitForPeers(py_trees.behaviour.Behaviour):
    """Waits (bounded) until the peers the cycle needs hold their liveliness tokens."""

    def __init__(self, name: str, peers: Sequence[str], timeout: float) -> None:
        super().__init__(name)
        self.peers = list(peers)
        self.timeout = timeout
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.ALIVE,), writes=(board.ERROR,))
        self.ctx: Context | None = None
        self._deadline = 0.0

    def setup(self, **kwargs: Any) -> None:
        """Keep the context for events."""
        self.ctx = kwargs.get("context")

    def initialise(self) -> None:
        """Start the clock."""
        self._deadline = time.monotonic() + self.timeout

    def update(self) -> Status:
        """SUCCESS when all are alive, FAILURE past the timeout."""
        alive = board.ALIVE.get(self.bb, set())
        missing = [p for p in self.peers if not any(a == p or a.startswith(p + "/") for a in alive)]
        if not missing:
            self.feedback_message = "all peers alive"
            return Status.SUCCESS
        self.feedback_message = f"waiting for {', '.join(missing)}"
        if time.monotonic() > self._deadline:
            record_failure(self.bb, self.ctx, self.name, "peers_missing",
                           f"no liveliness token from {', '.join(missing)}")
            return Status.FAILURE
        return Status.RUNNING
