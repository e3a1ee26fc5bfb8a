"""The one bus-action base of every stage that talks to a peer: send, poll, hooks."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import py_trees
import zenoh
from py_trees.common import Access, Status

from cell.bus import keys
from cell.bus.codec import decode, encode
from cell.config import CellConfig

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


@dataclass
class Context:
    """What every behaviour's setup() receives: the session and the config."""

    session: zenoh.Session
    cfg: CellConfig
    events: Any = None  # callable(kind, **fields) publishing on `events`
    tracker: Any = None  # trees.tracker.Tracker: pellet tracks across captures

    def key(self, suffix: str) -> str:
        """Full key of a suffix."""
        return keys.key(self.cfg.cell.id, suffix)

    def emit(self, kind: str, **fields: Any) -> None:
        """Publish an event (no-op without a publisher)."""
        if self.events is not None:
            self.events(kind, **fields)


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
        self.errors = self.attach_blackboard_client(name=f"{name}/errors", namespace="errors")
        self.errors.register_key("code", access=Access.WRITE)
        self.errors.register_key("message", access=Access.WRITE)
        self.errors.register_key("stage", access=Access.WRITE)
        self._pending: Any = None
        self._deadline = 0.0
        self._request: Request | None = None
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
            return self._fail(Failure("no_reply", f"nobody answered {self._request_key()}"))
        if reply is None:
            if time.monotonic() > self._deadline:
                return self._fail(Failure("timeout", f"{self._request_key()} timed out"))
            return Status.RUNNING
        if reply.ok is None:
            err = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "?"
            code = "timeout" if "Timeout" in err else "reply_error"
            return self._fail(Failure(code, f"{self._request_key()}: {err}"))
        att = reply.ok.attachment
        rep = Reply(reply.ok.payload.to_bytes(), att.to_bytes() if att is not None else None)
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

    # -- for subclasses --------------------------------------------------------------------
    def first_request(self) -> Request | None:
        """The first query of the stage, or None if there is nothing to ask."""
        return None

    def on_reply(self, reply: Reply) -> Request | None:
        """Handle a good reply; return the next request or None when done."""
        return None

    # -- helpers ---------------------------------------------------------------------------
    def _send(self, req: Request) -> None:
        assert self.ctx is not None, f"{self.name}: setup() was not called"
        self._request = req
        kwargs: dict[str, Any] = {"timeout": req.timeout}
        if req.payload is not None:
            kwargs["payload"] = req.payload
        if req.attachment is not None:
            kwargs["attachment"] = req.attachment
        self._pending = self.ctx.session.get(self.ctx.key(req.suffix), **kwargs)
        self._deadline = time.monotonic() + req.timeout + 1.0
        self.feedback_message = f"waiting for {req.suffix}"

    def _request_key(self) -> str:
        return self._request.suffix if self._request else "?"

    def _fail(self, exc: Failure) -> Status:
        self._pending = None
        self._outcome = Status.FAILURE
        self.errors.code = exc.code
        self.errors.message = exc.message
        self.errors.stage = self.name
        self.feedback_message = f"failed: {exc.code}: {exc.message}"
        logger.warning("%s failed: %s: %s", self.name, exc.code, exc.message)
        if self.ctx is not None:
            self.ctx.emit("error", stage=self.name, code=exc.code, message=exc.message)
        return Status.FAILURE


def _json_object(data: bytes) -> dict[str, Any] | None:
    if not data or data.lstrip()[:1] != b"{":
        return None
    try:
        obj = decode(data)
    except Exception:
        return None
    return obj if isinstance(obj, dict) else None
