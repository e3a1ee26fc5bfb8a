"""The cycle loop and its guards: repeat until the pick area is clear, bounded retries."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import py_trees
from py_trees.common import Access, Status

from trees.bus_action import Context
from trees.common import get

logger = logging.getLogger(__name__)

NOT_COUNTED = {"estop"}  # failures that are not the cycle's fault


class UntilClear(py_trees.decorators.Decorator):
    """Runs the pick cycle again and again until /cell/clear or /cell/stuck is set.

    A failed cycle is retried from a fresh capture; more than `retries` failures in a
    row fail the loop (a clear failure status and an `error` event). A cycle cut short
    by the e-stop is not counted.
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, retries: int) -> None:
        super().__init__(name=name, child=child)
        self.retries = retries
        self.failures = 0
        self.ctx: Context | None = None
        self.bb = self.attach_blackboard_client(name=name)
        for key in ("/cell/clear", "/cell/stuck"):
            self.bb.register_key(key, access=Access.READ)
        for key in ("/errors/code", "/errors/message", "/errors/stage"):
            self.bb.register_key(key, access=Access.WRITE)
        self.bb.register_key("/cell/cycles", access=Access.WRITE)
        self.bb.register_key("/cell/retries", access=Access.WRITE)

    def setup(self, **kwargs: Any) -> None:
        """Keep the context for events."""
        self.ctx = kwargs.get("context")
        self.bb.set("/cell/cycles", 0)
        self.bb.set("/cell/retries", 0)

    def update(self) -> Status:
        """Decide after each cycle: again, done, or give up."""
        status = self.decorated.status
        if status == Status.RUNNING:
            self.feedback_message = f"cycle {self.bb.get('/cell/cycles') + 1}"
            return Status.RUNNING
        if status == Status.SUCCESS:
            self.failures = 0
            self.bb.set("/cell/cycles", self.bb.get("/cell/cycles") + 1)
            if get(self.bb, "/cell/clear") or get(self.bb, "/cell/stuck"):
                return Status.SUCCESS
            return Status.RUNNING  # next tick re-initialises the cycle: a fresh capture
        code = get(self.bb, "/errors/code") or "unknown"
        message = get(self.bb, "/errors/message") or ""
        stage = get(self.bb, "/errors/stage") or "?"
        for key in ("/errors/code", "/errors/message", "/errors/stage"):
            self.bb.set(key, None)  # read once: a later failure must write its own
        if code in NOT_COUNTED:
            return Status.RUNNING
        self.failures += 1
        self.bb.set("/cell/retries", self.bb.get("/cell/retries") + 1)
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
        self.bb.register_key("/errors/code", access=Access.WRITE)

    def update(self) -> Status:
        """RUNNING again after an e-stop failure, else the child's status."""
        status = self.decorated.status
        if status == Status.FAILURE and get(self.bb, "/errors/code") == "estop":
            self.bb.set("/errors/code", None)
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
        self.bb.register_key("/errors/code", access=Access.READ)

    def initialise(self) -> None:
        """A fresh count."""
        self.tries = 0

    def update(self) -> Status:
        """RUNNING again after a failure with the code, while attempts remain."""
        status = self.decorated.status
        if status == Status.FAILURE and get(self.bb, "/errors/code") == self.code:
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
        self.bb.register_key("/cell/alive", access=Access.READ)
        for key in ("/errors/code", "/errors/message", "/errors/stage"):
            self.bb.register_key(key, access=Access.WRITE)
        self._deadline = 0.0

    def initialise(self) -> None:
        """Start the clock."""
        self._deadline = time.monotonic() + self.timeout

    def update(self) -> Status:
        """SUCCESS when all are alive, FAILURE past the timeout."""
        alive = get(self.bb, "/cell/alive") or set()
        missing = [p for p in self.peers if not any(a == p or a.startswith(p + "/") for a in alive)]
        if not missing:
            self.feedback_message = "all peers alive"
            return Status.SUCCESS
        self.feedback_message = f"waiting for {', '.join(missing)}"
        if time.monotonic() > self._deadline:
            self.bb.set("/errors/code", "peers_missing")
            self.bb.set("/errors/message", f"no liveliness token from {', '.join(missing)}")
            self.bb.set("/errors/stage", self.name)
            return Status.FAILURE
        return Status.RUNNING
