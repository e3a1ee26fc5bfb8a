"""Camera calibration: Zhang intrinsics, eye-in-hand mount, table plane; saved as JSON.

The camera gives the flange pose of each frame and nothing else (DESIGN: intrinsics and
the mount come from calibration), so the cell calibrates with the robot: it looks at the
board from tilted views, keeps the views whose corners all lie on one flat board, and
solves Zhang's method and the hand-eye problem over them. Everything here is pure; the
moves and captures are the controller's (trees/calibrate.py), so the same rules serve
the cell and the `cell calibrate` command.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from cell.config import CellConfig
from cell.geometry import nominal_mount, pose7, tcp_for_camera
from cell.stations import Board, board
from cell.vision.camera import CameraModel, camera_from_flange

CALIBRATION_VERSION = 1
MIN_VIEWS = 15  # fewer good views leave the distortion and the hand-eye rotation loose
MAX_PLANAR_RESIDUAL_PX = 1.0  # a corner farther off the board's homography spoils a view
VIEW_DISTANCE = 0.30  # m from the camera to the board centre in every candidate view
MIN_IMAGE_PX = 15  # a smaller image shows no board (and breaks OpenCV's adaptive threshold)


class CalibrationError(ValueError):
    """A calibration that cannot be computed, read, or used with this camera."""


@dataclass
class Calibration:
    """What perception needs to map pixels to the world, with its quality figures."""

    K: list[float]
    dist: list[float]
    width: int
    height: int
    T_flange_camera: list[float]
    table_z: float
    rms_px: float
    views: int
    hand_eye_residual_mm: float
    date: str
    version: int = CALIBRATION_VERSION

    def camera(self, T_world_flange: np.ndarray) -> CameraModel:
        """The camera model of a frame taken at this flange pose."""
        return camera_from_flange(
            np.asarray(self.K).reshape(3, 3),
            np.asarray(self.dist),
            np.asarray(T_world_flange).reshape(4, 4),
            np.asarray(self.T_flange_camera).reshape(4, 4),
        )

    def check_fits(self, width: int, height: int) -> None:
        """Raise CalibrationError if frames of this size cannot use this calibration."""
        if (width, height) != (self.width, self.height):
            raise CalibrationError(
                f"calibration is for {self.width}x{self.height} frames, camera gives "
                f"{width}x{height}: run `cell calibrate` again"
            )

    def save(self, path: str | Path) -> None:
        """Write as JSON."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read and check a calibration JSON file."""
        try:
            data = json.loads(Path(path).read_text())
            cal = cls(**data)
        except FileNotFoundError as exc:
            raise CalibrationError(f"no calibration at {path}: run `cell calibrate`") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{path} is not a monopick calibration: {exc}") from exc
        if cal.version != CALIBRATION_VERSION:
            raise CalibrationError(f"{path}: calibration version {cal.version} is not supported")
        _check_fields(cal, path)
        return cal


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_fields(cal: Calibration, path: str | Path) -> None:
    """Every field of a loaded calibration, by name: types, shapes, finite, physical."""
    lists = {"K": (cal.K, 9), "T_flange_camera": (cal.T_flange_camera, 16), "dist": (cal.dist, 0)}
    for name, (values, n) in lists.items():
        if not isinstance(values, list) or (n and len(values) != n):
            raise CalibrationError(f"{path}: {name} must be a list of {n or 'some'} numbers")
        if not all(_number(v) for v in values):
            raise CalibrationError(f"{path}: {name} must hold finite numbers only")
    for name in ("table_z", "rms_px", "hand_eye_residual_mm"):
        if not _number(getattr(cal, name)):
            raise CalibrationError(f"{path}: {name} must be a finite number")
    for name in ("width", "height", "views"):
        value = getattr(cal, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise CalibrationError(f"{path}: {name} must be a positive integer")
    if not is_camera_matrix(np.asarray(cal.K, dtype=float).reshape(3, 3)):
        raise CalibrationError(f"{path}: K is not a camera matrix (fx, fy > 0, K[2][2] = 1)")
    if not is_rigid(np.asarray(cal.T_flange_camera, dtype=float).reshape(4, 4)):
        raise CalibrationError(f"{path}: T_flange_camera does not hold a rotation")


def is_camera_matrix(K: np.ndarray) -> bool:
    """A pinhole camera matrix: focal lengths > 0, K[2][2] = 1, invertible."""
    return bool(K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1.0
                and abs(np.linalg.det(K)) >= 1e-9)


def is_rigid(T: np.ndarray) -> bool:
    """A rigid transform: a rotation (orthonormal, det +1) and the last row 0 0 0 1."""
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0
                and np.allclose(T[3], [0, 0, 0, 1]))


def board_points(pattern: tuple[int, int], square: float) -> np.ndarray:
    """Inner-corner coordinates (N, 3) of a checkerboard in its own frame (z = 0)."""
    cols, rows = pattern
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32)
    return np.c_[grid * square, np.zeros(len(grid), np.float32)]


def find_corners(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 2) of a checkerboard, or None if not all are seen."""
    img = gray.astype(np.uint8)
    if min(img.shape[:2]) < MIN_IMAGE_PX:
        return None
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(img, pattern, flags=flags)
    if not ok:
        return None
    # the refinement window must stay inside the squares around a corner: a window that
    # reaches the next corners (foreshortened squares of tilted views) biases it
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = min(
        float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
        float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
    )
    half = int(np.clip(0.35 * spacing, 3, 7))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 60, 1e-4)
    corners = cv2.cornerSubPix(img, corners, (half, half), (-1, -1), criteria)
    return corners.reshape(-1, 2)


def planar_residual_px(corners: np.ndarray, pattern: tuple[int, int]) -> float:
    """Largest distance (px) of a corner from the best homography of the flat board.

    A view whose corners a shadow edge or an occluder dragged off shows up here; lens
    distortion of the small board adds only a little.
    """
    obj = board_points(pattern, 1.0)[:, :2]
    pts = np.asarray(corners, np.float64).reshape(-1, 2)
    H, _ = cv2.findHomography(obj, pts, 0)
    if H is None:
        return math.inf
    fit = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.linalg.norm(fit - pts, axis=1).max())


def _rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, :3], T[:3, 3:4]


def calibrate(
    corners: list[np.ndarray],
    flange_poses: list[np.ndarray],
    pattern: tuple[int, int],
    square: float,
    image_size: tuple[int, int],
    board_thickness: float = 0.0,
) -> Calibration:
    """Zhang's method for K and distortion, then hand-eye (eye-in-hand) and the table plane."""
    if len(corners) < 3 or len(corners) != len(flange_poses):
        raise CalibrationError(f"need >= 3 views with corners and flange poses, got {len(corners)}")
    obj = board_points(pattern, square)
    objs = [obj] * len(corners)
    imgs = [c.reshape(-1, 1, 2).astype(np.float32) for c in corners]
    # radial k1, k2 only: the decentring terms trade off against the principal point and
    # a small board does not pin them down
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        objs, imgs, image_size, None, None, flags=flags
    )
    R_g2b = [np.asarray(T)[:3, :3] for T in flange_poses]
    t_g2b = [np.asarray(T)[:3, 3] for T in flange_poses]
    R_t2c = [cv2.Rodrigues(r)[0] for r in rvecs]
    t_t2c = [np.asarray(t).reshape(3) for t in tvecs]
    R_c2g, t_c2g = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c, method=cv2.CALIB_HAND_EYE_PARK)
    T_fc = np.eye(4)
    T_fc[:3, :3], T_fc[:3, 3] = R_c2g, np.asarray(t_c2g).reshape(3)
    board_in_camera = []
    for R, t in zip(R_t2c, t_t2c, strict=True):
        T_cb = np.eye(4)
        T_cb[:3, :3], T_cb[:3, 3] = R, t
        board_in_camera.append(T_cb)
    residual, board_z = board_in_world(T_fc, flange_poses, board_in_camera, obj)
    table_z = board_z - board_thickness
    return Calibration(
        K=K.reshape(-1).tolist(),
        dist=np.asarray(dist).reshape(-1).tolist(),
        width=image_size[0],
        height=image_size[1],
        T_flange_camera=T_fc.reshape(-1).tolist(),
        table_z=table_z,
        rms_px=float(rms),
        views=len(corners),
        hand_eye_residual_mm=residual,
        date=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    )


def board_in_world(T_flange_camera: np.ndarray, world_flange: Sequence[np.ndarray],
                   board_in_camera: Sequence[np.ndarray], board: np.ndarray) -> tuple[float, float]:
    """How well a camera mount explains views of one fixed board: the spread of the board's
    origin in the world (mm, mean distance from the mean) and its plane's z (median of its
    points), from every view's flange pose and board pose in the camera."""
    boards = [np.asarray(T_wf) @ T_flange_camera @ np.asarray(T_cb)
              for T_wf, T_cb in zip(world_flange, board_in_camera, strict=True)]
    origins = np.array([B[:3, 3] for B in boards])
    residual = float(np.linalg.norm(origins - origins.mean(axis=0), axis=1).mean() * 1000)
    points = np.vstack([(B[:3, :3] @ board.T).T + B[:3, 3] for B in boards])
    return residual, float(np.median(points[:, 2]))


def view_poses(
    target: np.ndarray,
    count: int,
    distance: float,
    seed: int = 0,
    elevation_deg: tuple[float, float] = (40.0, 65.0),
    spread: float = 0.06,
) -> list[np.ndarray]:
    """Camera poses (4x4, OpenCV convention) looking at `target` from tilted directions."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        az = 2 * math.pi * k / count + rng.uniform(-0.2, 0.2)
        el = math.radians(rng.uniform(*elevation_deg))
        eye = target + distance * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        # aim beside the board so it lands in every part of the image (pins down distortion)
        aim = target + np.r_[rng.uniform(-spread, spread, 2), 0.0]
        z = aim - eye
        z /= np.linalg.norm(z)
        roll = rng.uniform(-0.4, 0.4)
        up = np.array([math.cos(az + math.pi / 2 + roll), math.sin(az + math.pi / 2 + roll), 0.0])
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.c_[x, y, z]
        T[:3, 3] = eye
        out.append(T)
    return out


def default_state_dir() -> Path:
    """Where calibration and trained models live unless config says otherwise."""
    return Path.cwd() / ".monopick"


def calibration_path(cfg: CellConfig, cell_id: str | None = None) -> Path:
    """The calibration file of a cell (`cell.id` by default).

    A `perception.calibration_path` with `{cell}` in it names one file per cell, for a
    worker that serves several cells with cameras of their own.
    """
    path = cfg.perception.calibration_path
    if not path:
        return default_state_dir() / "calibration.json"
    return Path(path.replace("{cell}", cell_id or cfg.cell.id))


def nominal_intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """The data-sheet K: square pixels, the principal point at the centre, the vertical FOV."""
    f = height / 2 / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def _handedness(grid: np.ndarray) -> float:
    """Sign of the image-plane turn from a corner grid's row direction to its column direction."""
    row = grid[0, -1] - grid[0, 0]
    col = grid[-1, 0] - grid[0, 0]
    return float(np.sign(row[0] * col[1] - row[1] * col[0]))


def orient_corners(
    found: np.ndarray, target: Board, T_world_camera: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Resolve the 180° ambiguity of a symmetric board: the same corner first in every view.

    OpenCV orders corners with one handedness in the image; the nominal corners seen from
    above may have the other, so they are mirrored row-wise first. Of `found` and its
    reversal the one nearest the nominal pixels (over all corners) is returned.
    """
    cols, rows = target.pattern
    T_cw = np.linalg.inv(T_world_camera)
    pts = np.asarray(target.corners) @ T_cw[:3, :3].T + T_cw[:3, 3]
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


# -- the view loop: which views a calibration uses ---------------------------------------------
Verdict = Literal["used", "unseen", "rejected"]


def judge_view(found: np.ndarray | None, pattern: tuple[int, int]) -> Verdict:
    """Whether a view's corners may go into the calibration.

    `unseen`: the whole board is not in the image; `rejected`: a corner lies off the flat
    board's homography (a shadow edge or an occluder dragged it).
    """
    if found is None:
        return "unseen"
    if planar_residual_px(found, pattern) > MAX_PLANAR_RESIDUAL_PX:
        return "rejected"
    return "used"


@dataclass
class ViewCollection:
    """One calibration run's views: candidates tried in order until `views` of them are good."""

    target: Board  # the board the views look at
    candidates: list[list[float]]  # TCP poses [7] that put the camera at each candidate view
    views: int  # good views wanted
    mount: np.ndarray  # nominal T_flange_camera (only to order the corners)
    K: np.ndarray  # nominal intrinsics (only to order the corners)
    image_size: tuple[int, int]
    corners: list[np.ndarray] = field(default_factory=list)
    flanges: list[np.ndarray] = field(default_factory=list)
    tally: dict[str, int] = field(
        default_factory=lambda: {"unreachable": 0, "unseen": 0, "rejected": 0}
    )
    tried: int = 0

    @property
    def done(self) -> bool:
        """Enough good views, or no candidate left."""
        return len(self.corners) >= self.views or self.tried >= len(self.candidates)

    def current(self) -> list[float]:
        """The TCP pose of the candidate to try now."""
        return self.candidates[self.tried]

    def skip(self) -> None:
        """The arm cannot reach the current candidate: on to the next."""
        self.tally["unreachable"] += 1
        self.tried += 1

    def add(self, gray: np.ndarray, T_world_flange: np.ndarray) -> Verdict:
        """Judge the current candidate's frame; keep its corners if they are good."""
        found = find_corners(gray, self.target.pattern)
        verdict = judge_view(found, self.target.pattern)
        self.tried += 1
        if found is None or verdict != "used":
            self.tally[verdict] += 1
            return verdict
        T_world_camera = T_world_flange @ self.mount
        self.corners.append(orient_corners(found, self.target, T_world_camera, self.K))
        self.flanges.append(T_world_flange)
        return verdict

    def summary(self) -> str:
        """What became of the candidates, in words."""
        t = self.tally
        return (
            f"{len(self.corners)} used, {t['unreachable']} unreachable, {t['unseen']} without "
            f"the whole board, {t['rejected']} with corners off the board plane "
            "(shadow or occlusion)"
        )

    def solve(self) -> Calibration:
        """Zhang + hand-eye over the good views; CalibrationError with too few of them."""
        if len(self.corners) < MIN_VIEWS:
            raise CalibrationError(
                f"only {len(self.corners)} views saw the whole board (need {MIN_VIEWS})"
            )
        t = self.target
        try:
            return calibrate(
                self.corners, self.flanges, t.pattern, t.square, self.image_size, t.thickness
            )
        except cv2.error as exc:
            raise CalibrationError(f"the views do not determine a calibration: {exc}") from exc


def plan_views(cfg: CellConfig, views: int, seed: int = 0) -> ViewCollection:
    """The candidate views of a calibration run: `views * 4` tilted looks at the board."""
    target = board(cfg)
    cam = cfg.camera
    poses = view_poses(np.asarray(target.centre), views * 4, distance=VIEW_DISTANCE, seed=seed)
    return ViewCollection(
        target=target,
        candidates=[pose7(tcp_for_camera(cfg, T)) for T in poses],
        views=views,
        mount=nominal_mount(cfg),
        K=nominal_intrinsics(cam.width, cam.height, cam.fov_deg),
        image_size=(cam.width, cam.height),
    )
