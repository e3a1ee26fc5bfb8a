"""What `cell camera` serves from a 640x480 video: frames per second and a capture's round trip.

A video is the driver's most predictable source (a device's rate is the device's own): 30
frames of a seeded scene as the wrist camera sees it from the capture pose (the sensor
noise differs frame to frame), written twice, as FFV1 (lossless) and as MJPG (OpenCV's own
writer at quality 100, the compression of a USB camera's stream), each served by
`cell camera --video ... --fixed-mount` as a process of its own. One requester sends
captures one after another, as the controller does: frames per second is captures over
their wall time. Beside it, what the codec costs and does: decoding alone in this process,
and perception's detections of the decoded frames against those of the rendered ones
(what compression moves: the e2e test's bar is 0.5 mm and 0.2 degrees).
"""

from __future__ import annotations

import json
import logging
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh

from cell.bench.runner import free_port, stop_processes
from cell.bus import keys
from cell.bus.client import request, wait_alive
from cell.bus.session import open_session
from cell.config import BusSection, CellConfig
from cell.geometry import match_gated, pose7
from cell.vision.camera import CameraModel
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import load_model
from sim.render import capture_pose, intrinsics
from sim.world import World

logger = logging.getLogger(__name__)

CODECS = {"FFV1": cv2.CAP_FFMPEG, "MJPG": cv2.CAP_OPENCV_MJPEG}  # fourcc -> writer backend
CELL_ID = "cambench"
WARM_UP = 5


def render_frames(cfg: CellConfig, n: int, seed: int) -> list[np.ndarray]:
    """n frames of one seeded scene from the capture pose (each with its own sensor noise)."""
    world = World(cfg)
    try:
        world.reset(seed, cfg.sim.pellets)
        T = capture_pose(cfg)
        return [world.render(T, frame_index=i) for i in range(n)]
    finally:
        world.close()


def write_video(path: Path, frames: list[np.ndarray], codec: str) -> None:
    """The frames as an AVI of `codec` (MJPG at quality 100)."""
    h, w = frames[0].shape[:2]
    params = [cv2.VIDEOWRITER_PROP_QUALITY, 100] if codec == "MJPG" else []
    out = cv2.VideoWriter(str(path), CODECS[codec], cv2.VideoWriter.fourcc(*codec), 30, (w, h),
                          params)
    if not out.isOpened():
        raise RuntimeError(f"no {codec} writer in this OpenCV")
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    out.release()


def decoded(path: Path) -> tuple[list[np.ndarray], float]:
    """Every frame of a video as rgb, and the milliseconds one frame takes to decode."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    frames = []
    t0 = time.perf_counter()
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    ms = (time.perf_counter() - t0) * 1000 / max(1, len(frames))
    cap.release()
    return frames, ms


@contextmanager
def _camera(video: Path, pose: list[float], log: Path) -> Iterator[zenoh.Session]:
    """`cell camera --video` joined to a session of ours that listens on a free port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusSection(listen=[endpoint]), listen=True, role="control")
    argv = [sys.executable, "-m", "cell.cli", "camera", "--video", str(video), "--fixed-mount",
            "--set", f"cell.id={json.dumps(CELL_ID)}", "--set", "bus.listen=[]",
            "--set", f"bus.connect=[{json.dumps(endpoint)}]",
            "--set", f"camera_driver.fixed_pose={json.dumps(pose)}"]
    proc = subprocess.Popen(argv, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        if not wait_alive(session, keys.alive(CELL_ID, "camera"), timeout=60):
            raise RuntimeError(f"cell camera never came up: {log}")
        yield session
    finally:
        session.close()
        stop_processes([proc])


def serve(session: zenoh.Session, captures: int) -> dict[str, Any]:
    """Captures one after another: round trips (ms) and frames per second."""
    key = keys.key(CELL_ID, keys.CAMERA_CAPTURE)
    for _ in range(WARM_UP):
        request(session, key, timeout=10)
    ms = []
    t_start = time.perf_counter()
    for _ in range(captures):
        t0 = time.perf_counter()
        raw = request(session, key, timeout=10)
        if raw.attachment is None:
            raise RuntimeError(f"capture refused: {raw.payload[:200]!r}")
        ms.append((time.perf_counter() - t0) * 1000)
    wall = time.perf_counter() - t_start
    ms.sort()
    return {"fps": captures / wall, "p50_ms": statistics.median(ms),
            "p95_ms": ms[min(len(ms) - 1, int(0.95 * len(ms)))], "max_ms": ms[-1]}


def detection_shift(cfg: CellConfig, rendered: list[np.ndarray],
                    video: list[np.ndarray]) -> dict[str, Any]:
    """Perception's detections of the decoded frames against the rendered frames' own."""
    K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg,
                   cfg.camera.supersample)
    cam = CameraModel(K, np.zeros(5), capture_pose(cfg))
    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    p = cfg.perception
    model = load_model(cfg) if p.isolated == "pca_svr" else None
    counts, mm, deg = [0, 0], [], []
    for a_rgb, b_rgb in zip(rendered, video, strict=True):
        a = detect_frame(a_rgb, cam, spec, p.segmentation, p.isolated, model, p.cluster).pellets
        b = detect_frame(b_rgb, cam, spec, p.segmentation, p.isolated, model, p.cluster).pellets
        counts[0] += len(a)
        counts[1] += len(b)
        for i, j in match_gated([d.position for d in a], [d.position for d in b], 0.005):
            mm.append(1000 * math.dist(a[i].position, b[j].position))
            ya, yb = a[i].yaw, b[j].yaw
            if ya is not None and yb is not None:
                deg.append(math.degrees(abs((ya - yb + math.pi / 2) % math.pi - math.pi / 2)))
    return {"rendered": counts[0], "decoded": counts[1], "matched": len(mm),
            "max_mm": max(mm, default=0.0), "over_half_mm": sum(m > 0.5 for m in mm),
            "max_deg": max(deg, default=0.0), "over_0.2_deg": sum(d > 0.2 for d in deg)}


def run_camera_bench(cfg: CellConfig, captures: int = 200, frames: int = 30, seed: int = 0,
                     detect_frames: int = 6) -> dict[str, Any]:
    """Serve rate, round trip, decode cost and detection shift per codec; plain data."""
    work = Path(tempfile.mkdtemp(prefix="monopick-camera-"))
    rendered = render_frames(cfg, frames, seed)
    h, w = rendered[0].shape[:2]
    result: dict[str, Any] = {"width": w, "height": h, "frames": frames, "captures": captures,
                              "seed": seed, "pellets": cfg.sim.pellets, "codecs": {}}
    for codec in CODECS:
        video = work / f"{codec.lower()}.avi"
        write_video(video, rendered, codec)
        back, decode_ms = decoded(video)
        row: dict[str, Any] = {"bytes_per_frame": video.stat().st_size // frames,
                               "decode_ms": decode_ms,
                               "mean_abs_error": float(np.mean([np.abs(a.astype(int) - b).mean()
                                                                for a, b in zip(rendered, back,
                                                                                strict=True)])),
                               "detections": detection_shift(cfg, rendered[:detect_frames],
                                                             back[:detect_frames])}
        with _camera(video, pose7(capture_pose(cfg)), work / f"camera-{codec}.log") as session:
            row.update(serve(session, captures))
        logger.info("%s: %s", codec, row)
        result["codecs"][codec] = row
    return result


def format_report(result: dict[str, Any]) -> str:
    """The camera driver's table."""
    lines = [f"cell camera --video ({result['width']}x{result['height']}, {result['frames']} "
             f"frames looped, {result['pellets']} pellets, seed {result['seed']}): "
             f"{result['captures']} captures one after another",
             "| codec | frames/s served | round trip p50 / p95 / max ms | decode ms/frame | "
             "bytes/frame | mean abs pixel error | detections rendered / decoded, "
             "max shift mm, max turn deg (over the e2e bar) |", "|---|---|---|---|---|---|---|"]
    for codec, r in result["codecs"].items():
        d = r["detections"]
        lines.append(
            f"| {codec} | {r['fps']:.1f} | {r['p50_ms']:.2f} / {r['p95_ms']:.2f} / "
            f"{r['max_ms']:.2f} | {r['decode_ms']:.2f} | {r['bytes_per_frame']} | "
            f"{r['mean_abs_error']:.2f} | {d['rendered']} / {d['decoded']}, {d['max_mm']:.3f} mm "
            f"({d['over_half_mm']} over 0.5), {d['max_deg']:.3f} deg ({d['over_0.2_deg']} over "
            f"0.2) |")
    return "\n".join(lines)
