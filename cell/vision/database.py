"""The database approach of reference [10]: pre-made pellet views matched by their contours.

The paper (§1.1, §5) describes the earlier method of Tiwan et al. [10] only in outline:
pellets were "simulated before-hand" at discrete positions and discrete orientations, the
views stored in a database, and a contour-based method found the pellet's orientation by
matching against them, at the price of long online execution time and the memory of the
database. The step sizes and the exact contour distance of [10] are not given in the text
we have, so this baseline fixes them and says so:

Database. One entry per (position, state, yaw): positions are a square grid on the table
over the pick area (`position_step`, 10 mm by default), sleeping pellets at every yaw in
[0, π) with `yaw_step_deg` (2° by default, i.e. ≤ 1° quantisation error, under the paper's
1.67° mean error), and, when `standing` is set, one standing view per position. An entry
stores its view as the pellet's image contour: the projected cylinder silhouette
(`geometry.silhouettes`, the hull of both projected rims) resampled to `points` points
evenly spaced along its perimeter, plus the contour's area centroid. Views are projected
with the camera model rather than rendered by the sim: the silhouette is the only thing a
contour matcher looks at, projection gives it exactly (no segmentation or anti-aliasing
noise baked into the templates) and builds tens of thousands of views in seconds where
rendering would take one sim frame per view. The database is valid for the one camera
pose it was built for (the capture pose), as [10]'s was.

Matching (chamfer matching, Barrow et al. 1977 / Borgefors 1988, the contour template
matching of that era). Hu-moment matching (`cv2.matchShapes`) is not used: Hu moments are
invariant to rotation, so every yaw of a sleeping pellet would score the same. For a
segmented isolated region with contour C:

1. D = Euclidean distance transform of C's drawn outline (in a window around it).
2. Candidates are all states and yaws at the `neighbours` grid positions nearest to where
   C's centroid meets the table (`neighbours=None`: every entry of the database). Each
   template is translated so its centroid lands on C's centroid, which removes the grid's
   position quantisation; the grid position only selects the perspective of the view.
3. Forward score = mean of D (bilinear) over the template's points; points outside the
   window add their distance to it.
4. The best candidate of each state is rescored symmetrically, adding the mean distance
   of C's points to the template polygon, so that a small standing view lying inside a
   sleeping blob cannot win on the forward term alone. The lower score gives the state.

The result is the best entry's yaw (mod π, none for standing), its state, and its grid
position moved by the centroid offset on the pellet's centre plane. Lookup cost is
(candidates × points): it grows with the yaw resolution and the neighbourhood, and with
the whole database size for a full scan; memory is every stored array (`nbytes`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from cell.vision.camera import CameraModel
from cell.vision.geometry import axis_vector, polygon_centroid, silhouettes, wrap_pi
from cell.vision.pose import Detection, PelletSpec
from cell.vision.segmentation import Region

logger = logging.getLogger(__name__)

STATE_SLEEPING = 0
STATE_STANDING = 1
STATE_NAMES = ("sleeping", "standing")
BACKWARD_POINTS = 64  # observed contour points used by the symmetric rescoring
CHUNK_ENTRIES = 16_384  # candidates scored per batch (bounds the temporary arrays)


@dataclass(frozen=True)
class DatabaseMatch:
    """The best database entry for one contour."""

    state: str
    yaw: float | None  # world yaw in [0, π); None for standing
    position: np.ndarray  # (3,) pellet centre in the world
    pixel: np.ndarray  # (2,) the centre projected in the image
    score_px: float  # symmetric chamfer distance of the winner (px)
    position_index: int
    view_index: int
    compared: int  # templates scored


@dataclass
class ViewDatabase:
    """Pre-projected pellet contours at discrete positions, states and yaws for one camera."""

    cam: CameraModel
    spec: PelletSpec
    positions: np.ndarray  # (P, 2) grid positions (x, y) on the table
    yaws: np.ndarray  # (V,) yaw of each view (rad); NaN for the standing view
    states: np.ndarray  # (V,) int8 STATE_SLEEPING / STATE_STANDING
    contours: np.ndarray  # (P, V, M, 2) float32 resampled silhouette contours (px)
    centroids: np.ndarray  # (P, V, 2) float32 area centroids of the silhouettes (px)
    build_wall_s: float = 0.0
    build_cpu_s: float = 0.0

    @property
    def entries(self) -> int:
        """Number of stored views (positions × views per position)."""
        return int(self.contours.shape[0] * self.contours.shape[1])

    @property
    def nbytes(self) -> int:
        """Bytes of all stored arrays (the database's memory)."""
        arrays = (self.positions, self.yaws, self.states, self.contours, self.centroids)
        return int(sum(a.nbytes for a in arrays))

    def center_z(self, state: int) -> float:
        """Height of a pellet's centre above the table in a state."""
        return self.spec.length / 2 if state == STATE_STANDING else self.spec.diameter / 2

    def candidates(self, contour: np.ndarray, neighbours: int | None = 4) -> np.ndarray:
        """Indices of the grid positions searched for a contour (all of them for None)."""
        if neighbours is None or neighbours >= len(self.positions):
            return np.arange(len(self.positions))
        c = polygon_centroid(np.asarray(contour, np.float64))
        ground = self.cam.pixel_to_plane(c[None], self.spec.diameter / 2)[0, :2]
        d2 = ((self.positions - ground) ** 2).sum(axis=1)
        return np.argpartition(d2, neighbours - 1)[:neighbours]

    def match(self, contour: np.ndarray, neighbours: int | None = 4) -> DatabaseMatch:
        """The entry whose contour best matches an observed image contour (N, 2)."""
        obs = np.asarray(contour, np.float64).reshape(-1, 2)
        c_obs = polygon_centroid(obs)
        dt, origin = outline_distance(obs, margin=self._margin())
        pos_idx = self.candidates(obs, neighbours)
        forward = np.empty((len(pos_idx), self.contours.shape[1]), np.float64)
        step = max(1, CHUNK_ENTRIES // self.contours.shape[1])
        for k in range(0, len(pos_idx), step):
            sel = pos_idx[k : k + step]
            shift = (c_obs - self.centroids[sel]).astype(np.float32)  # (p, V, 2)
            pts = self.contours[sel] + shift[:, :, None, :] - origin.astype(np.float32)
            forward[k : k + step] = sample_distance(dt, pts).mean(axis=-1)
        best: tuple[float, int, int] | None = None
        back_pts = resample_closed(obs, BACKWARD_POINTS)
        for state in np.unique(self.states):
            cols = np.flatnonzero(self.states == state)
            sub = forward[:, cols]
            i, j = np.unravel_index(int(np.argmin(sub)), sub.shape)
            p, v = int(pos_idx[i]), int(cols[j])
            template = self.contours[p, v].astype(np.float64) + (c_obs - self.centroids[p, v])
            score = 0.5 * (float(sub[i, j]) + float(point_polygon_distance(back_pts,
                                                                           template).mean()))
            if best is None or score < best[0]:
                best = (score, p, v)
        assert best is not None
        score, p, v = best
        state = int(self.states[v])
        z = self.center_z(state)
        a, b = self.cam.pixel_to_plane(np.vstack([self.centroids[p, v], c_obs]), z)
        position = np.r_[self.positions[p] + (b - a)[:2], z]
        yaw = None if state == STATE_STANDING else wrap_pi(float(self.yaws[v]))
        return DatabaseMatch(STATE_NAMES[state], yaw, position,
                             self.cam.project(position[None])[0], score, p, v, forward.size)

    def _margin(self) -> int:
        """Window margin (px) around a contour: a template turned across it still fits."""
        f_px = self.cam.focal() / max(self.cam.center[2] - self.spec.diameter / 2, 1e-6)
        return int(math.ceil(0.6 * self.spec.length * f_px)) + 4


def resample_closed(poly: np.ndarray, n: int) -> np.ndarray:
    """`n` points (n, 2) evenly spaced along the perimeter of a closed polygon."""
    p = np.asarray(poly, np.float64).reshape(-1, 2)
    if len(p) == 1:
        return np.repeat(p, n, axis=0)
    closed = np.vstack([p, p[:1]])
    seg = np.hypot(*np.diff(closed, axis=0).T)
    cum = np.r_[0.0, np.cumsum(seg)]
    if cum[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    s = np.arange(n) * (cum[-1] / n)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = ((s - cum[k]) / np.maximum(seg[k], 1e-12))[:, None]
    return closed[k] * (1 - t) + closed[k + 1] * t


def outline_distance(contour: np.ndarray, margin: int) -> tuple[np.ndarray, np.ndarray]:
    """Distance transform (px, float32) of a contour's outline in a window, and its origin."""
    c = np.asarray(contour, np.float64).reshape(-1, 2)
    origin = np.floor(c.min(axis=0)) - margin
    size = (np.ceil(c.max(axis=0)) - origin + margin + 1).astype(int)
    img = np.full((size[1], size[0]), 255, np.uint8)
    pts = np.round(c - origin).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], True, 0, thickness=1)
    return cv2.distanceTransform(img, cv2.DIST_L2, cv2.DIST_MASK_PRECISE), origin


def sample_distance(dt: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a distance image at points (..., 2); outside adds the overshoot."""
    h, w = dt.shape
    x = np.clip(pts[..., 0], 0, w - 1.001)
    y = np.clip(pts[..., 1], 0, h - 1.001)
    over = np.hypot(pts[..., 0] - x, pts[..., 1] - y)
    x0, y0 = x.astype(np.int32), y.astype(np.int32)
    fx, fy = x - x0, y - y0
    d00, d01 = dt[y0, x0], dt[y0, x0 + 1]
    d10, d11 = dt[y0 + 1, x0], dt[y0 + 1, x0 + 1]
    top = d00 + (d01 - d00) * fx
    bottom = d10 + (d11 - d10) * fx
    return top + (bottom - top) * fy + over


def point_polygon_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (N,) of points (N, 2) to the edges of a closed polygon (M, 2)."""
    a = np.asarray(poly, np.float64)
    b = np.roll(a, -1, axis=0)
    ab = b - a
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    d = ap - t[..., None] * ab[None, :, :]
    return np.sqrt((d * d).sum(-1)).min(axis=1)


def grid_positions(size: float, step: float, center: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """A square grid (P, 2) of table positions `step` apart covering a `size`-wide area."""
    n = int(math.floor(size / step + 1e-9)) + 1
    offs = (np.arange(n) - (n - 1) / 2) * step
    gx, gy = np.meshgrid(offs + center[0], offs + center[1], indexing="ij")
    return np.c_[gx.ravel(), gy.ravel()]


def build_database(
    cam: CameraModel,
    spec: PelletSpec,
    area_size: float,
    center: Sequence[float] = (0.0, 0.0),
    position_step: float = 0.01,
    yaw_step_deg: float = 2.0,
    standing: bool = True,
    points: int = 32,
) -> ViewDatabase:
    """Project every (grid position, yaw) sleeping view, and standing views, for one camera."""
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    positions = grid_positions(area_size, position_step, center)
    yaws = np.radians(np.arange(0.0, 180.0 - 1e-9, yaw_step_deg))
    view_yaws = np.r_[yaws, [np.nan]] if standing else yaws
    states = np.r_[np.full(len(yaws), STATE_SLEEPING), [STATE_STANDING] * standing]
    axes = [axis_vector(float(y), 0.0) for y in yaws] + [np.array([0.0, 0.0, 1.0])] * standing
    n_pos, n_view = len(positions), len(view_yaws)
    contours = np.empty((n_pos, n_view, points, 2), np.float32)
    centroids = np.empty((n_pos, n_view, 2), np.float32)
    z = np.array([spec.diameter / 2 if s == STATE_SLEEPING else spec.length / 2 for s in states])
    for v, axis in enumerate(axes):
        centres = np.c_[positions, np.full(n_pos, z[v])]
        polys = silhouettes(cam, centres, np.tile(axis, (n_pos, 1)), spec.diameter, spec.length)
        for p, poly in enumerate(polys):
            contours[p, v] = resample_closed(poly, points)
            centroids[p, v] = polygon_centroid(poly)
    db = ViewDatabase(cam, spec, positions, view_yaws, states.astype(np.int8), contours,
                      centroids, time.perf_counter() - t_wall, time.process_time() - t_cpu)
    logger.info("view database: %d positions x %d views = %d entries, %.1f MB, built in %.2f s",
                n_pos, n_view, db.entries, db.nbytes / 1e6, db.build_wall_s)
    return db


def database_pose(db: ViewDatabase, region: Region, neighbours: int | None = 4) -> Detection:
    """A Detection (method "database") of an isolated region from its best database entry."""
    m = db.match(region.contour, neighbours)
    inclination = math.pi / 2 if m.state == "standing" else 0.0
    return Detection(m.state, (float(m.pixel[0]), float(m.pixel[1])),
                     (float(m.position[0]), float(m.position[1]), float(m.position[2])),
                     m.yaw, inclination, False, "database", 1.0 / (1.0 + m.score_px))
