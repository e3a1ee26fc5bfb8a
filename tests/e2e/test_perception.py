"""`cell perception` as a separate process beside `cell sim`: detect, segment, overlay, errors."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from cell.bus.client import request, request_json, wait_alive
from cell.bus.codec import decode_object, encode
from cell.config import load_config
from cell.geometry import pose7, tcp_for_camera
from sim.render import capture_pose
from tests.e2e.conftest import ROOT, Cell, start_cell, stop_cell
from tests.fuzz import LIVE_EXAMPLES, Tally, all_finite, bodies, rss_kib

pytestmark = pytest.mark.e2e
logger = logging.getLogger(__name__)

CELL_ID = "perc"


@dataclass
class Shot:
    """One captured frame with its header and the sim's true camera."""

    pixels: bytes
    header: dict[str, Any]
    camera: dict[str, Any]
    truth: list[dict[str, Any]]

    def attachment(self, **extra: Any) -> bytes:
        """The FrameHeader with the true camera as override, plus extra fields."""
        return encode({**self.header, "camera": self.camera, **extra})


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    """`cell sim` with a few seeded pellets and one `cell perception` worker beside it."""
    tmp = tmp_path_factory.mktemp("perception")
    sim = start_cell(tmp, "sim", "sim.pellets=5", "sim.seed=2", cell_id=CELL_ID)
    log = tmp / "perception.log"
    args = [
        sys.executable, "-m", "cell.cli", "perception",
        "--set", f"cell.id={json.dumps(CELL_ID)}",
        "--set", "bus.listen=[]",
        "--set", f"bus.connect=[{json.dumps(sim.endpoint)}]",
        # no calibration file: the worker must answer from the camera override only
        "--set", f"perception.calibration_path={json.dumps(str(tmp / 'none.json'))}",
        "--set", f"perception.overlay_dir={json.dumps(str(tmp / 'overlays'))}",
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    worker = subprocess.Popen(
        args, cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env
    )
    sim.helpers.append(worker)
    try:
        if not wait_alive(sim.session, sim.key("alive/perception/0"), timeout=60):
            raise RuntimeError(f"perception worker never came up; log:\n{log.read_text()[-3000:]}")
        yield sim
    finally:
        worker.terminate()
        try:
            worker.wait(timeout=15)
        except subprocess.TimeoutExpired:
            worker.kill()
            worker.wait(timeout=5)
        stop_cell(sim)


@pytest.fixture(scope="module")
def shot(cell: Cell) -> Shot:
    """A frame from the capture pose over the pick area and the truth at that moment."""
    cfg = load_config(sets=[f"cell.id={json.dumps(CELL_ID)}"])
    tcp = pose7(tcp_for_camera(cfg, capture_pose(cfg)))
    assert request_json(cell.session, cell.key("robot/move"), {"pose": tcp}, timeout=60)["ok"]
    raw = request(cell.session, cell.key("camera/capture"))
    assert raw.attachment is not None
    header = decode_object(raw.attachment)
    truth = request_json(cell.session, cell.key("sim/truth"), {})
    camera = {"K": truth["camera"]["K"], "dist": [0.0] * 5,
              "T_world_camera": truth["camera"]["T_world_camera"]}
    pellets = [t for t in truth["pellets"] if t["location"] == "pick_area"]
    return Shot(raw.payload, header, camera, pellets)


def ask(
    cell: Cell, service: str, payload: bytes | None, attachment: bytes | None
) -> dict[str, Any]:
    """One perception request; the reply is always a JSON object."""
    raw = request(cell.session, cell.key(f"perception/{service}"), payload, attachment, timeout=30)
    return decode_object(raw.payload)


class OverlayWatch:
    """Keeps the last overlay PNG published on perception/overlay."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.png: bytes | None = None
        self.frame_id: int | None = None
        self.arrived = threading.Event()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.png = sample.payload.to_bytes()
        if sample.attachment is not None:
            self.frame_id = decode_object(sample.attachment.to_bytes()).get("frame_id")
        self.arrived.set()

    def close(self) -> None:
        self._sub.undeclare()


def test_detect_matches_truth_and_publishes_overlay(cell: Cell, shot: Shot) -> None:
    watch = OverlayWatch(cell.session, cell.key("perception/overlay"))
    try:
        reply = ask(cell, "detect", shot.pixels, shot.attachment())
        assert watch.arrived.wait(10), "no overlay published"
    finally:
        watch.close()
    assert "error" not in reply, reply
    assert reply["frame_id"] == shot.header["frame_id"]
    assert reply["timing_ms"] > 0 and set(reply["stages_ms"]) == {"segment", "pose"}
    found = np.array([d["position"] for d in reply["pellets"]])
    true = np.array([t["position"] for t in shot.truth])
    assert len(found) >= len(true) - 1, (len(found), len(true))
    cost = np.linalg.norm(found[:, None, :2] - true[None, :, :2], axis=2)
    rows, cols = linear_sum_assignment(cost)
    errors_mm = 1000 * cost[rows, cols]
    logger.info("detect: %d found, %d true, errors %s mm", len(found), len(true),
                errors_mm.round(2))
    assert np.median(errors_mm) < 4.0, errors_mm
    assert (errors_mm < 8.0).sum() >= len(true) - 1, errors_mm
    assert watch.png is not None and watch.frame_id == shot.header["frame_id"]
    image = cv2.imdecode(np.frombuffer(watch.png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (shot.header["height"], shot.header["width"], 3)


def test_segment_returns_regions_with_contours(cell: Cell, shot: Shot) -> None:
    reply = ask(cell, "segment", shot.pixels, shot.attachment())
    assert "error" not in reply, reply
    assert reply["frame_id"] == shot.header["frame_id"] and reply["timing_ms"] > 0
    assert reply["regions"], "no regions"
    for region in reply["regions"]:
        contour = np.asarray(region["contour"])
        assert contour.ndim == 2 and contour.shape[1] == 2 and len(contour) >= 3
        assert region["area_px"] > 0 and isinstance(region["cluster"], bool)


def test_pose_reuses_sent_regions(cell: Cell, shot: Shot) -> None:
    seg = ask(cell, "segment", shot.pixels, shot.attachment())
    reply = ask(cell, "pose", shot.pixels, shot.attachment(regions=seg["regions"]))
    assert "error" not in reply, reply
    assert len(reply["pellets"]) >= len(shot.truth) - 1


def _header(shot: Shot, **changes: Any) -> dict[str, Any]:
    header = {**shot.header, "camera": shot.camera}
    header.update(changes)
    return {k: v for k, v in header.items() if v is not None}


BAD = {
    "no attachment": ("detect", "pixels", None, "missing_header"),
    "attachment not JSON": ("detect", "pixels", b"{frame_id: 1", "malformed"),
    "attachment a JSON array": ("detect", "pixels", b"[1, 2, 3]", "malformed"),
    "header without frame_id": ("detect", "pixels", {"frame_id": None}, "missing_field"),
    "NaN in T_world_flange": ("detect", "pixels", "nan", "malformed"),
    "size not the payload's": ("detect", "pixels", {"width": 320, "height": 240}, "bad_frame"),
    "empty payload": ("segment", "empty", {}, "bad_frame"),
    "wrong encoding": ("detect", "pixels", {"encoding": "bgr8"}, "invalid"),
    "K of 5 numbers": ("detect", "pixels", {"camera": {"K": [1, 2, 3, 4, 5],
                                                        "T_world_camera": list(np.eye(4).flat)}},
                       "invalid"),
    "no calibration, no override": ("detect", "pixels", {"camera": None}, "no_calibration"),
    "camera not an object": ("segment", "pixels", {"camera": [1, 2]}, "invalid"),
    "K all zeros (singular)": ("detect", "pixels", {"camera": {
        "K": [0.0] * 9, "T_world_camera": list(np.eye(4).flat)}}, "invalid"),
    "T_world_camera not rigid": ("detect", "pixels", {"camera": {
        "K": [500.0, 0, 320, 0, 500, 240, 0, 0, 1], "T_world_camera": [2.0] * 16}}, "invalid"),
    "top_z not a number": ("holes", "pixels", {"top_z": "high"}, "invalid"),
    "regions not a list": ("pose", "pixels", {"regions": {"contour": []}}, "invalid"),
    # bounded cost: refused up front, the worker is not kept busy
    "a 20,000-point contour": ("pose", "pixels", {"regions": [
        {"contour": [[i % 640, i % 480] for i in range(20_000)]}]}, "too_large"),
    "200 regions": ("pose", "pixels", {"regions": [{"contour": [[1, 1], [2, 2], [3, 1]]}] * 200},
                    "too_large"),
    "plane_z far below the table": ("detect", "pixels", {"plane_z": -5.0}, "out_of_range"),
    "frame_id a string": ("detect", "pixels", {"frame_id": "7"}, "invalid"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_request_gets_structured_error(cell: Cell, shot: Shot, case: str) -> None:
    service, payload_kind, att, code = BAD[case]
    payload = {"pixels": shot.pixels, "empty": b""}[payload_kind]
    if att == "nan":  # JSON with a bare NaN: not valid JSON, sent as raw bytes
        text = encode(_header(shot)).decode()
        flange = encode(shot.header["T_world_flange"]).decode()
        attachment: bytes | None = text.replace(flange, "[NaN," + flange.split(",", 1)[1]).encode()
        assert b"[NaN," in attachment
    elif isinstance(att, dict):
        attachment = encode(_header(shot, **att))
    else:
        attachment = att
    reply = ask(cell, service, payload, attachment)
    assert reply.get("ok") is False, reply
    assert reply["error"]["code"] == code, reply
    assert reply["error"]["message"]
    # the worker keeps serving: a good request right after gets a good answer
    good = ask(cell, "segment", shot.pixels, shot.attachment())
    assert "error" not in good and good["regions"], good


def test_holes_answers(cell: Cell, shot: Shot) -> None:
    reply = ask(cell, "holes", shot.pixels, shot.attachment(top_z=0.04))
    assert "error" not in reply, reply
    assert isinstance(reply["holes"], list) and reply["timing_ms"] >= 0


def test_seat_compares_two_frames_of_one_pose(cell: Cell, shot: Shot) -> None:
    """perception/seat: the frame and the one before (the payload holds both, in that order)."""
    same = ask(cell, "seat", shot.pixels * 2, shot.attachment(at=[0.0, 0.0],
                                                              reference=shot.header))
    assert "error" not in same, same
    # nothing changed: nothing lies around the pipe, and nothing went into it either
    assert same["seated"] is False and same["dark_mm2"] == 0.0, same
    assert same["filled_ratio"] == 1.0, same
    black = bytes(len(shot.pixels))  # the plate around the pipe gone black since
    toppled = ask(cell, "seat", black + shot.pixels,
                  shot.attachment(at=[0.0, 0.0], reference=shot.header))
    assert toppled["seated"] is False and toppled["dark_mm2"] > 5000, toppled
    moved = dict(shot.header, T_world_flange=list(shot.header["T_world_flange"]))
    moved["T_world_flange"][3] += 0.01  # 1 cm along x
    other = ask(cell, "seat", shot.pixels * 2, shot.attachment(at=[0.0, 0.0], reference=moved))
    assert other["error"]["code"] == "invalid" and "pose" in other["error"]["message"], other
    one = ask(cell, "seat", shot.pixels, shot.attachment(at=[0.0, 0.0], reference=shot.header))
    assert one["error"]["code"] == "bad_frame", one
    nopipe = ask(cell, "seat", shot.pixels * 2, shot.attachment(reference=shot.header))
    assert nopipe["error"]["code"] == "missing_field", nopipe


PERCEPTION_CODES = {"missing_header", "malformed", "missing_field", "invalid", "too_large",
                    "out_of_range", "bad_frame", "no_calibration", "calibration_mismatch"}


@pytest.fixture(scope="module")
def tally(cell: Cell, shot: Shot) -> Iterator[Tally]:
    for service in ("detect", "segment", "pose", "holes"):  # warm: what every service loads
        ask(cell, service, shot.pixels, shot.attachment())
    t = Tally(rss_kib(cell.helpers[0].pid))
    yield t
    print("\nperception fuzz:\n" + t.summary())


@settings(max_examples=LIVE_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(service=st.sampled_from(["detect", "segment", "pose", "holes", "seat"]), data=st.data(),
       pixels=st.booleans())
def test_the_worker_answers_anything_and_serves_on(
    cell: Cell, shot: Shot, tally: Tally, service: str, data: st.DataObject, pixels: bool
) -> None:
    valid = {**shot.header, "camera": shot.camera}
    attachment = data.draw(st.none() | bodies(valid))
    payload = shot.pixels if pixels else data.draw(st.binary(max_size=4096))
    raw = request(cell.session, cell.key(f"perception/{service}"), payload or None, attachment,
                  timeout=30)
    body = tally.reply(f"perception/{service}", raw.payload, PERCEPTION_CODES)
    if body.get("ok", True):
        assert all_finite(body), body


def test_after_the_fuzz_the_worker_is_whole(cell: Cell, shot: Shot, tally: Tally) -> None:
    # (runs after the fuzz above: pytest keeps a module's order)
    rss = rss_kib(cell.helpers[0].pid)
    print(f"\nworker RSS before the fuzz {tally.rss_before >> 10} MiB, after {rss >> 10} MiB")
    assert rss < 1.25 * tally.rss_before, (tally.rss_before, rss)
    assert cell.helpers[0].poll() is None
    good = ask(cell, "detect", shot.pixels, shot.attachment())
    assert "error" not in good and good["pellets"], good
