"""`cell calibrate`: the robot views the checkerboard from tilted poses; Zhang + hand-eye."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from cell.bus import keys
from cell.bus.client import request, request_json, wait_alive
from cell.bus.codec import BusError, decode_object
from cell.bus.session import open_session
from cell.config import CellConfig
from cell.vision.calibration import (
    Calibration,
    CalibrationError,
    calibrate,
    find_corners,
    view_poses,
)
from cell.vision.segmentation import to_gray

logger = logging.getLogger(__name__)

MIN_VIEWS = 15


@dataclass(frozen=True)
class Target:
    """The calibration checkerboard as the cell layout gives it (not ground truth)."""

    center: np.ndarray
    pattern: tuple[int, int]
    square: float
    thickness: float
    corners: np.ndarray  # (N, 3) nominal world positions of the inner corners, OpenCV order


def target_from_config(cfg: CellConfig) -> Target:
    """Where the board lies and what it looks like, from the cell layout."""
    x, y = cfg.sim.layout.checkerboard
    b = cfg.perception.board
    yaw = math.radians(b.yaw_deg)
    ex = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    ey = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    center = np.array([x, y, b.thickness])
    origin = center - ((b.cols - 1) / 2 * ex + (b.rows - 1) / 2 * ey) * b.square
    corners = np.array(
        [origin + (i * ex + j * ey) * b.square for j in range(b.rows) for i in range(b.cols)]
    )
    return Target(center, (b.cols, b.rows), b.square, b.thickness, corners)


def orient_corners(
    found: np.ndarray, target: Target, T_world_camera: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Resolve the 180° ambiguity of a symmetric board: corner 0 nearest its nominal pixel."""
    T_cw = np.linalg.inv(T_world_camera)
    pts = target.corners[[0, -1]] @ T_cw[:3, :3].T + T_cw[:3, 3]
    px = (pts[:, :2] / pts[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    if np.linalg.norm(found[0] - px[0]) > np.linalg.norm(found[0] - px[1]):
        return found[::-1].copy()
    return found


def _rpy(rpy: list[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def nominal_mount(cfg: CellConfig) -> np.ndarray:
    """The camera mount from the drawing (config): used only to aim the views."""
    T = np.eye(4)
    T[:3, :3] = _rpy(cfg.camera.mount_rpy)
    T[:3, 3] = cfg.camera.mount_xyz
    return T


def tcp_for_camera(cfg: CellConfig, T_world_camera: np.ndarray) -> np.ndarray:
    """TCP pose that puts the (nominal) camera at a camera pose."""
    T_ft = np.eye(4)
    T_ft[2, 3] = cfg.robot.tcp_offset
    return T_world_camera @ np.linalg.inv(nominal_mount(cfg)) @ T_ft


def _pose7(T: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [*T[:3, 3].tolist(), *Rotation.from_matrix(T[:3, :3]).as_quat().tolist()]


def capture(session: zenoh.Session, cell_id: str, timeout: float = 10.0) -> tuple[np.ndarray, dict]:
    """One frame: rgb (H, W, 3) and its FrameHeader."""
    raw = request(session, keys.key(cell_id, keys.CAMERA_CAPTURE), timeout=timeout)
    header = decode_object(raw.attachment)
    rgb = np.frombuffer(raw.payload, np.uint8).reshape(header["height"], header["width"], 3)
    return rgb, header


def run_calibration(
    session: zenoh.Session, cfg: CellConfig, views: int = 30, seed: int = 0, timeout: float = 60.0
) -> Calibration:
    """Move, capture and calibrate; raises CalibrationError with too few good views."""
    cid = cfg.cell.id
    target = target_from_config(cfg)
    corners: list[np.ndarray] = []
    flanges: list[np.ndarray] = []
    skipped = unseen = 0
    size = (cfg.camera.width, cfg.camera.height)
    f = cfg.camera.height / 2 / math.tan(math.radians(cfg.camera.fov_deg) / 2)
    K_nominal = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1.0]])  # data sheet
    candidates = view_poses(target.center, views * 4, distance=0.30, seed=seed)
    for T_cam in candidates:
        if len(corners) >= views:
            break
        reply = request_json(
            session,
            keys.key(cid, keys.ROBOT_MOVE),
            {"pose": _pose7(tcp_for_camera(cfg, T_cam))},
            timeout=timeout,
        )
        if not reply.get("ok"):
            logger.debug("view skipped: %s", reply.get("error"))
            skipped += 1
            continue
        rgb, header = capture(session, cid)
        found = find_corners(to_gray(rgb), target.pattern)
        if found is None:
            unseen += 1
            continue
        T_wf = np.asarray(header["T_world_flange"]).reshape(4, 4)
        corners.append(orient_corners(found, target, T_wf @ nominal_mount(cfg), K_nominal))
        flanges.append(T_wf)
    request_json(
        session, keys.key(cid, keys.ROBOT_MOVE), {"joints": cfg.robot.home}, timeout=timeout
    )
    logger.info(
        "calibration views: %d used, %d unreachable, %d without the whole board",
        len(corners),
        skipped,
        unseen,
    )
    if len(corners) < MIN_VIEWS:
        raise CalibrationError(f"only {len(corners)} views saw the whole board (need {MIN_VIEWS})")
    return calibrate(corners, flanges, target.pattern, target.square, size, target.thickness)


def main(cfg: CellConfig, out: str | None = None, views: int = 30) -> int:
    """Calibrate the cell's camera over the bus and save the result."""
    from cell.perception import calibration_path

    path = Path(out) if out else calibration_path(cfg)
    with open_session(cfg.bus, listen=False) as session:
        if not wait_alive(session, keys.alive(cfg.cell.id, "driver"), timeout=30):
            logger.error("no robot driver on the bus (cell/%s/alive/driver)", cfg.cell.id)
            return 1
        try:
            cal = run_calibration(session, cfg, views)
        except (CalibrationError, BusError) as exc:
            logger.error("calibration failed: %s", exc)
            return 1
    cal.save(path)
    fx, fy = cal.K[0], cal.K[4]
    logger.info(
        "saved %s: %d views, rms %.3f px, fx %.1f fy %.1f, hand-eye residual %.2f mm",
        path,
        cal.views,
        cal.rms_px,
        fx,
        fy,
        cal.hand_eye_residual_mm,
    )
    return 0
