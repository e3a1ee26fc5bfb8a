"""Recording the bus to MCAP and back: real Zenoh sessions on loopback, a real file.

A publisher puts JSON, a camera frame with its FrameHeader attachment, a PNG overlay,
an event, an e-stop and a liveliness token; the recorder writes them; the file is read
back (schemas, keys, payloads, attachments) and replayed onto a fresh bus, where a
plain subscriber must see the same samples in the same order, spaced by the recorded
gaps over the speed, and no e-stop. Then the run report rebuilt from a recording of
events equals the report the events were made with, and bad files are one line, exit 2.
"""

from __future__ import annotations

import base64
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from cell.bus import keys
from cell.bus.codec import JSON, encode
from cell.bus.messages import FrameHeader, Pellet, RobotState
from cell.bus.record import Recorded, read_metadata, read_recording
from cell.bus.session import open_session
from cell.cli.record import Recorder, replay, replay_main, report_main
from cell.config import BusSection, CellConfig, load_config
from tests.e2e.conftest import free_port
from trees.report import RunReport

CELL = "rec"
GAP_S = 0.25  # the publisher's pace between samples: the gaps a replay must scale
TIMEOUT_S = 10.0


def config(endpoint: str) -> CellConfig:
    """The cell `rec`, its first peer listening on `endpoint`."""
    return load_config(None, [f"cell.id={json.dumps(CELL)}",
                              f"bus.listen={json.dumps([endpoint])}"])


@contextmanager
def bus() -> Iterator[tuple[zenoh.Session, zenoh.Session, CellConfig]]:
    """Two sessions on a fresh loopback bus: the first peer (listening) and one joined to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = config(endpoint)
    with open_session(cfg.bus, listen=True) as first, \
            open_session(BusSection(listen=[], connect=[endpoint])) as joined:
        yield first, joined, cfg


def matched(pub: zenoh.Publisher) -> None:
    """Wait until a subscriber matches the publisher (so its first put reaches someone)."""
    seen = threading.Event()
    listener = pub.declare_matching_listener(lambda s: seen.set() if s.matching else None)
    if pub.matching_status.matching:
        seen.set()
    assert seen.wait(TIMEOUT_S), f"nobody subscribed to {pub.key_expr}"
    listener.undeclare()


def k(suffix: str) -> str:
    return keys.key(CELL, suffix)


STATE = {"stamp": 12.5, "q": [0.1] * 7, "qd": [0.0] * 7, "tcp": [0.0, 0.0, 0.5, 1.0, 0, 0, 0],
         "gripper": {"width": 0.05, "holding": False}, "mode": "idle"}
PIXELS = np.random.default_rng(3).integers(0, 256, (6, 8, 3), dtype=np.uint8)
HEADER = {"frame_id": 3, "stamp": 12.75, "width": 8, "height": 6, "encoding": "rgb8",
          "T_world_flange": [float(v) for v in np.eye(4).ravel()]}
PNG = cv2.imencode(".png", PIXELS)[1].tobytes()


def recorded_run(path: Path) -> list[Recorded]:
    """Publish the test's samples (and a token) on a real bus while a Recorder records them.

    Returns what was published, in order (the token as put, then delete).
    """
    puts = [
        (keys.ROBOT_STATE, encode(STATE), JSON, None),
        (keys.CAMERA_IMAGE, PIXELS.tobytes(), "zenoh/bytes", encode(HEADER)),
        (keys.PERCEPTION_OVERLAY, PNG, "image/png", None),
        (keys.EVENTS, encode({"stamp": 1.0, "sim_time": 12.8, "kind": "pick.started",
                              "track": 1}), JSON, None),
        (keys.ROBOT_ESTOP, encode({"engaged": True, "reason": "test"}), JSON, None),
        (keys.ROBOT_STATE, encode({**STATE, "stamp": 13.0}), JSON, None),
    ]
    sent = [Recorded(k("alive/driver"), b"", "zenoh/bytes", token=True)]
    pace = threading.Event()  # never set: its wait is the publisher's pace, not a sync
    with bus() as (publisher, recorder_session, cfg), \
            Recorder(recorder_session, cfg, path) as recorder:
        pubs = {suffix: publisher.declare_publisher(k(suffix), encoding=enc)
                for suffix, _, enc, _ in puts}
        for pub in pubs.values():
            matched(pub)
        token = publisher.liveliness().declare_token(k("alive/driver"))
        assert recorder.wait_count(1, TIMEOUT_S)
        for suffix, payload, enc, attachment in puts:
            pace.wait(GAP_S)
            pubs[suffix].put(payload, attachment=attachment)
            sent.append(Recorded(k(suffix), payload, enc, attachment))
        assert recorder.wait_count(len(sent), TIMEOUT_S), f"recorded {recorder.count}"
        token.undeclare()  # after the last put is in (a token's news takes its own path)
        sent.append(Recorded(k("alive/driver"), b"", "zenoh/bytes", kind="delete", token=True))
        assert recorder.wait_count(len(sent), TIMEOUT_S), f"recorded {recorder.count}"
    return sent


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Recorded]]:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    return path, recorded_run(path)


def same(a: Recorded, b: Recorded) -> tuple[Any, ...]:
    return (a.key, a.payload, a.encoding, a.attachment, a.kind, a.token) == \
        (b.key, b.payload, b.encoding, b.attachment, b.kind, b.token)


def test_the_recording_reads_back_every_sample_whole(
        recording: tuple[Path, list[Recorded]]) -> None:
    path, sent = recording
    got = list(read_recording(path))
    assert [r.key for r in got] == [r.key for r in sent]
    for a, b in zip(got, sent, strict=True):
        assert same(a, b), (a.key, a.kind)
        assert a.publish_time > 0 and a.log_time > 0
    assert all(b.log_time >= a.log_time for a, b in zip(got, got[1:], strict=False))
    assert read_metadata(path)["cell_id"] == CELL


def test_the_recording_has_the_schemas_foxglove_reads(
        recording: tuple[Path, list[Recorded]]) -> None:
    path, _ = recording
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        schema = {topic: summary.schemas[c.schema_id] for topic, c in channels.items()
                  if c.schema_id}
        first = {}
        for _s, channel, message in reader.iter_messages():
            first.setdefault(channel.topic, message.data)
    assert schema[k(keys.CAMERA_IMAGE)].name == "foxglove.RawImage"
    assert schema[k(keys.CAMERA_IMAGE)].encoding == "jsonschema"
    assert channels[k(keys.CAMERA_IMAGE)].message_encoding == "json"
    image = json.loads(first[k(keys.CAMERA_IMAGE)])
    assert (image["width"], image["height"], image["step"], image["encoding"]) == \
        (8, 6, 24, "rgb8")
    assert base64.b64decode(image["data"]) == PIXELS.tobytes()
    assert image["timestamp"] == {"sec": 12, "nsec": 750_000_000}
    # the attachment beside it, under the contract's own schema (cell.bus.messages)
    att = k(keys.CAMERA_IMAGE) + "#attachment"
    assert json.loads(schema[att].data) == FrameHeader.model_json_schema()
    assert json.loads(first[att]) == HEADER
    assert json.loads(schema[k(keys.ROBOT_STATE)].data) == RobotState.model_json_schema()
    assert json.loads(first[k(keys.ROBOT_STATE)]) == STATE  # the JSON itself, not wrapped
    assert schema[k(keys.PERCEPTION_OVERLAY)].name == "foxglove.CompressedImage"
    assert json.loads(first[k(keys.PERCEPTION_OVERLAY)])["format"] == "png"
    assert schema[k(keys.EVENTS)].name == "monopick.Event"
    assert json.loads(first[k("alive/driver")]) == {"alive": True}
    for topic, channel in channels.items():
        assert channel.message_encoding == "json", topic


def test_a_replay_puts_the_samples_back_in_order_and_timing_but_no_command(
        recording: tuple[Path, list[Recorded]]) -> None:
    path, sent = recording
    recorded = list(read_recording(path))
    watched = [r for r in recorded if not r.token and r.key != k(keys.ROBOT_ESTOP)]
    got: list[tuple[float, Recorded]] = []
    tokens: list[tuple[str, str]] = []
    arrived = threading.Condition()

    def on_sample(s: zenoh.Sample) -> None:
        rec = Recorded(str(s.key_expr), s.payload.to_bytes(), str(s.encoding),
                       s.attachment.to_bytes() if s.attachment is not None else None)
        with arrived:
            got.append((time.monotonic(), rec))
            arrived.notify_all()

    def on_token(s: zenoh.Sample) -> None:
        with arrived:
            kind = "DELETE" if s.kind == zenoh.SampleKind.DELETE else "PUT"
            tokens.append((str(s.key_expr), kind))
            arrived.notify_all()

    with bus() as (player, watcher, _cfg):
        watcher.declare_subscriber(k("**"), on_sample)
        watcher.liveliness().declare_subscriber(k("alive/**"), on_token, history=True)
        matched(player.declare_publisher(k(keys.ROBOT_STATE)))
        done = replay(player, read_recording(path), threading.Event(), speed=2.0)
        with arrived:
            assert arrived.wait_for(lambda: len(got) >= len(watched) and len(tokens) >= 2,
                                    TIMEOUT_S), (len(got), tokens)
    assert done.published == len(watched) and done.tokens == 1
    assert done.held_back == {k(keys.ROBOT_ESTOP): 1}
    assert [r.key for _, r in got] == [r.key for r in watched]
    for (_, a), b in zip(got, watched, strict=True):
        assert (a.payload, a.encoding, a.attachment) == (b.payload, b.encoding, b.attachment)
    assert tokens == [(k("alive/driver"), "PUT"), (k("alive/driver"), "DELETE")]
    # each gap as recorded, over the speed (the e-stop's gap stays in the timeline)
    for (t0, _), (t1, _), r0, r1 in zip(got, got[1:], watched, watched[1:], strict=False):
        want = (r1.log_time - r0.log_time) / 1e9 / 2.0
        assert want > GAP_S / 2 * 0.8
        assert abs((t1 - t0) - want) < 0.1, (r1.key, t1 - t0, want)


def pellet(x: float, y: float) -> dict[str, Any]:
    return Pellet(state="sleeping", pixel=[0, 0], position=[x, y, 0.01],
                  yaw=0.3).model_dump(mode="json")


def test_the_report_rebuilt_from_a_recording_is_the_runs_own(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    pace = threading.Event()
    with bus() as (controller, recorder_session, cfg), \
            Recorder(recorder_session, cfg, path) as recorder:
        events = controller.declare_publisher(k(keys.EVENTS), encoding=JSON)
        metrics = controller.declare_publisher(k(keys.METRICS), encoding=JSON)
        matched(events)
        run = RunReport(cfg)
        sent = 0

        def at(sim: float, stage: str | None) -> None:  # a tick of the controller
            run.on_state(sim)
            run.on_tick(stage)

        def emit(kind: str, **fields: Any) -> None:  # as trees.control.Controller.emit
            nonlocal sent
            events.put(encode(run.event(kind, **fields)))
            sent += 1

        at(100.0, None)
        for sim in (100.5 + 1 / 3, 101.37):
            at(sim, "capture")
            run.on_perception(41.7)
            emit("perceived", pellets=[pellet(0.0, 0.0), pellet(0.05, 0.0)], tracks=[1, 2])
        at(102.0 + 1 / 3, "pick")
        emit("pick.started", track=1, state="sleeping", case=1, pushes=0)
        run.on_motion(1.9, 1.2)
        at(104.0 + 1 / 7, "pick")
        emit("pick.done", track=1)
        at(107.7, "place")
        emit("place.done", mode="bin")
        at(108.1, "pick")
        emit("pick.started", track=2, state="sleeping", case=1, pushes=0)
        at(109.9, "gripper")
        emit("error", stage="Close", code="grasp_failed", message="empty")
        emit("retry", attempt=1, of=3, stage="Close", code="grasp_failed")
        at(111.3, "pick")
        emit("pick.started", track=2, state="sleeping", case=1, pushes=0)
        emit("pick.done", track=2)
        at(115.05, "place")
        emit("place.done", mode="bin")
        at(116.0, "capture")
        emit("clear")
        emit("done", status="SUCCESS")
        pace.wait(0.05)  # some wall time in the run
        metrics.put(encode({**run.metrics(time.monotonic() - run.wall_start), "dropped_states": 0}))
        assert recorder.wait_count(sent + 1, TIMEOUT_S), recorder.count
    own = run.report()
    out = tmp_path / "rebuilt.json"
    assert report_main(cfg, str(path), str(out)) == 0
    rebuilt = json.loads(out.read_text())
    assert rebuilt["totals"]["wall_time_s"] == pytest.approx(own["totals"]["wall_time_s"], abs=0.05)
    for r in (own, rebuilt):
        r["totals"].pop("wall_time_s")
    assert rebuilt == json.loads(json.dumps(own))
    assert rebuilt["totals"]["placed"] == 2 and rebuilt["totals"]["retries"] == 1
    assert rebuilt["pellets"][0]["breakdown_s"]["pick"] == pytest.approx(107.7 - (102 + 1 / 3),
                                                                         abs=1e-3)


def test_a_file_that_is_no_recording_is_one_line_and_exit_2(
        recording: tuple[Path, list[Recorded]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = recording
    data = path.read_bytes()
    text, cut, bad = tmp_path / "notes.mcap", tmp_path / "cut.mcap", tmp_path / "bad.mcap"
    text.write_text("not a recording\n")
    cut.write_bytes(data[: len(data) // 2])
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    # into the first chunk's compressed records (past its 53-byte head): they no longer
    # decompress, or no longer match the chunk's CRC
    at = summary.chunk_indexes[0].chunk_start_offset + 80
    bad.write_bytes(data[:at] + bytes(b ^ 0xFF for b in data[at:at + 32]) + data[at + 32:])
    cfg = config("tcp/127.0.0.1:1")  # never opened: a bad file stops before the bus
    for f in (text, cut, bad, tmp_path / "missing.mcap"):
        for command in (lambda p: replay_main(cfg, threading.Event(), p),
                        lambda p: report_main(cfg, p)):
            assert command(str(f)) == 2, f
            err = capsys.readouterr().err.strip()
            assert err.startswith(f"cell: {f}") and "\n" not in err, err
