"""Bus message validation and codecs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cell.bus.codec import BusError, decode, encode
from cell.bus.messages import GripperRequest, MoveRequest, ResetRequest, json_schemas, parse

ROOT = Path(__file__).resolve().parents[2]


def test_move_request_accepts_joint_and_pose_targets() -> None:
    assert parse(MoveRequest, b'{"joints": [0,0,0,-1,0,1,0]}').speed == 1.0
    req = parse(MoveRequest, b'{"pose": [0,0,0.2,1,0,0,0], "linear": true, "speed": 0.3}')
    assert req.linear and req.speed == 0.3


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b"", "malformed"),
        (b"\xff\xfe", "malformed"),
        (b'"text"', "malformed"),
        (b'{"joints": [0,0,0,0,0,0,Infinity]}', "malformed"),
        (b'{"joints": [0,0,0,0,0,0,0], "extra": 1}', "unknown_field"),
        (b'{"joints": [0,0,0,0,0,0,0], "speed": -1}', "invalid"),
        (b'{"pose": [0,0,0,0,0,0,0]}', "invalid"),
        # strict: numbers as strings, booleans as numbers are refused, not converted
        (b'{"joints": ["0","0","0","-1","0","1","0"]}', "invalid"),
        (b'{"joints": [0,0,0,-1,0,1,0], "speed": true}', "invalid"),
        (b'{"joints": [0,0,0,-1,0,1,0], "linear": 1}', "invalid"),
        (b"[" * 100_000 + b"]" * 100_000, "malformed"),  # nested too deep for the parser
        (b'{"joints": [0,0,0,-1,0,1,0], "pad": "' + b"x" * 1_100_000 + b'"}', "too_large"),
    ],
)
def test_bad_move_requests(payload: bytes, code: str) -> None:
    with pytest.raises(BusError) as info:
        parse(MoveRequest, payload)
    assert info.value.code == code


def test_numbers_as_strings_are_refused_in_every_request() -> None:
    for model, body in ((GripperRequest, b'{"command": "close", "force": "30"}'),
                        (ResetRequest, b'{"seed": "1"}')):
        with pytest.raises(BusError) as info:
            parse(model, body)
        assert info.value.code == "invalid"
    assert parse(GripperRequest, b'{"command": "close", "force": 30}').force == 30.0


def test_gripper_missing_command() -> None:
    with pytest.raises(BusError) as info:
        parse(GripperRequest, b'{"force": 3}')
    assert info.value.code == "missing_field" and "command" in info.value.message


def test_codec_round_trip_numpy() -> None:
    import numpy as np

    obj = {"a": np.arange(3.0), "b": np.float32(1.5)}
    assert decode(encode(obj)) == {"a": [0.0, 1.0, 2.0], "b": 1.5}
    with pytest.raises(ValueError):
        encode({"x": float("nan")})


def test_published_schemas_are_current() -> None:
    on_disk = json.loads((ROOT / "docs" / "bus-schemas.json").read_text())
    assert on_disk == json.loads(json.dumps(json_schemas())), "run: python -m cell.bus.messages"
