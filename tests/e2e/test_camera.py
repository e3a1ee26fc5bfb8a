"""Perception on frames from `cell camera`, against the sim path's detections of the same frames.

Seeded scenes are rendered from the capture pose and written to a video; `cell camera
--video ... --fixed-mount` serves them with that pose, and a `cell perception` worker
detects on them with a calibration file of the render's camera (the path a real camera
takes). The same worker detects on the rendered frames themselves with the true camera in
the header (the sim path). The video is FFV1, lossless: at MJPG's best quality a
standing pellet's circle moves by a pixel (0.7-1.6 mm) and a slant pellet turns by up to
2.3 degrees, beyond this test's bar (BENCHMARKS.md, "Camera driver").
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from cell.bench.runner import stop_processes
from cell.bus import keys
from cell.bus.client import request, wait_alive
from cell.bus.codec import decode_object, encode
from cell.bus.session import open_session
from cell.config import BusSection, CellConfig
from cell.geometry import match_gated, pose7
from cell.vision.calibration import Calibration
from sim.render import capture_pose, intrinsics
from sim.world import World
from tests.e2e.conftest import ROOT, free_port

pytestmark = pytest.mark.e2e
logger = logging.getLogger(__name__)

CELL_ID = "cam"
SEEDS = (11, 12, 13, 14)
PELLETS = 8
POSITION_MM = 0.5
YAW_DEG = 0.2


@dataclass
class Scenes:
    """The rendered frames, the video they were written to, and the render's camera."""

    frames: list[np.ndarray]
    video: Path
    K: np.ndarray
    T_world_camera: np.ndarray


def write_video(path: Path, frames: list[np.ndarray]) -> None:
    """FFV1 in AVI (lossless; opencv-python-headless's FFmpeg has it)."""
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 5, (w, h))
    assert out.isOpened(), "no FFV1 writer"
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    out.release()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> Scenes:
    cfg = CellConfig()
    world = World(cfg)
    T = capture_pose(cfg)
    frames = []
    try:
        for seed in SEEDS:
            world.reset(seed, PELLETS)
            frames.append(world.render(T))
    finally:
        world.close()
    video = tmp_path_factory.mktemp("video") / "scenes.avi"
    write_video(video, frames)
    K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg,
                   cfg.camera.supersample)
    return Scenes(frames, video, K, T)


def _start(tmp: Path, name: str, endpoint: str, *args: str) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "cell.cli", *args,
            "--set", f"cell.id={json.dumps(CELL_ID)}", "--set", "bus.listen=[]",
            "--set", f"bus.connect=[{json.dumps(endpoint)}]"]
    return subprocess.Popen(argv, cwd=ROOT, stdout=(tmp / f"{name}.log").open("wb"),
                            stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))


@pytest.fixture(scope="module")
def bus(scenes: Scenes, tmp_path_factory: pytest.TempPathFactory) -> Iterator[zenoh.Session]:
    """The test's session listening, a camera serving the video, a worker with its calibration."""
    tmp = tmp_path_factory.mktemp("camera")
    h, w = scenes.frames[0].shape[:2]
    calibration = tmp / "calibration.json"
    # a fixed camera: the mount is the camera itself, its pose the header's T_world_flange
    Calibration(K=scenes.K.reshape(-1).tolist(), dist=[0.0] * 5, width=w, height=h,
                T_flange_camera=np.eye(4).reshape(-1).tolist(), table_z=0.0, rms_px=0.0,
                views=1, hand_eye_residual_mm=0.0,
                date=dt.datetime.now(dt.UTC).isoformat(timespec="seconds")).save(calibration)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusSection(listen=[endpoint]), listen=True, role="control")
    procs = [
        _start(tmp, "camera", endpoint, "camera", "--video", str(scenes.video), "--fixed-mount",
               "--set", f"camera_driver.fixed_pose={json.dumps(pose7(scenes.T_world_camera))}"),
        _start(tmp, "perception", endpoint, "perception",
               "--set", f"perception.calibration_path={json.dumps(str(calibration))}"),
    ]
    try:
        for name, token in (("camera", "camera"), ("perception", "perception/0")):
            if not wait_alive(session, keys.alive(CELL_ID, token), timeout=60):
                log = (tmp / f"{name}.log").read_text()[-3000:]
                raise RuntimeError(f"{name} never came up; log:\n{log}")
        yield session
    finally:
        session.close()
        stop_processes(procs)


def detect(session: zenoh.Session, pixels: bytes, header: dict[str, Any]) -> dict[str, Any]:
    raw = request(session, keys.key(CELL_ID, keys.PERCEPTION_DETECT), pixels, encode(header),
                  timeout=30)
    reply = decode_object(raw.payload)
    assert "error" not in reply, reply
    return reply


def yaw_deg(a: float, b: float) -> float:
    """Angle between two pellet axes on the table (a pellet is symmetric: mod pi)."""
    return math.degrees(abs((a - b + math.pi / 2) % math.pi - math.pi / 2))


def test_camera_frames_detect_as_the_sim_frames_do(bus: zenoh.Session, scenes: Scenes) -> None:
    h, w = scenes.frames[0].shape[:2]
    true_camera = {"K": scenes.K.reshape(-1).tolist(), "dist": [0.0] * 5,
                   "T_world_camera": scenes.T_world_camera.reshape(-1).tolist()}
    compared, worst_mm, worst_deg = 0, 0.0, 0.0
    for i, rendered in enumerate(scenes.frames):
        raw = request(bus, keys.key(CELL_ID, keys.CAMERA_CAPTURE), timeout=10)
        assert raw.attachment is not None, decode_object(raw.payload)
        header = decode_object(raw.attachment)
        assert header["frame_id"] == i and (header["width"], header["height"]) == (w, h)
        assert np.allclose(header["T_world_flange"], scenes.T_world_camera.reshape(-1),
                           atol=1e-12)
        assert raw.payload == rendered.tobytes(), f"frame {i}: the video is not lossless"
        camera = detect(bus, raw.payload, header)["pellets"]  # the worker's calibration
        sim_header = {"frame_id": i, "stamp": 0.0, "width": w, "height": h,
                      "encoding": "rgb8", "T_world_flange": np.eye(4).reshape(-1).tolist(),
                      "camera": true_camera}
        sim = detect(bus, rendered.tobytes(), sim_header)["pellets"]
        assert len(camera) == len(sim) >= PELLETS - 2, (i, len(camera), len(sim))
        pairs = match_gated([p["position"] for p in sim], [p["position"] for p in camera],
                            gate=0.005)
        assert len(pairs) == len(sim), f"frame {i}: {len(pairs)} of {len(sim)} matched"
        for a, b in pairs:
            s, c = sim[a], camera[b]
            assert s["state"] == c["state"]
            off_mm = 1000 * math.dist(s["position"], c["position"])
            assert off_mm <= POSITION_MM, (s, c)
            worst_mm = max(worst_mm, off_mm)
            if s["yaw"] is not None:
                assert c["yaw"] is not None and yaw_deg(s["yaw"], c["yaw"]) <= YAW_DEG, (s, c)
                worst_deg = max(worst_deg, yaw_deg(s["yaw"], c["yaw"]))
            compared += 1
    logger.info("%d pellets in %d frames compared: worst %.4f mm, %.4f deg", compared,
                len(scenes.frames), worst_mm, worst_deg)
    assert compared >= len(SEEDS) * (PELLETS - 2)
