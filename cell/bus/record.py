"""A cell's bus in an MCAP file, laid out so that Foxglove Studio and a replay both read it.

The file has two readers with different needs. Foxglove Studio decodes a channel by
its message encoding and schema: a JSON sample must be stored as the JSON itself,
under its JSON Schema, and a camera frame as `foxglove.RawImage` (or a PNG as
`foxglove.CompressedImage`), never as raw pixels. A replay must give back each sample
bit for bit: its key, Zenoh encoding, kind, payload and attachment. So each sample is
stored in the form Foxglove reads (a frame's pixels in base64 inside the RawImage
JSON, which decodes back to the same bytes), and what that form has no room for lives
beside it: the Zenoh encoding and kind in the channel's metadata (one channel per key,
encoding and kind), the attachment as a message of its own on the sibling topic
`<key>#attachment` (`#` never occurs in a Zenoh key) with the same sequence number,
written right after its sample. Liveliness tokens are samples too, on their token's
key: `{"alive": true}` when it appears, `false` when it goes.

Log time is when the recorder received a sample; publish time is the sample's Zenoh
timestamp when the publisher set one, else the log time. Messages are read back in
file order, which is the order the recorder received them.
"""

from __future__ import annotations

import base64
import binascii
import json
import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

import zenoh
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from cell.bus import keys
from cell.bus.codec import JSON
from cell.bus.messages import EstopMessage, FrameHeader, RobotState

logger = logging.getLogger(__name__)

Kind = Literal["put", "delete"]
ATTACHMENT_SUFFIX = "#attachment"
METADATA_NAME = "monopick"
PROFILE = ""  # no ROS profile: plain JSON channels
PNG = "image/png"

# what a channel's messages hold (channel metadata "monopick.form")
FORM_JSON = "json"  # the payload as is (a JSON document)
FORM_RAW_IMAGE = "foxglove.RawImage"  # rgb8 pixels, base64 in the RawImage JSON
FORM_COMPRESSED = "foxglove.CompressedImage"  # a PNG, base64 in the CompressedImage JSON
FORM_BYTES = "bytes"  # anything else, as is (its channel's encoding is the Zenoh one)
FORM_TOKEN = "liveliness"  # {"alive": bool}

# the pydantic models of the bus contract, by key under cell/<id>/ (their JSON Schemas)
PAYLOAD_MODELS: dict[str, type[BaseModel]] = {
    keys.ROBOT_STATE: RobotState,
    keys.ROBOT_ESTOP: EstopMessage,
    keys.ROBOT_ESTOP_RELEASE: EstopMessage,
}
ATTACHMENT_MODELS: dict[str, type[BaseModel]] = {keys.CAMERA_IMAGE: FrameHeader}

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0},
    "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
# the JSON Schemas Foxglove documents for its image messages (jsonschema encoding)
RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.RawImage", "description": "A raw image", "type": "object",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0}, "height": {"type": "integer", "minimum": 0},
        "encoding": {"type": "string"}, "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"}}}
COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"}}}
# keys of the contract with no pydantic model: what docs/bus.md promises of them
CONTRACT_SCHEMAS: dict[str, dict[str, Any]] = {
    keys.EVENTS: {"title": "monopick.Event", "type": "object", "required": ["stamp", "kind"],
                  "properties": {"stamp": {"type": "number"}, "sim_time": {"type": "number"},
                                 "kind": {"type": "string"}}},
    keys.METRICS: {"title": "monopick.Metrics", "type": "object", "required": ["stamp"],
                   "properties": {"stamp": {"type": "number"}, "placed": {"type": "integer"},
                                  "present": {"type": "integer"}}},
    keys.TREE_SNAPSHOT: {"title": "monopick.TreeSnapshot", "type": "object",
                         "required": ["tick", "status", "tree", "text"],
                         "properties": {"tick": {"type": "integer"},
                                        "status": {"type": "string"},
                                        "halted": {"type": "boolean"},
                                        "tree": {"type": "object"}, "text": {"type": "string"}}},
}
TOKEN_SCHEMA: dict[str, Any] = {"title": "monopick.Liveliness", "type": "object",
                                "required": ["alive"],
                                "properties": {"alive": {"type": "boolean"}}}
CAMERA_FRAME = "camera"  # the RawImage frame_id: the wrist camera's optical frame


class RecordingError(Exception):
    """A file that is not a readable MCAP recording: the message names the file."""


@dataclass(frozen=True)
class Recorded:
    """One bus sample as recorded, and as a replay puts it back."""

    key: str
    payload: bytes
    encoding: str = JSON  # the Zenoh encoding, e.g. application/json, zenoh/bytes
    attachment: bytes | None = None
    kind: Kind = "put"  # a token: put when it appears, delete when it goes
    token: bool = False  # a liveliness token, not a publication
    log_time: int = 0  # ns since the epoch: when the recorder received it
    publish_time: int = 0  # ns: the sample's Zenoh timestamp (else the log time)

    def suffix(self) -> str:
        """The key under `cell/<id>/` (the whole key if it is not under one)."""
        parts = self.key.split("/", 2)
        return parts[2] if len(parts) == 3 and parts[0] == "cell" else self.key

    def json(self) -> Any:
        """The payload decoded as JSON (ValueError if it is not)."""
        return json.loads(self.payload)


def from_sample(sample: zenoh.Sample, log_time: int, token: bool = False) -> Recorded:
    """A received Zenoh sample (or liveliness sample, `token`) as a recorded one."""
    stamp = sample.timestamp
    attachment = sample.attachment
    return Recorded(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        encoding=str(sample.encoding),
        attachment=attachment.to_bytes() if attachment is not None else None,
        kind="delete" if sample.kind == zenoh.SampleKind.DELETE else "put",
        token=token,
        log_time=log_time,
        publish_time=stamp.get_time_as_ntp64().as_nanos() if stamp is not None else log_time,
    )


def _schema_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()


def _image_header(rec: Recorded) -> dict[str, Any] | None:
    """The FrameHeader of a camera frame whose pixels match it, else None."""
    if rec.suffix() != keys.CAMERA_IMAGE or rec.attachment is None:
        return None
    try:
        header = FrameHeader.model_validate_json(rec.attachment)
    except ValueError:
        return None
    if len(rec.payload) != header.width * header.height * 3:
        return None
    return header.model_dump(mode="json")


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _is_json(data: bytes) -> bool:
    try:
        json.loads(data)
    except (UnicodeDecodeError, ValueError):
        return False
    return True


class RecordingWriter:
    """Writes recorded samples to an MCAP file (one thread at a time)."""

    def __init__(self, out: Path | str | IO[bytes], metadata: dict[str, str] | None = None,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        self._file: IO[bytes] | None = None
        if isinstance(out, str | Path):
            self._file = Path(out).open("wb")  # noqa: SIM115 (closed by close())
            stream: IO[bytes] = self._file
        else:
            stream = out
        self._writer = Writer(stream, compression=compression)
        self._writer.start(profile=PROFILE, library="monopick")
        self._writer.add_metadata(METADATA_NAME, dict(metadata or {}))
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, str, str], int] = {}
        self._sequence = 0
        self.count = 0

    def _schema(self, name: str, schema: dict[str, Any]) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=_schema_bytes(schema))
        return self._schemas[name]

    def _channel(self, topic: str, form: str, rec: Recorded) -> int:
        # a token's appearing and going share its channel (the message says which)
        ident = (topic, form, rec.encoding, "token" if rec.token else rec.kind)
        if ident in self._channels:
            return self._channels[ident]
        suffix = rec.suffix()
        encoding, schema_id = "json", 0
        if form == FORM_RAW_IMAGE:
            schema_id = self._schema(FORM_RAW_IMAGE, RAW_IMAGE_SCHEMA)
        elif form == FORM_COMPRESSED:
            schema_id = self._schema(FORM_COMPRESSED, COMPRESSED_IMAGE_SCHEMA)
        elif form == FORM_TOKEN:
            schema_id = self._schema("monopick.Liveliness", TOKEN_SCHEMA)
        elif form == FORM_JSON:
            models = ATTACHMENT_MODELS if topic.endswith(ATTACHMENT_SUFFIX) else PAYLOAD_MODELS
            if (model := models.get(suffix)) is not None:
                schema_id = self._schema(model.__name__, model.model_json_schema())
            elif (schema := CONTRACT_SCHEMAS.get(suffix)) is not None:
                schema_id = self._schema(schema["title"], schema)
            else:  # a JSON sample of a key the contract does not describe: any JSON
                schema_id = self._schema(f"json:{suffix}", {"title": suffix})
        else:
            encoding = rec.encoding  # not JSON: stored as is, under its Zenoh encoding
        metadata = {"monopick.form": form, "zenoh.encoding": rec.encoding,
                    "zenoh.kind": rec.kind, "zenoh.token": str(rec.token).lower()}
        channel = self._writer.register_channel(topic=topic, message_encoding=encoding,
                                                schema_id=schema_id, metadata=metadata)
        self._channels[ident] = channel
        return channel

    def write(self, rec: Recorded) -> None:
        """Append one sample (and its attachment)."""
        self._sequence += 1
        if rec.token:
            form, data = FORM_TOKEN, json.dumps({"alive": rec.kind == "put"}).encode()
        elif (header := _image_header(rec)) is not None:
            form = FORM_RAW_IMAGE
            data = json.dumps({
                "timestamp": _stamp(int(header["stamp"] * 1e9)), "frame_id": CAMERA_FRAME,
                "width": header["width"], "height": header["height"], "encoding": "rgb8",
                "step": header["width"] * 3,
                "data": base64.b64encode(rec.payload).decode()}).encode()
        elif rec.encoding == PNG:
            form = FORM_COMPRESSED
            data = json.dumps({"timestamp": _stamp(rec.publish_time), "frame_id": CAMERA_FRAME,
                               "format": "png",
                               "data": base64.b64encode(rec.payload).decode()}).encode()
        elif rec.payload and _is_json(rec.payload):
            form, data = FORM_JSON, rec.payload
        else:
            form, data = FORM_BYTES, rec.payload
        self._writer.add_message(self._channel(rec.key, form, rec), log_time=rec.log_time,
                                 data=data, publish_time=rec.publish_time,
                                 sequence=self._sequence)
        if rec.attachment is not None:
            as_json = _is_json(rec.attachment)
            att = Recorded(rec.key, rec.attachment, encoding=JSON if as_json else "zenoh/bytes")
            channel = self._channel(rec.key + ATTACHMENT_SUFFIX,
                                    FORM_JSON if as_json else FORM_BYTES, att)
            self._writer.add_message(channel, log_time=rec.log_time, data=rec.attachment,
                                     publish_time=rec.publish_time, sequence=self._sequence)
        self.count += 1

    def close(self) -> None:
        """Write the summary and close the file (the file is only valid after this)."""
        self._writer.finish()
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _payload(channel: Channel, message: Message) -> bytes:
    """The sample's own bytes back from the form its channel stores."""
    form = channel.metadata.get("monopick.form", FORM_BYTES)
    if form in (FORM_RAW_IMAGE, FORM_COMPRESSED):
        return base64.b64decode(json.loads(message.data)["data"], validate=True)
    if form == FORM_TOKEN:
        return b""
    return bytes(message.data)


def _sample(channel: Channel, message: Message, attachment: bytes | None) -> Recorded:
    meta = channel.metadata
    kind: Kind = "delete" if meta.get("zenoh.kind") == "delete" else "put"
    token = meta.get("monopick.form") == FORM_TOKEN
    if token:
        kind = "put" if json.loads(message.data).get("alive") else "delete"
    return Recorded(key=channel.topic, payload=_payload(channel, message),
                    encoding=meta.get("zenoh.encoding", "zenoh/bytes"), attachment=attachment,
                    kind=kind, token=token, log_time=message.log_time,
                    publish_time=message.publish_time)


def read_metadata(path: Path | str) -> dict[str, str]:
    """The recorder's metadata (cell id, config facts) of a recording."""
    with _open(path) as f:
        try:
            for meta in make_reader(f).iter_metadata():
                if meta.name == METADATA_NAME:
                    return dict(meta.metadata)
        except (McapError, struct.error, EOFError, ValueError) as exc:
            raise RecordingError(_why(path, exc)) from exc
    return {}


def _open(path: Path | str) -> IO[bytes]:
    try:
        return Path(path).open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: {exc.strerror or exc}") from exc


def _why(path: Path | str, exc: BaseException) -> str:
    reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return f"{path}: not a complete MCAP recording ({reason})"


def read_recording(path: Path | str) -> Iterator[Recorded]:
    """The samples of a recording in the order they were received.

    A file that is not MCAP, truncated (no summary: the recorder never finished it) or
    corrupted (a chunk's CRC) raises RecordingError naming the file, before any sample
    for the first two.
    """
    with _open(path) as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            if reader.get_summary() is None:
                raise RecordingError(f"{path}: not a complete MCAP recording (no summary)")
            pending: tuple[Channel, Message] | None = None
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic.endswith(ATTACHMENT_SUFFIX):
                    if pending is not None and pending[1].sequence == message.sequence and \
                            channel.topic == pending[0].topic + ATTACHMENT_SUFFIX:
                        yield _sample(*pending, attachment=bytes(message.data))
                        pending = None
                    continue
                if pending is not None:
                    yield _sample(*pending, attachment=None)
                pending = (channel, message)
            if pending is not None:
                yield _sample(*pending, attachment=None)
        except RecordingError:
            raise
        except (McapError, struct.error, EOFError, ValueError, KeyError, binascii.Error,
                zstandard.ZstdError) as exc:
            raise RecordingError(_why(path, exc)) from exc
