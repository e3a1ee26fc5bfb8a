"""Zhang's calibration from a folder of photos of a printed pattern (paper §3.1).

The cell's own calibration moves the arm and shoots a rendered checkerboard; a real
camera is calibrated the way the paper did it, from photos of a real pattern taken by
hand: a chessboard (inner corners, refined to sub-pixel), a symmetric circle grid or an
asymmetric one. Every photo is judged on its own (pattern found, its reprojection error,
its sharpness), the ones without the pattern are listed and left out, and the result
says how well the views cover the image: a lens's distortion is pinned down only where
the pattern has been, and the image corners are where it is largest.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cell.vision.calibration import CalibrationError, board_in_world

PATTERNS = ("chessboard", "circles", "acircles")
COVERAGE_CELLS = 8  # the image is cut into this many cells a side to judge coverage
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def pattern_points(kind: str, grid: tuple[int, int], spacing: float) -> np.ndarray:
    """The pattern's points (N, 3) in its own plane, in the order OpenCV finds them.

    `grid` is (columns, rows): inner corners of a chessboard, circles of a grid. In an
    asymmetric grid every other row is shifted by one spacing (row i, column j at
    ((2j + i mod 2) s, i s)).
    """
    cols, rows = grid
    if kind == "acircles":
        pts = [((2 * j + i % 2) * spacing, i * spacing) for i in range(rows) for j in range(cols)]
    else:
        pts = [(j * spacing, i * spacing) for i in range(rows) for j in range(cols)]
    return np.array([[x, y, 0.0] for x, y in pts], np.float32)


def find_pattern(gray: np.ndarray, kind: str, grid: tuple[int, int]) -> np.ndarray | None:
    """The pattern's image points (N, 2), or None where it is not found whole."""
    if kind == "chessboard":
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, found = cv2.findChessboardCorners(gray, grid, flags=flags)
        if not ok:
            return None
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
        found = cv2.cornerSubPix(gray, found, (11, 11), (-1, -1), criteria)
    else:
        flags = cv2.CALIB_CB_ASYMMETRIC_GRID if kind == "acircles" else cv2.CALIB_CB_SYMMETRIC_GRID
        ok, found = cv2.findCirclesGrid(gray, grid, flags=flags)
        if not ok:
            return None
    return np.asarray(found, np.float32).reshape(-1, 2)


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian: low for a blurred photo (compare views of one camera)."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def coverage(points: Sequence[np.ndarray], size: tuple[int, int],
             cells: int = COVERAGE_CELLS) -> tuple[float, list[bool]]:
    """Share of the image's cells inside some view's pattern, and whether each image
    corner's cell is (top left, top right, bottom left, bottom right)."""
    w, h = size
    covered = np.zeros((cells, cells), bool)
    centres = [((i + 0.5) * w / cells, (k + 0.5) * h / cells)
               for k in range(cells) for i in range(cells)]
    for pts in points:
        hull = cv2.convexHull(np.asarray(pts, np.float32))
        for n, (u, v) in enumerate(centres):
            if not covered.flat[n] and cv2.pointPolygonTest(hull, (u, v), False) >= 0:
                covered.flat[n] = True
    corners = [bool(covered[0, 0]), bool(covered[0, -1]), bool(covered[-1, 0]),
               bool(covered[-1, -1])]
    return float(covered.mean()), corners


@dataclass
class ViewReport:
    """One photo: the pattern found or not, its reprojection error, its sharpness."""

    file: str
    found: bool
    error_px: float | None = None
    sharpness: float | None = None


@dataclass
class PhotoCalibration:
    """Intrinsics from photos, with their standard deviations and every view's figures."""

    K: list[float]
    dist: list[float]
    width: int
    height: int
    rms_px: float
    std_fx_fy_cx_cy: list[float]
    std_dist: list[float]
    coverage: float
    corners_covered: list[bool]
    views: list[ViewReport] = field(default_factory=list)
    pattern: str = ""
    grid: list[int] = field(default_factory=list)
    spacing_m: float = 0.0
    cpu_s: float = 0.0
    board_in_camera: dict[str, list[float]] = field(default_factory=dict)  # per found view

    @property
    def used(self) -> int:
        """Views the calibration used (the pattern found)."""
        return sum(v.found for v in self.views)

    def to_json(self) -> dict[str, object]:
        """Plain data (the intrinsics file)."""
        return asdict(self)


def image_files(folder: Path) -> list[Path]:
    """The photos of a folder, by name; a one-line error when there is none."""
    if not folder.is_dir():
        raise CalibrationError(f"--images {folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationError(f"--images {folder}: no photos ({', '.join(IMAGE_SUFFIXES)})")
    return files


def calibrate_photos(files: Sequence[Path], kind: str, grid: tuple[int, int],
                     spacing: float) -> PhotoCalibration:
    """Zhang's calibration (cv2.calibrateCameraExtended, k1 k2 p1 p2 k3) from photos."""
    if kind not in PATTERNS:
        raise CalibrationError(f"--pattern {kind!r}: expected one of {', '.join(PATTERNS)}")
    if min(grid) < 2 or spacing <= 0:
        raise CalibrationError("--grid needs at least 2x2 and --spacing a positive length")
    t0 = time.process_time()
    obj = pattern_points(kind, grid, spacing)
    views: list[ViewReport] = []
    found: list[np.ndarray] = []
    size: tuple[int, int] | None = None
    for path in files:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            views.append(ViewReport(path.name, False))
            continue
        here = (gray.shape[1], gray.shape[0])
        if size is not None and here != size:
            raise CalibrationError(f"{path.name}: {here[0]}x{here[1]}, the others are "
                                   f"{size[0]}x{size[1]}: one camera, one size")
        size = here
        pts = find_pattern(gray, kind, grid)
        views.append(ViewReport(path.name, pts is not None, None, round(sharpness(gray), 1)))
        if pts is not None:
            found.append(pts)
    if size is None or len(found) < 3:
        raise CalibrationError(f"the {kind} {grid[0]}x{grid[1]} was found in {len(found)} of "
                               f"{len(files)} photos: at least 3 are needed")
    rms, K, dist, rvecs, tvecs, std_intr, _, per_view = cv2.calibrateCameraExtended(
        [obj] * len(found), [p.reshape(-1, 1, 2) for p in found], size,
        np.eye(3), np.zeros(5))  # no guess: both are computed (no USE_INTRINSIC_GUESS)
    errors = iter(np.asarray(per_view).ravel().tolist())
    for v in views:
        if v.found:
            v.error_px = round(float(next(errors)), 4)
    share, corners = coverage(found, size)
    std = np.asarray(std_intr).ravel()
    boards = {}
    for v, r, t in zip([v for v in views if v.found], rvecs, tvecs, strict=True):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cv2.Rodrigues(np.asarray(r))[0], np.asarray(t).reshape(3)
        boards[v.file] = T.ravel().tolist()
    return PhotoCalibration(
        K=np.asarray(K).ravel().tolist(), dist=np.asarray(dist).ravel().tolist(),
        width=size[0], height=size[1], rms_px=float(rms),
        std_fx_fy_cx_cy=std[:4].tolist(), std_dist=std[4:9].tolist(),
        coverage=share, corners_covered=corners, views=views, pattern=kind,
        grid=list(grid), spacing_m=spacing, cpu_s=time.process_time() - t0,
        board_in_camera=boards)


def straightness_px(points: np.ndarray, kind: str, grid: tuple[int, int]) -> float:
    """Mean distance (px) of a pattern's points from the straight line through their row
    or column (what lens distortion bends): 0 for a pinhole camera without noise.

    The lines are those of the pattern's own plane: rows of `cols` points, and columns
    (in an asymmetric grid, every other row's points of one column).
    """
    cols, rows = grid
    a = np.asarray(points, np.float64).reshape(rows, cols, 2)
    step = 2 if kind == "acircles" else 1
    lines = [a[r] for r in range(rows)]
    lines += [a[start::step, j] for j in range(cols) for start in range(step)]
    residuals: list[float] = []
    for line in lines:
        if len(line) < 3:
            continue
        centred = line - line.mean(axis=0)
        normal = np.linalg.svd(centred)[2][-1]
        residuals.extend(np.abs(centred @ normal).tolist())
    return float(np.mean(residuals))


HAND_EYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


@dataclass
class HandEye:
    """One hand-eye method's camera mount on the flange, and how well it explains the views."""

    method: str
    T_flange_camera: list[float]
    residual_mm: float  # spread of the board's origin in the world over the views
    table_z: float  # the board's plane in the world (median of its points' z)


def hand_eye(board_in_camera: Sequence[np.ndarray], world_flange: Sequence[np.ndarray],
             board: np.ndarray) -> list[HandEye]:
    """The eye-in-hand mount by Tsai, Park and Daniilidis (cv2.calibrateHandEye), each with
    its residual: a fixed board must come out at one place in the world from every view."""
    if len(board_in_camera) != len(world_flange) or len(world_flange) < 3:
        raise CalibrationError(f"hand-eye needs 3 or more pairs of a flange pose and a view "
                               f"of the pattern; got {len(world_flange)} poses for "
                               f"{len(board_in_camera)} views")
    R_g2b = [np.asarray(T)[:3, :3] for T in world_flange]
    t_g2b = [np.asarray(T)[:3, 3] for T in world_flange]
    R_t2c = [np.asarray(T)[:3, :3] for T in board_in_camera]
    t_t2c = [np.asarray(T)[:3, 3] for T in board_in_camera]
    out = []
    for name, method in HAND_EYE_METHODS.items():
        R, t = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c, method=method)
        T_fc = np.eye(4)
        T_fc[:3, :3], T_fc[:3, 3] = R, np.asarray(t).reshape(3)
        residual, table_z = board_in_world(T_fc, world_flange, board_in_camera, board)
        out.append(HandEye(name, T_fc.ravel().tolist(), residual, table_z))
    return out
