"""`cell camera`: its sources, and its peer on a real loopback bus (no camera, no mocks).

A photo folder and a lossless video stand in for the camera: both are real inputs of the
driver, and both can be taken away and given back deterministically, which is what an
unplugged camera looks like to it.
"""

from __future__ import annotations

import json
import math
import shutil
import socket
import subprocess
import sys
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
from scipy.spatial.transform import Rotation

from cell.bus import keys
from cell.bus.certs import make_certs
from cell.bus.client import request, wait_alive
from cell.bus.codec import decode_object, encode
from cell.bus.messages import FrameHeader
from cell.bus.session import open_session
from cell.config import CellConfig, ConfigError, validate_config
from cell.geometry import flange_to_tcp, matrix, pose7
from drivers.bullet.sim_kuka import SimKuka
from drivers.camera.peer import CameraPeer, fixed_mount_pose
from drivers.camera.sources import (
    BadFrameError,
    CameraLostError,
    Kind,
    Source,
    SourceError,
    SourceSpec,
    open_source,
)

ROOT = Path(__file__).resolve().parents[2]
CELL = "camtest"
W, H = 64, 48
FIXED = [0.01, -0.02, 0.45, 1.0, 0.0, 0.0, 0.0]  # looking straight down


def frame(i: int) -> np.ndarray:
    """A small rgb frame that says its index in every pixel (and a gradient: not flat)."""
    out = np.zeros((H, W, 3), np.uint8)
    out[..., 0] = 20 * i + 10
    out[..., 1] = np.arange(W, dtype=np.uint8)[None, :]
    out[..., 2] = np.arange(H, dtype=np.uint8)[:, None]
    return out


def write_images(folder: Path, n: int) -> None:
    folder.mkdir(exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"f{i:02d}.png"), cv2.cvtColor(frame(i), cv2.COLOR_RGB2BGR))


def write_video(path: Path, n: int) -> None:
    """n frames, FFV1 (lossless): what is read back is what was written."""
    out = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 10, (W, H))
    assert out.isOpened()
    for i in range(n):
        out.write(cv2.cvtColor(frame(i), cv2.COLOR_RGB2BGR))
    out.release()


def index_of(rgb: np.ndarray) -> int:
    return (int(rgb[0, 0, 0]) - 10) // 20


def source(kind: Kind, target: Path) -> Source:
    return open_source(SourceSpec(kind, str(target)), CellConfig().camera_driver)


# -- sources -------------------------------------------------------------------------------
def test_a_folder_is_served_by_name_and_looped(tmp_path: Path) -> None:
    write_images(tmp_path / "img", 3)
    src = source("images", tmp_path / "img")
    assert [index_of(src.read(1.0)) for _ in range(7)] == [0, 1, 2, 0, 1, 2, 0]
    assert np.array_equal(src.read(1.0), frame(1))


def test_a_garbled_photo_is_a_bad_frame_and_the_next_one_serves(tmp_path: Path) -> None:
    write_images(tmp_path / "img", 2)
    (tmp_path / "img" / "f00b.png").write_bytes(b"\x89PNG not really")
    src = source("images", tmp_path / "img")
    assert index_of(src.read(1.0)) == 0
    with pytest.raises(BadFrameError, match="f00b.png"):
        src.read(1.0)
    assert index_of(src.read(1.0)) == 1


def test_an_emptied_folder_is_lost_and_serves_again_when_filled(tmp_path: Path) -> None:
    write_images(tmp_path / "img", 2)
    src = source("images", tmp_path / "img")
    assert index_of(src.read(1.0)) == 0
    for f in (tmp_path / "img").iterdir():
        f.unlink()
    with pytest.raises(CameraLostError, match="no images left"):
        src.read(1.0)
    with pytest.raises(SourceError, match="no images"):
        src.connect()
    write_images(tmp_path / "img", 3)
    src.connect()
    assert index_of(src.read(1.0)) == 1  # on from the last one served


def test_a_video_is_served_in_order_and_looped_losslessly(tmp_path: Path) -> None:
    write_video(tmp_path / "v.avi", 3)
    src = source("video", tmp_path / "v.avi")
    got = [src.read(1.0) for _ in range(5)]
    assert [index_of(g) for g in got] == [0, 1, 2, 0, 1]
    assert all(np.array_equal(g, frame(i % 3)) for i, g in enumerate(got))
    assert src.reported()["frames"] == 3


def test_a_video_moved_away_is_lost_at_its_end_and_serves_from_its_start_again(
        tmp_path: Path) -> None:
    video, away = tmp_path / "v.avi", tmp_path / "away.avi"
    write_video(video, 2)
    src = source("video", video)
    assert index_of(src.read(1.0)) == 0
    video.rename(away)
    assert index_of(src.read(1.0)) == 1  # the open file is read to its end
    with pytest.raises(CameraLostError, match="no such file"):
        src.read(1.0)
    away.rename(video)
    src.connect()
    assert index_of(src.read(1.0)) == 0


@pytest.mark.parametrize(("kind", "target", "message"), [
    ("video", "missing.avi", "no such file"),
    ("video", "text.avi", "not a video OpenCV can read"),
    ("video", ".", "not a file"),
    ("images", "missing", "not a folder"),
    ("images", "empty", "no images"),
    ("device", "-1", "a device index is 0 or more"),
    ("device", "57", "no camera at this index"),
])
def test_a_source_that_cannot_be_opened_says_why(tmp_path: Path, kind: Kind, target: str,
                                                 message: str) -> None:
    (tmp_path / "text.avi").write_text("not a video\n")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match=message):
        source(kind, tmp_path / target if kind != "device" else Path(target))


def test_the_camera_driver_config_names_its_fields() -> None:
    with pytest.raises(ConfigError, match="camera_driver"):
        validate_config({"camera_driver": {"width": 640}})
    with pytest.raises(ConfigError, match="fixed_pose"):
        validate_config({"camera_driver": {"fixed_pose": [0, 0, 0.4, 0, 0, 0, 2]}})
    with pytest.raises(ConfigError, match="camera_driver.gain"):
        validate_config({"camera_driver": {"gain": -1}})
    with pytest.raises(ConfigError, match="camera_driver.fixed_pose"):
        fixed_mount_pose(CellConfig())
    cfg = validate_config({"camera_driver": {"fixed_pose": FIXED, "width": 1280,
                                             "height": 720}})
    assert np.allclose(fixed_mount_pose(cfg), matrix(FIXED))


# -- the command ---------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "message"), [
    (["--device", "57"], "cell: --device 57: no camera at this index"),
    (["--video", "{tmp}/missing.avi"], "cell: --video {tmp}/missing.avi: no such file"),
    (["--video", "{tmp}/text.avi"], "cell: --video {tmp}/text.avi: not a video"),
    (["--images", "{tmp}", "--fixed-mount"],
     "cell: invalid configuration: camera_driver.fixed_pose: --fixed-mount needs"),
])
def test_bad_input_is_one_line_and_exit_status_2(tmp_path: Path, args: list[str],
                                                 message: str) -> None:
    (tmp_path / "text.avi").write_text("not a video\n")
    write_images(tmp_path, 1)
    argv = [a.format(tmp=tmp_path) for a in args]
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "camera", *argv,
                           "--set", "bus.listen=[\"tcp/127.0.0.1:1\"]"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message.format(tmp=tmp_path)), proc.stderr


# -- the peer on a loopback bus ------------------------------------------------------------
def free_endpoint(scheme: str = "tcp") -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{scheme}/127.0.0.1:{s.getsockname()[1]}"


@contextmanager
def bus(tls_dir: Path | None = None) -> Iterator[tuple[zenoh.Session, CellConfig]]:
    """The test's session listening on loopback (as control), and the cell config to join it."""
    endpoint = free_endpoint("tls" if tls_dir else "tcp")
    tls = str(tls_dir) if tls_dir else None
    cfg = validate_config({"cell": {"id": CELL}, "camera_driver": {"fixed_pose": FIXED,
                                                                     "retry_s": 0.1},
                           "bus": {"listen": [endpoint], "tls_dir": tls}})
    with open_session(cfg.bus, listen=True, role="control") as session:
        yield session, cfg


@contextmanager
def serving(session: zenoh.Session, cfg: CellConfig, src: Source,
            fixed: bool = True) -> Iterator[CameraPeer]:
    """A camera peer in its own session and thread, joined to the test's bus."""
    stop = threading.Event()
    with open_session(cfg.bus, listen=False, role="camera") as own:
        peer = CameraPeer(cfg, own, src, fixed_mount_pose(cfg) if fixed else None)
        thread = threading.Thread(target=peer.run, args=(stop,), daemon=True)
        thread.start()
        try:
            assert wait_alive(session, keys.alive(CELL, "camera"), timeout=10)
            yield peer
        finally:
            stop.set()
            thread.join(timeout=5)
            peer.close()
            src.disconnect()


def capture(session: zenoh.Session) -> tuple[np.ndarray | None, dict[str, Any]]:
    """(pixels, FrameHeader) of a capture, or (None, the error reply)."""
    raw = request(session, keys.key(CELL, keys.CAMERA_CAPTURE), timeout=10)
    if raw.attachment is None:
        return None, decode_object(raw.payload)
    header = decode_object(raw.attachment)
    FrameHeader.model_validate(header)
    pixels = np.frombuffer(raw.payload, np.uint8).reshape(header["height"], header["width"], 3)
    return pixels, header


def until_served(session: zenoh.Session, timeout: float = 10.0) -> np.ndarray:
    """Capture until a frame comes (the peer reopening its camera), within `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pixels, reply = capture(session)
        if pixels is not None:
            return pixels
        assert reply["error"]["code"] == "camera_lost", reply
    raise AssertionError(f"the camera did not serve again within {timeout} s")


def test_captures_carry_the_frames_in_order_and_the_fixed_pose(tmp_path: Path) -> None:
    write_images(tmp_path / "img", 3)
    with bus() as (session, cfg):
        images: list[tuple[bytes, bytes]] = []
        got_image = threading.Condition()

        def on_image(sample: zenoh.Sample) -> None:
            with got_image:
                att = sample.attachment.to_bytes() if sample.attachment else b""
                images.append((sample.payload.to_bytes(), att))
                got_image.notify_all()

        sub = session.declare_subscriber(keys.key(CELL, keys.CAMERA_IMAGE), on_image)
        with serving(session, cfg, source("images", tmp_path / "img")):
            shots = [capture(session) for _ in range(4)]
            with got_image:
                assert got_image.wait_for(lambda: len(images) == 4, timeout=10)
        sub.undeclare()
    assert [index_of(p) for p, _ in shots if p is not None] == [0, 1, 2, 0]
    for i, (pixels, header) in enumerate(shots):
        assert pixels is not None and np.array_equal(pixels, frame(i % 3))
        assert header["frame_id"] == i and (header["width"], header["height"]) == (W, H)
        assert header["encoding"] == "rgb8"
        assert np.allclose(header["T_world_flange"], matrix(FIXED).reshape(-1))
    # camera/image: the same frame and header as the capture's reply
    last_pixels, last_header = images[-1]
    assert last_pixels == shots[-1][0].tobytes()  # type: ignore[union-attr]
    assert json.loads(last_header) == shots[-1][1]


def test_a_bad_frame_is_answered_with_an_error_and_the_peer_serves_on(tmp_path: Path) -> None:
    write_images(tmp_path / "img", 2)
    (tmp_path / "img" / "f00b.png").write_bytes(b"garbage")
    with bus() as (session, cfg), serving(session, cfg, source("images", tmp_path / "img")):
        assert index_of(capture(session)[0]) == 0  # type: ignore[arg-type]
        pixels, reply = capture(session)
        assert pixels is None and reply["ok"] is False
        assert reply["error"]["code"] == "bad_frame" and "f00b.png" in reply["error"]["message"]
        pixels, header = capture(session)
        assert pixels is not None and index_of(pixels) == 1 and header["frame_id"] == 1


def test_a_folder_emptied_mid_run_is_camera_lost_until_it_is_filled(tmp_path: Path) -> None:
    folder, away = tmp_path / "img", tmp_path / "away"
    write_images(folder, 2)
    with bus() as (session, cfg), serving(session, cfg, source("images", folder)) as peer:
        assert index_of(capture(session)[0]) == 0  # type: ignore[arg-type]
        folder.rename(away)
        folder.mkdir()
        for _ in range(2):  # lost, and stays lost while the folder is empty
            pixels, reply = capture(session)
            assert pixels is None and reply["error"]["code"] == "camera_lost", reply
        assert peer.lost is not None
        folder.rmdir()
        away.rename(folder)
        assert index_of(until_served(session)) == 1
        assert peer.lost is None


def test_a_video_moved_away_mid_run_is_camera_lost_until_it_is_back(tmp_path: Path) -> None:
    video, away = tmp_path / "v.avi", tmp_path / "away.avi"
    write_video(video, 2)
    with bus() as (session, cfg), serving(session, cfg, source("video", video)):
        assert [index_of(capture(session)[0]) for _ in range(2)] == [0, 1]  # type: ignore[arg-type]
        shutil.move(video, away)
        pixels, reply = capture(session)
        assert pixels is None and reply["error"]["code"] == "camera_lost"
        assert "no such file" in reply["error"]["message"]
        shutil.move(away, video)
        assert index_of(until_served(session)) == 0


def test_eye_in_hand_the_header_has_the_flange_of_the_latest_robot_state(
        tmp_path: Path) -> None:
    write_images(tmp_path / "img", 1)
    tilted = np.eye(4)
    tilted[:3, :3] = Rotation.from_euler("xyz", [3.0, 0.2, 0.5]).as_matrix()
    tilted[:3, 3] = [0.1, -0.05, 0.4]
    tcp = pose7(tilted)
    with bus() as (session, cfg), \
            serving(session, cfg, source("images", tmp_path / "img"), fixed=False):
        pixels, reply = capture(session)
        assert pixels is None and reply["error"]["code"] == "no_robot_state"
        token = session.liveliness().declare_token(keys.alive(CELL, "driver"))
        state = {"stamp": 12.5, "q": [0.0] * 7, "qd": [0.0] * 7, "tcp": tcp,
                 "gripper": {"width": 0.08, "holding": False}, "mode": "idle"}
        pub = session.declare_publisher(keys.key(CELL, keys.ROBOT_STATE))
        deadline = time.monotonic() + 10
        while capture(session)[0] is None and time.monotonic() < deadline:
            pub.put(encode(state))  # until the camera has one
        pixels, header = capture(session)
        assert pixels is not None and header["stamp"] == 12.5
        expected = matrix(tcp) @ np.linalg.inv(flange_to_tcp(cfg))
        assert np.allclose(np.reshape(header["T_world_flange"], (4, 4)), expected, atol=1e-12)
        token.undeclare()
        deadline = time.monotonic() + 10
        while (reply := capture(session)[1]).get("ok", True) and time.monotonic() < deadline:
            pass
        assert reply["error"]["code"] == "no_robot_state"  # the driver gone, its pose too


def test_the_flange_is_the_tcp_moved_back_by_the_tcp_offset(robot: SimKuka,
                                                            cfg: CellConfig) -> None:
    """What the eye-in-hand camera relies on, checked on the sim's arm model at 5 poses."""
    rng = np.random.default_rng(0)
    back = np.linalg.inv(flange_to_tcp(cfg))
    for _ in range(5):
        q = rng.uniform(np.asarray(cfg.robot.min_position) / 2,
                        np.asarray(cfg.robot.max_position) / 2)
        kin = robot._require()
        flange, tcp = kin.fk(q, "flange"), kin.fk(q, "tcp")
        assert np.allclose(matrix(pose7(tcp)) @ back, flange, atol=1e-6)
        angle = math.degrees(np.arccos(np.clip((np.trace(flange[:3, :3].T @ tcp[:3, :3]) - 1)
                                               / 2, -1, 1)))
        assert angle < 1e-4


def test_on_mutual_tls_the_camera_role_serves_control(tmp_path: Path) -> None:
    make_certs(tmp_path / "certs")
    write_images(tmp_path / "img", 1)
    with bus(tmp_path / "certs") as (session, cfg), \
            serving(session, cfg, source("images", tmp_path / "img")):
        pixels, header = capture(session)
        assert pixels is not None and header["frame_id"] == 0


def test_a_second_camera_of_the_same_cell_refuses_to_start(tmp_path: Path) -> None:
    write_images(tmp_path / "img", 1)
    with bus() as (session, cfg), serving(session, cfg, source("images", tmp_path / "img")):
        endpoint = cfg.bus.listen[0]
        proc = subprocess.run(
            [sys.executable, "-m", "cell.cli", "camera", "--images", str(tmp_path / "img"),
             "--fixed-mount", "--set", f"cell.id={json.dumps(CELL)}",
             "--set", f"bus.listen=[{json.dumps(endpoint)}]",
             "--set", f"camera_driver.fixed_pose={json.dumps(FIXED)}"],
            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "cell: a camera for cell 'camtest' is already on the bus")
