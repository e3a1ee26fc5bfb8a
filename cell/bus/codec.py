"""JSON codecs and structured error replies of the bus."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

JSON = "application/json"
MAX_JSON_BYTES = 1_000_000  # a JSON request or attachment larger than this is refused


class BusError(Exception):
    """A request that cannot be honoured: answered `{"ok": false, "error": {...}}`."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def reply(self) -> dict[str, Any]:
        """The error reply payload."""
        return error_reply(self.code, self.message)


def error_reply(code: str, message: str) -> dict[str, Any]:
    """`{"ok": false, "error": {"code", "message"}}`."""
    return {"ok": False, "error": {"code": code, "message": message}}


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def encode(obj: Any) -> bytes:
    """Encode to compact UTF-8 JSON (numpy arrays become lists)."""
    return json.dumps(obj, default=_default, separators=(",", ":"), allow_nan=False).encode()


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def decode(data: bytes | bytearray | None) -> Any:
    """Decode JSON bytes; NaN/Infinity and non-JSON raise BusError('malformed')."""
    if not data:
        raise BusError("malformed", "empty payload; expected a JSON object")
    if len(data) > MAX_JSON_BYTES:
        raise BusError("too_large", f"JSON of {len(data)} bytes; at most {MAX_JSON_BYTES}")
    try:
        return json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise BusError("malformed", f"payload is not valid JSON: {exc}") from exc
    except RecursionError as exc:
        raise BusError("malformed", "payload JSON is nested too deep") from exc


def decode_object(data: bytes | bytearray | None) -> dict[str, Any]:
    """Decode a JSON object payload."""
    obj = decode(data)
    if not isinstance(obj, dict):
        raise BusError("malformed", f"expected a JSON object, got {type(obj).__name__}")
    return obj
