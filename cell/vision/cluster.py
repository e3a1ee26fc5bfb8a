"""Hypotheses of the cluster heuristic and the geometry that proposes them (Algorithm 2).

The data a search step works on (`EdgeEnd`, `PoseHypothesis`) and pure functions on
points, segments and polygons: the extreme of an outline in a strip, segment distances,
laying a polygon on an outline, and registering a lying pellet to a polygon edge in the
world (`register_to_edge`, the paper's two-stage centre). The search itself is
`cell.vision.cluster_search`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from cell.vision.camera import CameraModel
from cell.vision.geometry import edge_lines
from cell.vision.pose import PelletSpec


@dataclass
class EdgeEnd:
    """One end of a polygon edge: where a pellet along it ends (crop pixels).

    `tip` is on the edge line, `d` the unit direction along the edge into the pellet, `n`
    the unit normal into the blob; `blob` marks the blob pixels of the end region (from
    just beyond the tip to a radius inside, a diameter wide), `pixels` counts them.
    """

    tip: np.ndarray
    d: np.ndarray
    n: np.ndarray
    blob: np.ndarray  # the end region's blob pixels, a sub-image of the crop at `origin`
    origin: tuple[int, int]
    pixels: int
    key: tuple[object, ...] = ()  # the rounded tip, d and n: equal ends share registrations


@dataclass
class PoseHypothesis:
    """A pellet proposed by a polygon edge or a Hough circle, with how well it explains the blob.

    `axis` points from the edge's anchor end to its far end (for a standing pellet: +z);
    `rise_yaw` is the direction the axis rises (slant only).
    """

    state: str  # standing | lying
    center: np.ndarray
    axis: np.ndarray
    inclination: float = 0.0
    rise_yaw: float | None = None
    gain: float = -math.inf
    inside: float = 0.0  # share of the predicted silhouette inside the blob
    away: bool = True  # the axis rises away from the edge's end (lying pellets)
    end: EdgeEnd | None = None  # the edge end it was registered to


def strip_extreme(
    points: np.ndarray,
    origin: np.ndarray,
    d: np.ndarray,
    n: np.ndarray,
    across: tuple[float, float],
    window: tuple[float, float] = (-math.inf, math.inf),
) -> float | None:
    """Smallest coordinate along `d` of the points whose coordinate along `n` is in `across`.

    Coordinates are measured from `origin`; only points whose coordinate along `d` lies in
    `window` count. None when no point is in the strip.
    """
    rel = np.asarray(points, np.float64) - origin
    t, s = rel @ d, rel @ n
    sel = (s >= across[0]) & (s <= across[1]) & (t >= window[0]) & (t <= window[1])
    return float(t[sel].min()) if np.any(sel) else None


def strip_extremes(
    points: np.ndarray,
    origins: np.ndarray,
    d: np.ndarray,
    n: np.ndarray,
    across: tuple[float, float],
    windows: np.ndarray,
) -> np.ndarray:
    """`strip_extreme` of many strips (E, 2 each) at once: (E,), NaN where a strip is empty.

    `windows` (E, 2) bound each strip's coordinate along its `d`. One stacked product for
    all strips (the same figures as one `strip_extreme` each).
    """
    rel = np.asarray(points, np.float64)[None] - np.asarray(origins, np.float64)[:, None]
    t = np.matmul(rel, np.asarray(d, np.float64)[:, :, None])[..., 0]
    s = np.matmul(rel, np.asarray(n, np.float64)[:, :, None])[..., 0]
    sel = (s >= across[0]) & (s <= across[1])
    sel &= (t >= windows[:, :1]) & (t <= windows[:, 1:])
    return np.where(sel.any(axis=1), np.where(sel, t, np.inf).min(axis=1), np.nan)


def segment_distance(
    p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest distances between segments p0p1 (N, 3) and one segment q0q1 (3,).

    Returns (distance, s, t), each (N,): the closest points are p0 + s·(p1 − p0) and
    q0 + t·(q1 − q0), s and t in [0, 1] (after Ericson, Real-Time Collision Detection,
    §5.1.9; segments of non-zero length).
    """
    p0, p1 = np.atleast_2d(p0), np.atleast_2d(p1)
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = (d1 * d1).sum(axis=1), float(d2 @ d2), r @ d2
    c, b = (d1 * r).sum(axis=1), d1 @ d2
    denom = a * e - b * b
    s = np.where(denom > 1e-18, _unit((b * f - c * e) / np.maximum(denom, 1e-18)), 0.0)
    t = (b * s + f) / e
    s = np.where(t < 0, _unit(-c / a), np.where(t > 1, _unit((b - c) / a), s))
    t = _unit(t)
    gap = p0 + d1 * s[:, None] - (q0 + d2 * t[:, None])
    return np.sqrt((gap * gap).sum(axis=1)), s, t  # np.linalg.norm's figures


def _unit(x: np.ndarray) -> np.ndarray:
    """np.clip(x, 0, 1) by two ufuncs (np.clip's wrapper costs more than the work here)."""
    return np.minimum(np.maximum(x, 0.0), 1.0)


def align_to_outline(
    poly: np.ndarray, outline: np.ndarray, near: float
) -> np.ndarray | None:
    """Translation (2,) that best lays a convex polygon's boundary on outline points.

    Outline points within `near` pixels of the boundary count, each by its signed distance
    to the nearest edge line, along that edge's normal (least squares, point to line).
    None when the points do not fix both directions (fewer than 8, or all along one line).
    """
    (x0, y0), (x1, y1) = (poly.min(axis=0) - near).tolist(), (poly.max(axis=0) + near).tolist()
    x, y = outline[:, 0], outline[:, 1]
    outline = outline[(x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)]
    if len(outline) < 8:
        return None
    nrm, off = edge_lines([np.asarray(poly, np.float64)])
    d = outline.astype(np.float64) @ nrm[0].T - off[0]
    edge = d.argmax(axis=1)
    res = d[np.arange(len(outline)), edge]
    keep = np.abs(res) < near
    if np.count_nonzero(keep) < 8:
        return None
    nn = nrm[0][edge[keep]]
    A = nn.T @ nn
    if np.linalg.eigvalsh(A)[0] < 0.025 * len(nn):  # the normals must span both directions
        return None
    return np.asarray(np.linalg.solve(A, nn.T @ res[keep]), np.float64)


def densify(poly: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Points along a closed polygon's edges, at most `step` apart."""
    p = np.asarray(poly, np.float64)
    q = np.roll(p, -1, axis=0)
    k = np.maximum(np.ceil(np.hypot(*(q - p).T) / step).astype(int), 1)
    i = np.repeat(np.arange(len(p)), k)
    f = (np.arange(len(i)) - (np.cumsum(k) - k)[i]) / k[i]  # j / k for j < k on each edge
    return p[i] + (q[i] - p[i]) * f[:, None]


_RIM = 24
_RIM_COS = np.cos(np.linspace(0, 2 * math.pi, _RIM, endpoint=False))[None, :, None]
_RIM_SIN = np.sin(np.linspace(0, 2 * math.pi, _RIM, endpoint=False))[None, :, None]


def rim_points(centers: np.ndarray, axes: np.ndarray, spec: PelletSpec) -> np.ndarray:
    """World points (N, 48, 3) on the two end rims of lying pellets (axes not vertical)."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    a = np.asarray(axes, np.float64).reshape(-1, 3)
    u = np.zeros((len(a), 3))
    u[:, 0], u[:, 1] = -a[:, 1], a[:, 0]
    u /= np.sqrt((u * u).sum(axis=1, keepdims=True))  # np.linalg.norm's figures
    v = np.empty_like(u)  # a × u, as np.cross computes it, without its overhead
    v[:, 0] = a[:, 1] * u[:, 2] - a[:, 2] * u[:, 1]
    v[:, 1] = a[:, 2] * u[:, 0] - a[:, 0] * u[:, 2]
    v[:, 2] = a[:, 0] * u[:, 1] - a[:, 1] * u[:, 0]
    ring = spec.diameter / 2 * (_RIM_COS * u[:, None] + _RIM_SIN * v[:, None])
    half = (a * spec.length / 2)[:, None]
    return np.concatenate([c[:, None] + half + ring, c[:, None] - half + ring], axis=1)


def register_to_edge(
    cam: CameraModel,
    spec: PelletSpec,
    tips: np.ndarray,
    d: np.ndarray,
    n: np.ndarray,
    inclination: np.ndarray,
    rising_away: np.ndarray,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Centres (N, 3) and axes (N, 3) of lying pellets whose silhouette side and end meet edges.

    Each edge is the line through `tips[k]` (pixels) along the unit `d[k]`; the pellet lies
    on the side of the unit normal `n[k]`, its end is at the tip and it extends along
    `d[k]`; its axis rises at `inclination[k]` away from the tip (or towards it where
    `rising_away[k]` is false). This is the paper's two-stage centre (half a pellet along
    the edge from its end, then a radius across) done in the world, so perspective and a
    raised end's magnification are modelled: the side generator's two ends are put on the
    edge, each at its own height, and the pellet is slid along the edge until its
    predicted end (the extreme of its rims inside its own strip) meets the tip.
    """
    tips = np.asarray(tips, np.float64).reshape(-1, 2)
    d, n = np.asarray(d, np.float64).reshape(-1, 2), np.asarray(n, np.float64).reshape(-1, 2)
    th = np.asarray(inclination, np.float64).reshape(-1)
    away = np.asarray(rising_away, bool).reshape(-1)
    r, L = spec.diameter / 2, spec.length
    cos, sin = np.cos(th), np.sin(th)
    lo, hi = r * cos, r * cos + L * sin
    z = np.concatenate([np.where(away, lo, hi), np.where(away, hi, lo)])  # (z_a, z_f)
    rise = np.where(away, sin, -sin)
    m = len(tips)
    f_px = cam.focal() / np.maximum(cam.center[2] - z[:m], 1e-6)
    r_px = r * f_px
    q = np.empty((2 * m, 2))  # the side's two ends (q_a, q_f) in the image
    q[:m] = tips
    q[m:] = tips + d * (L * cos * f_px)[:, None]
    center, axis = np.zeros((m, 3)), np.zeros((m, 3))
    perp = np.zeros((m, 3))
    sign = np.ones((m, 1))
    k = 2 * _RIM
    pts = np.empty((m * k + 2 * m, 3))  # rims, then the side generator's two ends
    for it in range(iterations):
        P = cam.pixel_to_plane(q, z)
        A, F = P[:m], P[m:]
        w = (F - A)[:, :2]
        w /= np.maximum(np.sqrt((w * w).sum(axis=1, keepdims=True)), 1e-12)
        perp[:, 0], perp[:, 1] = -w[:, 1], w[:, 0]
        if it == 0:  # which horizontal normal the image normal n is (the view is from above)
            g = cam.project(np.vstack([A, A + perp * r]))
            sign = np.where(np.einsum("ij,ij->i", g[m:] - g[:m], n) < 0, -1.0, 1.0)[:, None]
        perp *= sign
        axis = np.empty((m, 3))
        axis[:, :2] = w * cos[:, None]
        axis[:, 2] = rise
        center = A + perp * r + axis * L / 2
        if it == iterations - 1:
            break  # the slide below would only feed another iteration
        pts[: m * k] = rim_points(center, axis, spec).reshape(-1, 3)
        pts[m * k : m * k + m] = A
        pts[m * k + m :] = A + axis * L
        px = cam.project(pts)
        rel = px[: m * k].reshape(m, k, 2) - tips[:, None]
        t = np.einsum("ijk,ik->ij", rel, d)
        s = np.einsum("ijk,ik->ij", rel, n)
        strip = (s >= 0.3 * r_px[:, None]) & (s <= 1.7 * r_px[:, None])
        t_end = np.where(strip.any(axis=1), np.where(strip, t, np.inf).min(axis=1), 0.0)
        g_a, g_f = px[m * k : m * k + m], px[m * k + m :]
        shift = -t_end[:, None] * d
        q[:m] = g_a - np.einsum("ij,ij->i", g_a - tips, n)[:, None] * n + shift
        q[m:] = g_f - np.einsum("ij,ij->i", g_f - tips, n)[:, None] * n + shift
    return center, axis


def occlusion_edges(gray: np.ndarray, mask: np.ndarray, black_level: float = 4.0) -> np.ndarray:
    """Relative brightness steps (float32) inside a blob: where a pellet's outline crosses another.

    All pellets are black, but not equally dark: their sides and faces are shaded by their
    own normals, so where an upper pellet's outline passes over a lower one the grey image
    steps. |∇I| / (I + 6) of the lightly blurred, black-level-subtracted image (a ratio, so
    the light level cancels), kept 2 px inside the blob (its own outline is not internal).
    """
    img = cv2.GaussianBlur(np.maximum(gray.astype(np.float32) - black_level, 0.0), (0, 0), 1.0)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1)
    out = cv2.magnitude(gx, gy) / (img + 6.0)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    out[~inner] = 0.0
    return out


def edge_support(edges: np.ndarray, poly: np.ndarray, under: np.ndarray) -> tuple[float, int]:
    """Mean of `edges` along a polygon's outline where it lies over `under` (and how many px).

    `poly` is in the crop's pixels; the outline is sampled every pixel and only samples on
    `under` (the raster of the pellet it would hide, shrunk by 2 px) count.
    """
    pts = np.round(densify(poly, 1.0)).astype(np.int64)
    h, w = edges.shape
    ok = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    pts = pts[ok]
    core = cv2.erode(under.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    on = core[pts[:, 1], pts[:, 0]]
    if not np.any(on):
        return 0.0, 0
    return float(edges[pts[on, 1], pts[on, 0]].mean()), int(np.count_nonzero(on))
