"""What the dashboard knows of each cell, filled from Zenoh callbacks, read by the web side.

Samples arrive on Zenoh's threads at the bus's pace (`robot/state` at 20-100 Hz, a
900 KB frame per capture); pages want a view of it a few times a second. So a callback
only stores the newest payload of each key as bytes and bumps a version: nothing is
decoded or encoded on the way in but the rare `events`. What a page asks for is built
from those versions when it asks (`CellWatch.since`), and a frame is encoded to JPEG
once per frame, however many pages show it, and only if one of them does.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import zenoh

from cell.bus import keys

logger = logging.getLogger(__name__)

EVENTS_KEPT = 300  # per cell; a page shows the newest of these
JPEG_QUALITY = 80
JSON_KEYS = (keys.ROBOT_STATE, keys.METRICS, keys.TREE_SNAPSHOT)
SENT_WHOLE = (keys.METRICS, keys.TREE_SNAPSHOT)  # robot/state: only what the page shows
IMAGE_KINDS = {keys.CAMERA_IMAGE: "camera", keys.PERCEPTION_OVERLAY: "overlay"}
ERROR_KINDS = frozenset({"error", "retry", "lost", "stuck"})


@dataclass
class Image:
    """The newest frame of one kind: raw rgb8 pixels (camera) or a PNG (overlay)."""

    version: int
    data: bytes
    header: dict[str, Any]
    _jpeg: bytes | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def jpeg(self) -> bytes:
        """The frame as a JPEG, encoded once (several pages share it)."""
        with self._lock:
            if self._jpeg is None:
                self._jpeg = encode_jpeg(self.data, self.header)
            return self._jpeg


def encode_jpeg(data: bytes, header: dict[str, Any]) -> bytes:
    """A JPEG of an rgb8 frame (`header` gives its size) or of an encoded image (PNG)."""
    if header.get("encoding") == "rgb8":
        h, w = int(header["height"]), int(header["width"])
        rgb = np.frombuffer(data, dtype=np.uint8)
        if rgb.size != h * w * 3:
            raise ValueError(f"a {w}x{h} rgb8 frame has {w * h * 3} bytes, got {rgb.size}")
        bgr = cv2.cvtColor(rgb.reshape(h, w, 3), cv2.COLOR_RGB2BGR)
    else:
        decoded = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if decoded is None:
            raise ValueError("the image does not decode")
        bgr = decoded
    ok, out = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return out.tobytes()


def _json(data: bytes) -> Any:
    try:
        return json.loads(data)
    except (UnicodeDecodeError, ValueError):
        return None


def _robot(state: dict[str, Any]) -> dict[str, Any]:
    """What the page shows of a robot/state: its mode, the gripper to the millimetre."""
    raw = state.get("gripper")
    gripper: dict[str, Any] = raw if isinstance(raw, dict) else {}
    width = gripper.get("width")
    return {"mode": state.get("mode"), "gripper": {
        "width": round(width, 3) if isinstance(width, float | int) else None,
        "holding": bool(gripper.get("holding"))}}


def cycle_of(event: dict[str, Any], n: int) -> dict[str, Any]:
    """One bar of the cycle chart from a `place.done`: the pellet's cycle by stage (sim s)."""
    raw = event.get("breakdown_s")
    stages = {str(k): float(v) for k, v in raw.items()} if isinstance(raw, dict) else {}
    return {"n": n, "sim_time": event.get("sim_time"), "mode": event.get("mode"),
            "breakdown_s": stages, "total_s": round(sum(stages.values()), 3)}


@dataclass
class Cursor:
    """What one page has been sent of one cell: versions, last event, cycles."""

    versions: dict[str, int] = field(default_factory=dict)
    robot: dict[str, Any] | None = None  # the robot's mode and gripper last sent
    event_seq: int = 0
    cycles: int = 0
    alive_version: int = -1


class CellWatch:
    """The newest of everything one cell publishes, and who of it is alive."""

    def __init__(self, cell_id: str) -> None:
        self.cell_id = cell_id
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[int, bytes]] = {}
        self._decoded: dict[str, tuple[int, Any]] = {}
        self.events: deque[tuple[int, dict[str, Any]]] = deque(maxlen=EVENTS_KEPT)
        self.cycles: list[dict[str, Any]] = []
        self.images: dict[str, Image] = {}
        self.alive: dict[str, bool] = {}  # component -> present; gone ones stay, False
        self.alive_version = 0
        self.gone_at: float | None = None  # wall time the last peer went away
        self._seq = 0

    def _bump(self) -> int:
        self._seq += 1
        return self._seq

    @property
    def live(self) -> bool:
        """Some peer of the cell holds its token."""
        return any(self.alive.values())

    def on_sample(self, suffix: str, payload: bytes, attachment: bytes | None) -> None:
        """Store one sample of the cell (`suffix`: its key after `cell/<id>/`)."""
        with self.lock:
            if suffix in JSON_KEYS:
                self.latest[suffix] = (self._bump(), payload)
            elif suffix in IMAGE_KINDS:
                header = _json(attachment) if attachment is not None else None
                header = header if isinstance(header, dict) else {}
                if suffix == keys.PERCEPTION_OVERLAY:
                    header = {**header, "encoding": "png"}
                self.images[IMAGE_KINDS[suffix]] = Image(self._bump(), payload, header)
            elif suffix == keys.EVENTS:
                event = _json(payload)
                if isinstance(event, dict):
                    self.events.append((self._bump(), event))
                    if event.get("kind") == "place.done":
                        self.cycles.append(cycle_of(event, len(self.cycles) + 1))

    def on_token(self, component: str, present: bool) -> None:
        """A peer's liveliness token came or went."""
        with self.lock:
            self.alive[component] = present
            self.alive_version += 1
            self.gone_at = None if self.live else time.time()

    def _value(self, key: str) -> Any:
        version, raw = self.latest[key]
        cached = self._decoded.get(key)
        if cached is None or cached[0] != version:
            cached = (version, _json(raw))
            self._decoded[key] = cached
        return cached[1]

    def since(self, cursor: Cursor, images: bool) -> dict[str, Any]:
        """What changed since `cursor` (moved on): the page's next update; empty if nothing.

        `images` false holds frame news back (the page's frame rate is throttled apart).
        """
        out: dict[str, Any] = {}
        with self.lock:
            if cursor.alive_version != self.alive_version:
                cursor.alive_version = self.alive_version
                out["alive"] = dict(sorted(self.alive.items()))
                out["gone_at"] = self.gone_at
            for key in SENT_WHOLE:
                if key in self.latest and cursor.versions.get(key) != self.latest[key][0]:
                    cursor.versions[key] = self.latest[key][0]
                    out[key] = self._value(key)
            if keys.ROBOT_STATE in self.latest:  # 20-100 Hz; the page shows mode and gripper
                state = self._value(keys.ROBOT_STATE)
                robot = _robot(state) if isinstance(state, dict) else None
                if robot != cursor.robot:
                    cursor.robot = out["robot"] = robot
            if images:
                for kind, image in self.images.items():
                    if cursor.versions.get(kind) != image.version:
                        cursor.versions[kind] = image.version
                        out.setdefault("images", {})[kind] = {
                            "version": image.version, "frame_id": image.header.get("frame_id")}
            new = [e for seq, e in self.events if seq > cursor.event_seq]
            if new:
                cursor.event_seq = self.events[-1][0]
                out["events"] = new
            if len(self.cycles) > cursor.cycles:
                out["cycles"] = self.cycles[cursor.cycles:]
                cursor.cycles = len(self.cycles)
        return out

    def images_pending(self, cursor: Cursor) -> bool:
        """A frame newer than the page has been told of is there."""
        with self.lock:
            return any(cursor.versions.get(k) != i.version for k, i in self.images.items())

    def image(self, kind: str) -> Image | None:
        """The newest frame of a kind (`camera`, `overlay`), if any came."""
        with self.lock:
            return self.images.get(kind)


class Hub:
    """Every cell seen on the bus, filled by the session's subscriber callbacks."""

    def __init__(self, prefix: str = "cell/") -> None:
        self.prefix = prefix
        self.lock = threading.Lock()
        self.cells: dict[str, CellWatch] = {}
        self.listeners: list[Callable[[], None]] = []  # told after every change

    def cell(self, cell_id: str) -> CellWatch:
        """The watch of one cell, made when first seen."""
        with self.lock:
            watch = self.cells.get(cell_id)
            if watch is None:
                watch = self.cells[cell_id] = CellWatch(cell_id)
            return watch

    def _split(self, key: str) -> tuple[str, str] | None:
        if not key.startswith(self.prefix):
            return None
        cell_id, _, suffix = key[len(self.prefix):].partition("/")
        return (cell_id, suffix) if cell_id and suffix else None

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh subscriber callback on `cell/*/**`."""
        where = self._split(str(sample.key_expr))
        if where is None or sample.kind != zenoh.SampleKind.PUT:
            return
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        self.cell(where[0]).on_sample(where[1], sample.payload.to_bytes(), att)
        self._changed()

    def on_token(self, sample: zenoh.Sample) -> None:
        """Zenoh liveliness subscriber callback on `cell/*/alive/**`."""
        where = self._split(str(sample.key_expr))
        if where is None or not where[1].startswith(f"{keys.ALIVE}/"):
            return
        component = where[1][len(keys.ALIVE) + 1:]
        self.cell(where[0]).on_token(component, sample.kind == zenoh.SampleKind.PUT)
        self._changed()

    def _changed(self) -> None:
        for listener in list(self.listeners):
            listener()

    def summary(self) -> list[dict[str, Any]]:
        """Every cell seen: its id and whether any of its peers is alive, by id."""
        with self.lock:
            watches = sorted(self.cells.values(), key=lambda w: w.cell_id)
        return [{"id": w.cell_id, "live": w.live} for w in watches]

    def default_cell(self, preferred: str, current: str | None = None) -> str | None:
        """The cell a page shows unless told: the one it shows, or `preferred`, while alive;
        else the first alive; with none alive, the one it shows (its last state) or none."""
        cells = self.summary()
        seen = {c["id"] for c in cells}
        live = [str(c["id"]) for c in cells if c["live"]]
        for choice in (current, preferred):
            if choice in live:
                return choice
        if live:
            return live[0]
        for choice in (current, preferred):
            if choice in seen:
                return choice
        return None
