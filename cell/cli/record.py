"""`cell record`, `cell replay` and `cell report`: a cell's bus to an MCAP file and back.

A replay shows a past run to the tools that watch a live one (`cell monitor`, the
dashboard, any Zenoh subscriber), so it puts back only what a cell publishes for them to
watch: state, frames, overlays, tree snapshots, events, metrics, and the peers'
liveliness tokens. Requests are never recorded (a subscriber does not see them), and
the publications that command the cell (`robot/estop` and its release) are recorded
but never replayed: a replay must not stop, release or move anything. It also refuses
to play under a cell id that a live peer holds on the bus (`--as ID` plays it under
another id).
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import zenoh

from cell.bus import keys
from cell.bus.record import (
    Recorded,
    RecordingError,
    RecordingWriter,
    from_sample,
    read_metadata,
    read_recording,
)
from cell.bus.session import open_session
from cell.config import CellConfig

logger = logging.getLogger(__name__)

EXIT_BAD_INPUT = 2
# what a replay republishes (keys under cell/<id>/), besides the liveliness tokens
REPLAYED = frozenset({keys.ROBOT_STATE, keys.CAMERA_IMAGE, keys.PERCEPTION_OVERLAY,
                      keys.TREE_SNAPSHOT, keys.EVENTS, keys.METRICS})


class Recorder:
    """Records every sample and liveliness token under `cell/<id>/` of a session.

    Zenoh's callbacks only queue the samples; one thread writes them, so a slow disk
    never holds up the session. The file is complete once `close()` returns.
    """

    def __init__(self, session: zenoh.Session, cfg: CellConfig, out: Path,
                 source: str = "cell record") -> None:
        metadata = {"cell_id": cfg.cell.id,
                    "placement": cfg.placement.custom or cfg.placement.mode,
                    "contract": str(keys.CONTRACT_VERSION), "source": source,
                    "started": datetime.now(UTC).isoformat(timespec="seconds")}
        self.out = out
        self._writer = RecordingWriter(out, metadata)
        self._queue: queue.SimpleQueue[Recorded | None] = queue.SimpleQueue()
        self._failure: OSError | None = None
        self._written = threading.Condition()
        self._thread = threading.Thread(target=self._drain, name="recorder", daemon=True)
        self._thread.start()
        self._sub = session.declare_subscriber(keys.key(cfg.cell.id, "**"), self._on_sample)
        self._tokens = session.liveliness().declare_subscriber(
            keys.key(cfg.cell.id, f"{keys.ALIVE}/**"), self._on_token, history=True)
        logger.info("recording cell/%s/** to %s", cfg.cell.id, out)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._queue.put(from_sample(sample, time.time_ns()))

    def _on_token(self, sample: zenoh.Sample) -> None:
        self._queue.put(from_sample(sample, time.time_ns(), token=True))

    def _drain(self) -> None:
        while (rec := self._queue.get()) is not None:
            if self._failure is not None:
                continue
            try:
                self._writer.write(rec)
            except OSError as exc:  # keep draining, so the session is never held up
                self._failure = exc
                logger.error("recording to %s failed: %s", self.out, exc)
            with self._written:
                self._written.notify_all()

    @property
    def count(self) -> int:
        """Samples written so far."""
        return self._writer.count

    def wait_count(self, count: int, timeout: float) -> bool:
        """Wait until `count` samples are written; False on timeout."""
        with self._written:
            return self._written.wait_for(lambda: self._writer.count >= count, timeout)

    def close(self) -> None:
        """Stop listening, write what is queued and finish the file."""
        self._sub.undeclare()
        self._tokens.undeclare()
        self._queue.put(None)
        self._thread.join()
        self._writer.close()
        if self._failure is not None:
            raise self._failure
        logger.info("recorded %d samples to %s", self.count, self.out)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def record_main(cfg: CellConfig, stop: threading.Event, out: str, duration: float = 0.0) -> int:
    """`cell record`: record the cell's bus until stopped (or for `duration` s)."""
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    path = Path(out)
    with open_session(cfg.bus, listen=False, role="monitor") as session:
        try:
            recorder = Recorder(session, cfg, path)
        except OSError as exc:
            print(f"cell: {path}: {exc.strerror or exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        with recorder:
            while not stop.is_set() and time.monotonic() < deadline:
                stop.wait(min(0.5, max(0.0, deadline - time.monotonic())))
    print(f"recorded {recorder.count} samples to {path}")
    return 0


@dataclass
class Replayed:
    """What a replay put back on the bus, and what it held back."""

    published: int = 0
    tokens: int = 0
    held_back: dict[str, int] = field(default_factory=dict)  # key -> samples not replayed


def retarget(key: str, cell_id: str | None) -> str:
    """`cell/<any>/rest` as `cell/<cell_id>/rest` (unchanged without `cell_id`)."""
    parts = key.split("/", 2)
    if cell_id is None or len(parts) < 3 or parts[0] != "cell":
        return key
    return keys.key(cell_id, parts[2])


def replay(session: zenoh.Session, samples: Iterable[Recorded], stop: threading.Event,
           speed: float = 1.0, cell_id: str | None = None) -> Replayed:
    """Put the samples back on the bus with their recorded spacing divided by `speed`.

    Only what a cell publishes to be watched (REPLAYED) and the liveliness tokens; the
    tokens a replay declared go when it ends.
    """
    done = Replayed()
    tokens: dict[str, zenoh.LivelinessToken] = {}
    first: int | None = None
    start = time.monotonic()
    try:
        for rec in samples:
            if not rec.token and (rec.suffix() not in REPLAYED or rec.kind != "put"):
                done.held_back[rec.key] = done.held_back.get(rec.key, 0) + 1
                continue
            if first is None:
                first, start = rec.log_time, time.monotonic()
            due = start + (rec.log_time - first) / 1e9 / speed
            if stop.wait(max(0.0, due - time.monotonic())):
                break
            key = retarget(rec.key, cell_id)
            if rec.token:
                if rec.kind == "put" and key not in tokens:
                    tokens[key] = session.liveliness().declare_token(key)
                    done.tokens += 1
                elif rec.kind == "delete" and key in tokens:
                    tokens.pop(key).undeclare()
                continue
            session.put(key, rec.payload, encoding=rec.encoding, attachment=rec.attachment)
            done.published += 1
    finally:
        for token in tokens.values():
            token.undeclare()
    return done


def live_peers(session: zenoh.Session, cell_id: str) -> list[str]:
    """The liveliness tokens peers hold under `cell/<cell_id>/alive/` right now."""
    prefix = keys.key(cell_id, f"{keys.ALIVE}/")
    return sorted(str(r.ok.key_expr)[len(prefix):]
                  for r in session.liveliness().get(prefix + "**", timeout=1.0)
                  if r.ok is not None)


def replay_main(cfg: CellConfig, stop: threading.Event, path: str, speed: float = 1.0,
                as_id: str | None = None) -> int:
    """`cell replay`: republish a recording onto the bus (the first peer unless --connect)."""
    if speed <= 0:
        print(f"cell: --speed {speed}: give a speed above 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        recorded_id = read_metadata(path).get("cell_id")
        samples = read_recording(path)
        first = next(samples, None)  # a file that is no complete recording fails here
    except RecordingError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if first is None:
        print(f"{path}: no samples")
        return 0
    target = as_id or recorded_id
    with open_session(cfg.bus, listen=not cfg.bus.connect, role="monitor") as session:
        if target is not None and (peers := live_peers(session, target)):
            print(f"cell: cell {target!r} is live on this bus ({', '.join(peers)}): a replay "
                  "must not mix with it; play it under another id with --as NAME",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            done = replay(session, _chain(first, samples), stop, speed, as_id)
        except RecordingError as exc:
            print(f"cell: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    held = ", ".join(f"{k} ({n})" for k, n in sorted(done.held_back.items()))
    print(f"replayed {done.published} samples and {done.tokens} peers' tokens from {path}"
          + (f"; not replayed (commands): {held}" if held else ""))
    return 0


def _chain(first: Recorded, rest: Iterable[Recorded]) -> Iterable[Recorded]:
    yield first
    yield from rest


def report_main(cfg: CellConfig, path: str, out: str | None = None) -> int:
    """`cell report`: the run report rebuilt from a recording's events and metrics."""
    from trees.recorded import rebuild_report

    events: list[dict[str, Any]] = []
    last_metrics: dict[str, Any] | None = None
    try:
        meta = read_metadata(path)
        for rec in read_recording(path):
            suffix = rec.suffix()
            if rec.token or suffix not in (keys.EVENTS, keys.METRICS):
                continue
            try:
                data = rec.json()
            except ValueError:
                continue
            if not isinstance(data, dict):
                continue
            if suffix == keys.EVENTS:
                events.append(data)
            else:
                last_metrics = data
    except RecordingError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not events:
        print(f"cell: {path}: no events recorded (was the controller on the bus, "
              f"under cell {meta.get('cell_id', cfg.cell.id)!r}?)", file=sys.stderr)
        return EXIT_BAD_INPUT
    report = rebuild_report(cfg, events, last_metrics, placement=meta.get("placement"))
    text = json.dumps(report, indent=2)
    if out:
        Path(out).write_text(text + "\n")
        print(f"report: {out}")
    else:
        print(text)
    return 0
