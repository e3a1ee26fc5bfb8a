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
from cell.geometry import nominal_mount, pose7, tcp_for_camera
from cell.vision.calibration import (
    Calibration,
    CalibrationError,
    calibrate,
    find_corners,
    planar_residual_px,
    view_poses,
)
from cell.vision.segmentation import to_gray

logger = logging.getLogger(__name__)

MIN_VIEWS = 15
MAX_PLANAR_RESIDUAL_PX = 1.0  # a corner farther off the board's homography spoils a view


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
    x, y = cfg.layout.checkerboard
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


def _handedness(grid: np.ndarray) -> float:
    """Sign of the image-plane turn from a corner grid's row direction to its column direction."""
    row = grid[0, -1] - grid[0, 0]
    col = grid[-1, 0] - grid[0, 0]
    return float(np.sign(row[0] * col[1] - row[1] * col[0]))


def orient_corners(
    found: np.ndarray, target: Target, T_world_camera: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Resolve the 180° ambiguity of a symmetric board: the same corner first in every view.

    OpenCV orders corners with one handedness in the image; the nominal corners seen from
    above may have the other, so they are mirrored row-wise first. Of `found` and its
    reversal the one nearest the nominal pixels (over all corners) is returned.
    """
    cols, rows = target.pattern
    T_cw = np.linalg.inv(T_world_camera)
    pts = target.corners @ T_cw[:3, :3].T + T_cw[:3, 3]
    px = ((pts[:, :2] / pts[:, 2:3]) @ K[:2, :2].T + K[:2, 2]).reshape(rows, cols, 2)
    if _handedness(px) != _handedness(np.asarray(found).reshape(rows, cols, 2)):
        px = px[::-1]
    nominal = px.reshape(-1, 2)
    reverse = found[::-1]
    if np.linalg.norm(found - nominal, axis=1).sum() > np.linalg.norm(
        reverse - nominal, axis=1
    ).sum():
        return reverse.copy()
    return found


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
    skipped = unseen = rejected = 0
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
            {"pose": pose7(tcp_for_camera(cfg, T_cam))},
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
        residual = planar_residual_px(found, target.pattern)
        if residual > MAX_PLANAR_RESIDUAL_PX:
            logger.debug("view rejected: corners %.2f px off a flat board", residual)
            rejected += 1
            continue
        T_wf = np.asarray(header["T_world_flange"]).reshape(4, 4)
        corners.append(orient_corners(found, target, T_wf @ nominal_mount(cfg), K_nominal))
        flanges.append(T_wf)
    request_json(
        session, keys.key(cid, keys.ROBOT_MOVE), {"joints": cfg.robot.home}, timeout=timeout
    )
    logger.info(
        "calibration views: %d used, %d unreachable, %d without the whole board, "
        "%d with corners off the board plane (shadow or occlusion)",
        len(corners),
        skipped,
        unseen,
        rejected,
    )
    if len(corners) < MIN_VIEWS:
        raise CalibrationError(f"only {len(corners)} views saw the whole board (need {MIN_VIEWS})")
    return calibrate(corners, flanges, target.pattern, target.square, size, target.thickness)


def main(cfg: CellConfig, out: str | None = None, views: int = 30) -> int:
    """Calibrate the cell's camera over the bus and save the result."""
    from cell.workers.perception import calibration_path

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
