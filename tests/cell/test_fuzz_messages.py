"""Property tests of the bus parsers: any bytes give a message or a structured error, never a crash.

Hypothesis draws random bytes, random JSON (deep, wide, NaN and Inf included), and valid
messages with one field replaced by anything; each parser either returns a message whose
numbers are all finite and which survives its own round trip, or raises `BusError` with
a documented code and a message.
"""

from __future__ import annotations

import json
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.bus.codec import BusError, encode
from cell.bus.messages import (
    EstopMessage,
    FrameHeader,
    GripperRequest,
    Message,
    MoveRequest,
    ResetRequest,
    RobotState,
    parse,
)
from tests.fuzz import all_finite, json_values

CODES = {"malformed", "unknown_field", "missing_field", "invalid", "too_large"}
HOME = [0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0]
VALID: dict[type[Message], dict[str, Any]] = {
    MoveRequest: {"pose": [0.0, 0.0, 0.25, 1.0, 0.0, 0.0, 0.0], "linear": True, "speed": 0.5,
                  "then": [{"joints": HOME}]},
    GripperRequest: {"command": "open", "width": 0.03, "force": 20.0},
    ResetRequest: {"seed": 3, "pellets": 5},
    EstopMessage: {"engaged": True, "reason": "test"},
    FrameHeader: {"frame_id": 1, "stamp": 0.5, "width": 640, "height": 480, "encoding": "rgb8",
                  "T_world_flange": [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0.3, 0, 0, 0, 1]},
    RobotState: {"stamp": 1.0, "q": HOME, "qd": [0.0] * 7,
                 "tcp": [0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0],
                 "gripper": {"width": 0.02, "holding": False}, "mode": "idle"},
}
MODELS = list(VALID)

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def check(model: type[Message], data: bytes) -> None:
    """A parse gives a finite message that round-trips, or a documented BusError."""
    try:
        msg = parse(model, data)
    except BusError as exc:
        assert exc.code in CODES, (exc.code, exc.message)
        assert exc.message
        return
    dumped = msg.model_dump(mode="json")
    assert all_finite(dumped), dumped
    assert parse(model, encode(dumped)) == msg


@FAST
@given(st.binary(max_size=4096))
def test_random_bytes(data: bytes) -> None:
    for model in MODELS:
        check(model, data)


@FAST
@given(json_values)
def test_random_json(value: Any) -> None:
    data = json.dumps(value).encode()  # NaN and Infinity as their bare tokens
    for model in MODELS:
        check(model, data)


@FAST
@given(st.sampled_from(MODELS), st.data())
def test_a_valid_message_with_one_field_replaced(model: type[Message], data: st.DataObject
                                                 ) -> None:
    body = dict(VALID[model])
    key = data.draw(st.sampled_from([*body, "unknown"]))
    body[key] = data.draw(json_values)
    check(model, json.dumps(body).encode())


@FAST
@given(st.sampled_from(MODELS), st.integers(0, 400), st.data())
def test_a_valid_message_truncated(model: type[Message], cut: int, data: st.DataObject) -> None:
    raw = json.dumps(VALID[model]).encode()
    check(model, raw[: min(cut, len(raw) - 1)])
    # or one byte flipped anywhere
    at = data.draw(st.integers(0, len(raw) - 1))
    check(model, raw[:at] + bytes([raw[at] ^ data.draw(st.integers(1, 255))]) + raw[at + 1:])


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(MODELS), st.integers(1, 200_000))
def test_deep_and_huge_json(model: type[Message], depth: int) -> None:
    check(model, b"[" * depth + b"]" * depth)
    check(model, b'{"a":' * min(depth, 50_000) + b"1" + b"}" * min(depth, 50_000))
    check(model, b'{"pad": "' + b"x" * (1_000_000 + depth) + b'"}')


def test_the_valid_messages_are_valid() -> None:
    for model, body in VALID.items():
        parse(model, encode(body))
