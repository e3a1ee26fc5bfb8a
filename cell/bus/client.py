"""Blocking request helpers over Zenoh queries, for tools, tests and benchmarks."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import zenoh

from cell.bus.codec import BusError, decode, encode


@dataclass
class RawReply:
    """One reply: payload bytes and the attachment (bytes or None)."""

    payload: bytes
    attachment: bytes | None


def request(
    session: zenoh.Session,
    key: str,
    payload: bytes | None = None,
    attachment: bytes | None = None,
    timeout: float = 10.0,
) -> RawReply:
    """Send one query and return its first reply; BusError('timeout'|'no_reply') otherwise."""
    kwargs: dict[str, Any] = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    if attachment is not None:
        kwargs["attachment"] = attachment
    for reply in session.get(key, **kwargs):
        return unpack(reply, key)
    raise BusError("no_reply", f"{key}: nobody answered (is the peer up?)")


def unpack(reply: zenoh.Reply, key: str) -> RawReply:
    """A reply's payload and attachment; BusError('timeout'|'reply_error') for an error reply.

    Zenoh answers a query that timed out with an error reply whose payload says
    "Timeout" (not an exception): that is the only way to tell it from a peer's error.
    """
    if reply.ok is not None:
        att = reply.ok.attachment
        return RawReply(reply.ok.payload.to_bytes(), att.to_bytes() if att is not None else None)
    err = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "?"
    raise BusError("timeout" if "Timeout" in err else "reply_error", f"{key}: {err}")


def request_json(
    session: zenoh.Session, key: str, obj: Any = None, timeout: float = 10.0
) -> dict[str, Any]:
    """Send a JSON query and decode the JSON reply object."""
    payload = encode(obj) if obj is not None else None
    reply = decode(request(session, key, payload, timeout=timeout).payload)
    if not isinstance(reply, dict):
        raise BusError("malformed", f"{key}: reply is not a JSON object")
    return reply


def wait_alive(session: zenoh.Session, key: str, timeout: float) -> bool:
    """Wait until a liveliness token matching `key` exists; False on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(key, timeout=1.0):
            if reply.ok is not None:
                return True
        time.sleep(0.1)
    return False
