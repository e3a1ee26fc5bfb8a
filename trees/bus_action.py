"""The one bus-action base of every stage that talks to a peer: send, poll, hooks."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Protocol

import py_trees
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.codec import BusError, decode, encode
from cell.bus.pool import PooledGet, WorkerPool
from cell.config import CellConfig
from trees import board

logger = logging.getLogger(__name__)


@dataclass
class Request:
    """One query: key suffix under cell/<id>/, payload and attachment bytes, timeout."""

    suffix: str
    payload: bytes | None = None
    attachment: bytes | None = None
    timeout: float = 30.0

    @classmethod
    def json(cls, suffix: str, body: Any, timeout: float = 30.0) -> Request:
        """A JSON request."""
        return cls(suffix, encode(body), None, timeout)


@dataclass
class Reply:
    """What came back: raw payload and attachment, and the decoded JSON body if any."""

    payload: bytes
    attachment: bytes | None
    body: dict[str, Any] | None = field(default=None)


class Events(Protocol):
    """Publishes one event on `events` (the controller's `emit`)."""

    def __call__(self, kind: str, **fields: Any) -> None: ...


class Timing(Protocol):
    """Takes the timings of the run's metrics (the controller's run report)."""

    def on_motion(self, duration: float, min_duration: float) -> None: ...

    def on_perception(self, ms: float, worker: str | None = None) -> None: ...


@dataclass
class Context:
    """What every behaviour's setup() receives: the session, the config, the event sink."""

    session: zenoh.Session
    cfg: CellConfig
    events: Events | None = None
    timing: Timing | None = None
    # the perception workers alive (the controller's); None: every request goes to the
    # shared keys and Zenoh picks the worker
    pool: WorkerPool | None = None
    # set when a reply comes: the controller then ticks at once (None: it ticks on its period)
    wake: threading.Event | None = None

    def key(self, suffix: str) -> str:
        """Full key of a suffix."""
        return keys.key(self.cfg.cell.id, suffix)

    def emit(self, kind: str, **fields: Any) -> None:
        """Publish an event (no-op without a publisher)."""
        if self.events is not None:
            self.events(kind, **fields)


def record_failure(
    bb: py_trees.blackboard.Client,
    ctx: Context | None,
    stage: str,
    code: str,
    message: str,
    report: bool = True,
) -> None:
    """The one way a stage fails: the error on the blackboard, an `error` event, a log line.

    `bb` must have write access to `board.ERROR`. `report=False` is for a failure the tree
    expects and handles itself (a calibration view out of reach): it is only written and
    logged at debug level.
    """
    board.ERROR.write(bb, board.StageError(stage, code, message))
    if not report:
        logger.debug("%s: %s: %s", stage, code, message)
        return
    logger.warning("%s failed: %s: %s", stage, code, message)
    if ctx is not None:
        ctx.emit("error", stage=stage, code=code, message=message)


class Failure(Exception):  # noqa: N818 (a stage failure, not a programming error)
    """A stage cannot go on; code and message go to the blackboard's /errors."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class BusAction(py_trees.behaviour.Behaviour):
    """Sends one or more queries in turn without blocking a tick.

    Subclasses implement `first_request()` (sent in `initialise`) and `on_reply()`, which
    returns the next Request to send, or None when the stage is done. Raising Failure in
    either fails the stage and records the error code and message on the blackboard.
    """

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.ctx: Context | None = None
        self.errors = self.attach_blackboard_client(name=f"{name}/errors")
        board.register(self.errors, writes=(board.ERROR,))
        self._pending: PooledGet | None = None
        self._request: Request | None = None
        self.answered_by: str | None = None  # the pool's worker of the last reply
        self._outcome: Status = Status.INVALID  # SUCCESS/FAILURE once decided without a reply

    # -- lifecycle -------------------------------------------------------------------------
    def setup(self, **kwargs: Any) -> None:
        """Receive the bus context; fail loudly without it."""
        ctx = kwargs.get("context")
        if not isinstance(ctx, Context):
            raise KeyError(f"{self.name}: setup() needs context=Context(session, cfg)")
        self.ctx = ctx

    def initialise(self) -> None:
        """Send the first request (none needed: the stage succeeds at once)."""
        self._pending = None
        self._outcome = Status.INVALID
        try:
            req = self.first_request()
        except Failure as exc:
            self._fail(exc)
            return
        if req is None:
            self._outcome = Status.SUCCESS
            self.feedback_message = "nothing to do"
        else:
            self._send(req)

    def update(self) -> Status:
        """Poll for the reply; never blocks."""
        if self._pending is None:
            return self._outcome if self._outcome != Status.INVALID else Status.FAILURE
        try:
            raw = self._pending.poll()
        except BusError as exc:
            return self._fail(Failure(exc.code, exc.message))
        if raw is None:
            return Status.RUNNING
        self.answered_by = self._pending.answered_by
        rep = Reply(raw.payload, raw.attachment)
        rep.body = _json_object(rep.payload)
        if rep.body is not None and rep.body.get("ok") is False:
            err = rep.body.get("error") or {}
            return self._fail(Failure(str(err.get("code", "error")), str(err.get("message", ""))))
        try:
            nxt = self.on_reply(rep)
        except Failure as exc:
            return self._fail(exc)
        if nxt is None:
            self._pending = None
            self._outcome = Status.SUCCESS
            self.feedback_message = "done"
            return Status.SUCCESS
        self._send(nxt)
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        """Forget a request in flight (a late reply is ignored)."""
        if new_status == Status.INVALID and self._pending is not None:
            self._pending.cancel()
            self._pending = None

    # -- for subclasses --------------------------------------------------------------------
    def first_request(self) -> Request | None:
        """The first query of the stage, or None if there is nothing to ask."""
        return None

    def on_reply(self, reply: Reply) -> Request | None:
        """Handle a good reply; return the next request or None when done."""
        return None

    def reports(self, failure: Failure) -> bool:
        """Whether a failure is an error to report (event, warning), or one the tree expects."""
        return True

    # -- helpers ---------------------------------------------------------------------------
    def _send(self, req: Request) -> None:
        assert self.ctx is not None, f"{self.name}: setup() was not called"
        self._request = req
        try:
            self._pending = PooledGet(
                self.ctx.session, self.ctx.cfg.cell.id, req.suffix, req.payload, req.attachment,
                req.timeout, self.ctx.pool, self.ctx.cfg.perception.request_timeout_s,
                on_lost=self._lost, wake=self.ctx.wake)
        except BusError as exc:
            self._fail(Failure(exc.code, exc.message))
            return
        worker = self._pending.worker
        self.feedback_message = f"waiting for {req.suffix}" + (
            f" (worker {worker})" if worker else "")

    def _lost(self, worker: str, why: str, to: str) -> None:
        """A pool's worker lost the request, which went on to worker `to`."""
        service = self._request_key()
        logger.warning("%s: perception worker %s lost %s (%s): sent to worker %s",
                       self.name, worker, service, why, to)
        self.feedback_message = f"waiting for {service} (worker {to})"
        if self.ctx is not None:
            self.ctx.emit("perception.retry", stage=self.name, service=service, worker=worker,
                          reason=why, to=to)

    def _request_key(self) -> str:
        return self._request.suffix if self._request else "?"

    def _fail(self, exc: Failure) -> Status:
        self._pending = None
        self._outcome = Status.FAILURE
        self.feedback_message = f"failed: {exc.code}: {exc.message}"
        record_failure(self.errors, self.ctx, self.name, exc.code, exc.message, self.reports(exc))
        return Status.FAILURE


def _json_object(data: bytes) -> dict[str, Any] | None:
    if not data or data.lstrip()[:1] != b"{":
        return None
    try:
        obj = decode(data)
    except Exception:
        return None
    return obj if isinstance(obj, dict) else None
