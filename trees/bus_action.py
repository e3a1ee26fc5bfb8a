"""The one bus-action base of every stage that talks to a peer: send, poll, hooks."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import py_trees
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.client import unpack
from cell.bus.codec import BusError, decode, encode
from cell.bus.pool import WorkerPool, worker_key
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
        self._pending: Any = None
        self._deadline = 0.0
        self._request: Request | None = None
        self._worker: str | None = None  # the pool's worker the request went to
        self.answered_by: str | None = None  # the pool's worker of the last reply
        self._tried: list[str] = []  # workers the request was sent to, in turn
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
            reply = self._pending.try_recv()
        except zenoh.ZError:
            if self._reroute("nobody answered"):
                return Status.RUNNING
            return self._fail(Failure("no_reply", f"nobody answered {self._request_key()}"))
        if reply is None:
            gone = self._worker is not None and self.ctx is not None and \
                self.ctx.pool is not None and not self.ctx.pool.is_alive(self._worker)
            if (gone or time.monotonic() > self._deadline) and \
                    self._reroute("its token went" if gone else "it timed out"):
                return Status.RUNNING
            if time.monotonic() > self._deadline:
                return self._fail(Failure("timeout", f"{self._request_key()} timed out"))
            return Status.RUNNING
        try:
            raw = unpack(reply, self._request_key())
        except BusError as exc:
            if exc.code == "timeout" and self._reroute("it timed out"):
                return Status.RUNNING
            return self._fail(Failure(exc.code, exc.message))
        if self._worker is not None and self.ctx is not None and self.ctx.pool is not None:
            self.ctx.pool.done(self._worker, answered=True)
        self.answered_by, self._worker = self._worker, None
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
        if new_status == Status.INVALID:
            self._pending = None
            if self._worker is not None and self.ctx is not None and self.ctx.pool is not None:
                self.ctx.pool.done(self._worker, answered=True)  # not its fault
                self._worker = None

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
        self._tried = []
        self._dispatch(req)

    def _dispatch(self, req: Request) -> bool:
        """Send `req`: to the pool's next worker (not yet tried) for perception, if any.

        False when the pool has workers but every one of them was tried.
        """
        assert self.ctx is not None
        key, timeout, pool = self.ctx.key(req.suffix), req.timeout, self.ctx.pool
        self._worker = None
        if pool is not None and req.suffix.startswith("perception/") and pool.alive():
            worker = pool.choose(exclude=self._tried)
            if worker is None:
                return False
            self._worker = worker
            self._tried.append(worker)
            key = worker_key(self.ctx.cfg.cell.id, worker, req.suffix)
            if len(pool.alive()) > 1:  # another worker could answer: do not wait as long
                timeout = min(timeout, self.ctx.cfg.perception.request_timeout_s)
        kwargs: dict[str, Any] = {"timeout": timeout}
        if req.payload is not None:
            kwargs["payload"] = req.payload
        if req.attachment is not None:
            kwargs["attachment"] = req.attachment
        self._pending = self.ctx.session.get(key, **kwargs)
        self._deadline = time.monotonic() + timeout + 1.0
        self.feedback_message = f"waiting for {req.suffix}" + (
            f" (worker {self._worker})" if self._worker else "")
        return True

    def _reroute(self, why: str) -> bool:
        """The pool's worker lost the request: send it to another; False if none is left."""
        lost, pool = self._worker, self.ctx.pool if self.ctx is not None else None
        if lost is None or pool is None or self._request is None:
            return False
        pool.done(lost, answered=False)
        if not self._dispatch(self._request):
            return False
        logger.warning("%s: perception worker %s lost %s (%s): sent to worker %s",
                       self.name, lost, self._request.suffix, why, self._worker)
        assert self.ctx is not None
        self.ctx.emit("perception.retry", stage=self.name, service=self._request.suffix,
                      worker=lost, reason=why, to=self._worker)
        return True

    def _request_key(self) -> str:
        return self._request.suffix if self._request else "?"

    def _fail(self, exc: Failure) -> Status:
        self._pending = None
        if self._worker is not None and self.ctx is not None and self.ctx.pool is not None:
            self.ctx.pool.done(self._worker, answered=True)  # it answered, with an error
            self._worker = None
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
