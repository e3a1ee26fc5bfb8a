"""Pellet pose from segmented regions: Hough circles, SVD, and the longest-edge heuristic.

Isolated regions (paper §3.1): a standing pellet shows its top face as a circle (Hough
transform, radius predicted from the camera height); a sleeping pellet's axis is the
principal direction of its blob (SVD of the pixel covariance). Both hypotheses are
projected back into the image as cylinder silhouettes and the one that overlaps the
blob best wins; the winner's position is refined so its predicted silhouette centroid
meets the observed one, which removes the perspective bias of a centroid.

Clusters (paper §3.2, Algorithm 2): the contour is approximated by a polygon
(Douglas–Peucker); its longest edge is taken as the long side of one pellet, refined by
a line fit to the contour points along it. If a vertex of that edge lies within about a
radius of a Hough circle, the pellet is a standing one at the circle's centre. Otherwise
the centre is found in two stages: half a pellet length along the edge from its corner
vertex, then half a diameter across the edge, towards the side the mask says is inside.
A longest edge shorter than a pellet marks a slant pellet; its inclination θ solves
L·cos θ + d·sin θ = ℓ (the foreshortened length ℓ). The found pellet's silhouette is
removed from the cluster and the search repeats on what is left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from cell.vision.camera import CameraModel
from cell.vision.geometry import (
    axis_vector,
    image_angle_to_yaw,
    polygon_centroid,
    silhouette,
    wrap_pi,
)
from cell.vision.segmentation import Region


@dataclass(frozen=True)
class PelletSpec:
    """Nominal pellet size (m)."""

    diameter: float
    length: float


@dataclass
class Detection:
    """One pellet found in a frame (world frame, SI units)."""

    state: str
    pixel: tuple[float, float]
    position: tuple[float, float, float]
    yaw: float | None
    inclination: float
    in_cluster: bool
    method: str
    score: float
    rise_yaw: float | None = None  # slant only: direction the axis rises, in [0, 2π)

    def to_json(self) -> dict[str, object]:
        """The `pellets[]` entry of Detections."""
        out: dict[str, object] = {
            "state": self.state,
            "pixel": [round(self.pixel[0], 2), round(self.pixel[1], 2)],
            "position": [round(v, 6) for v in self.position],
            "yaw": None if self.yaw is None else round(self.yaw, 6),
            "inclination": round(self.inclination, 6),
            "in_cluster": self.in_cluster,
            "method": self.method,
            "score": round(self.score, 4),
        }
        if self.rise_yaw is not None:
            out["rise_yaw"] = round(self.rise_yaw, 6)
        return out


# -- shared pieces -------------------------------------------------------------------------
def blob_axis(mask: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Centroid (u, v), principal angle (rad), and major/minor std devs of a blob (SVD)."""
    ys, xs = np.nonzero(mask)
    pts = np.c_[xs, ys].astype(np.float64)
    mean = pts.mean(axis=0)
    _, s, vt = np.linalg.svd((pts - mean) / math.sqrt(len(pts)), full_matrices=False)
    angle = math.atan2(vt[0, 1], vt[0, 0])
    return mean, angle, float(s[0]), float(s[1]) if len(s) > 1 else 0.0


def top_radius_px(cam: CameraModel, spec: PelletSpec, pixel: np.ndarray) -> float:
    """Expected image radius of a standing pellet's top face near a pixel."""
    top = cam.pixel_to_plane(np.atleast_2d(pixel), spec.length)[0]
    return spec.diameter / 2 * cam.focal() / max(cam.depth_of(top), 1e-6)


def hough_circles(
    gray: np.ndarray, mask: np.ndarray, radius_px: float
) -> list[tuple[float, float, float]]:
    """Circles (u, v, r) of about `radius_px` inside a masked region (Hough gradient)."""
    img = cv2.GaussianBlur(np.where(mask > 0, gray, 255).astype(np.uint8), (5, 5), 1.2)
    found = cv2.HoughCircles(
        img,
        cv2.HOUGH_GRADIENT,
        dp=1,
        minDist=max(radius_px * 1.5, 4),
        param1=60,
        param2=max(8.0, radius_px * 0.7),
        minRadius=int(radius_px * 0.8),
        maxRadius=int(math.ceil(radius_px * 1.2)),
    )
    if found is None:
        return []
    out = []
    for u, v, r in found[0]:
        iu, iv = int(round(u)), int(round(v))
        if 0 <= iv < mask.shape[0] and 0 <= iu < mask.shape[1] and mask[iv, iu]:
            out.append((float(u), float(v), float(r)))
    return out


def silhouette_iou(mask: np.ndarray, poly: np.ndarray) -> float:
    """IoU of a binary mask with a filled polygon drawn at the same scale."""
    pred = np.zeros(mask.shape, np.uint8)
    cv2.fillPoly(pred, [np.round(poly).astype(np.int32)], 255)
    a, b = mask > 0, pred > 0
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 0.0


def _pellet_center(spec: PelletSpec, state: str, xy: np.ndarray, inclination: float) -> np.ndarray:
    if state == "standing":
        return np.array([xy[0], xy[1], spec.length / 2])
    z = spec.diameter / 2 * math.cos(inclination) + spec.length / 2 * math.sin(inclination)
    return np.array([xy[0], xy[1], z])


def _refine_centroid(
    cam: CameraModel,
    spec: PelletSpec,
    target_px: np.ndarray,
    center: np.ndarray,
    axis: np.ndarray,
    iterations: int = 3,
) -> np.ndarray:
    """Shift a pellet on its plane until its silhouette centroid lands on `target_px`."""
    c = center.copy()
    for _ in range(iterations):
        pred = polygon_centroid(silhouette(cam, c, axis, spec.diameter, spec.length))
        err = target_px - pred
        if np.hypot(*err) < 0.05:
            break
        a, b = cam.pixel_to_plane(np.vstack([pred, pred + err]), c[2])
        c[:2] += (b - a)[:2]
    return c


# -- isolated pellets ----------------------------------------------------------------------
def isolated_pose(
    gray: np.ndarray,
    full_mask: np.ndarray,
    region: Region,
    cam: CameraModel,
    spec: PelletSpec,
    yaw_override: float | None = None,
    method: str = "svd",
) -> Detection:
    """Pose of a single-pellet region: standing (Hough) or sleeping (SVD or a given yaw)."""
    x, y, w, h = region.bbox
    mask = np.zeros(gray.shape, np.uint8)
    mask[y : y + h, x : x + w] = region.mask
    centroid, angle, _, _ = blob_axis(region.mask)
    centroid = centroid + [x, y]
    best: Detection | None = None
    r_px = top_radius_px(cam, spec, centroid)
    for u, v, _r in hough_circles(gray, mask, r_px):
        top = cam.pixel_to_plane(np.array([[u, v]]), spec.length)[0]
        c = np.array([top[0], top[1], spec.length / 2])
        score = silhouette_iou(
            mask, silhouette(cam, c, np.array([0, 0, 1.0]), spec.diameter, spec.length)
        )
        if best is None or score > best.score:
            best = Detection("standing", (u, v), tuple(c), None, math.pi / 2, False, "hough", score)
    z = spec.diameter / 2
    yaw = yaw_override if yaw_override is not None else image_angle_to_yaw(cam, centroid, angle, z)
    ground = cam.pixel_to_plane(np.atleast_2d(centroid), z)[0]
    axis = axis_vector(yaw, 0.0)
    c = _refine_centroid(cam, spec, centroid, ground, axis)
    score = silhouette_iou(mask, silhouette(cam, c, axis, spec.diameter, spec.length))
    if best is None or score > best.score:
        px = cam.project(c[None])[0]
        best = Detection(
            "sleeping", (px[0], px[1]), tuple(c), wrap_pi(yaw), 0.0, False, method, score
        )
    return best


# -- clusters (Algorithm 2) ----------------------------------------------------------------
def _corner_score(poly: np.ndarray, i: int) -> float:
    """How close the polygon's interior angle at vertex i is to a right angle (1 = 90°)."""
    p0, p1, p2 = poly[i - 1], poly[i], poly[(i + 1) % len(poly)]
    a, b = p0 - p1, p2 - p1
    cos = abs(float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-9))
    return float(1.0 - cos)


def _fit_edge(contour: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Refine a polygon edge a→b by a line fit to the contour points along its middle."""
    d = b - a
    length = float(np.linalg.norm(d))
    u = d / length
    n = np.array([-u[1], u[0]])
    rel = contour - a
    along, across = rel @ u, rel @ n
    sel = (np.abs(across) < 2.5) & (along > 0.15 * length) & (along < 0.85 * length)
    if np.count_nonzero(sel) < 6:
        return a, u
    vx, vy, x0, y0 = cv2.fitLine(
        contour[sel].astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01
    ).ravel()
    u2 = np.array([vx, vy], np.float64)
    if u2 @ u < 0:
        u2 = -u2
    p0 = np.array([x0, y0], np.float64)
    a2 = p0 + u2 * float((a - p0) @ u2)  # project the vertex onto the fitted line
    return a2, u2


def cluster_poses(
    gray: np.ndarray, region: Region, cam: CameraModel, spec: PelletSpec, max_pellets: int = 6
) -> list[Detection]:
    """Pellets in a cluster region by the longest-edge heuristic, one after another."""
    x, y, w, h = region.bbox
    pad = 4
    mask = cv2.copyMakeBorder(region.mask, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    off = np.array([x - pad, y - pad], np.float64)
    sub_gray = gray[max(y - pad, 0) : y + h + pad, max(x - pad, 0) : x + w + pad]
    sub_gray = _pad_to(sub_gray, mask.shape)
    full = np.zeros(gray.shape, np.uint8)
    full[y : y + h, x : x + w] = region.mask
    centroid = blob_axis(region.mask)[0] + [x, y]
    r_top = top_radius_px(cam, spec, centroid)
    circles = [(u - off[0], v - off[1], r) for u, v, r in hough_circles(gray, full, r_top)]
    f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
    length_px, radius_px = spec.length * f_px, spec.diameter / 2 * f_px
    single = spec.diameter * spec.length * f_px**2
    out: list[Detection] = []
    remaining = mask.copy()
    for _ in range(max_pellets):
        if np.count_nonzero(remaining) < 0.45 * single:
            break
        det = _longest_edge_pellet(
            remaining, sub_gray, circles, off, cam, spec, length_px, radius_px
        )
        if det is None:
            break
        out.append(det)
        c = np.asarray(det.position)
        axis = np.array([0, 0, 1.0]) if det.yaw is None else axis_vector(det.yaw, det.inclination)
        poly = silhouette(cam, c, axis, spec.diameter * 1.15, spec.length * 1.05) - off
        cv2.fillPoly(remaining, [np.round(poly).astype(np.int32)], 0)
        remaining = cv2.morphologyEx(remaining, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    return out


def _pad_to(img: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    out = np.full(shape[:2], 255, img.dtype)
    out[: img.shape[0], : img.shape[1]] = img[: shape[0], : shape[1]]
    return out


def _longest_edge_pellet(
    mask: np.ndarray,
    gray: np.ndarray,
    circles: list[tuple[float, float, float]],
    off: np.ndarray,
    cam: CameraModel,
    spec: PelletSpec,
    length_px: float,
    radius_px: float,
) -> Detection | None:
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    contour = max(contours, key=cv2.contourArea)
    poly = (
        cv2.approxPolyDP(contour, max(2.0, 0.12 * radius_px), True)
        .reshape(-1, 2)
        .astype(np.float64)
    )
    if len(poly) < 3:
        return None
    pts = contour.reshape(-1, 2).astype(np.float64)
    edges = [(i, (i + 1) % len(poly)) for i in range(len(poly))]
    i, j = max(edges, key=lambda e: float(np.linalg.norm(poly[e[1]] - poly[e[0]])))
    # 3. a vertex of the longest edge on a standing pellet's circle: take the circle
    for cu, cv_, cr in circles:
        for k in (i, j):
            if np.hypot(poly[k][0] - cu, poly[k][1] - cv_) < 1.6 * cr and mask[int(cv_), int(cu)]:
                top = cam.pixel_to_plane(np.array([[cu + off[0], cv_ + off[1]]]), spec.length)[0]
                c_top = (top[0], top[1], spec.length / 2)
                circles.remove((cu, cv_, cr))
                return Detection(
                    "standing",
                    (cu + off[0], cv_ + off[1]),
                    c_top,
                    None,
                    math.pi / 2,
                    True,
                    "heuristic",
                    0.8,
                )
    # 4. two-stage centre from the corner vertex of the longest edge
    if _corner_score(poly, j) > _corner_score(poly, i):
        i, j = j, i
    a, u = _fit_edge(pts, poly[i], poly[j])
    edge_len = float(np.linalg.norm(poly[j] - poly[i]))
    stage1 = a + u * min(length_px, edge_len) / 2
    n = np.array([-u[1], u[0]])
    inside = [_mask_at(mask, stage1 + s * n * radius_px) for s in (1.0, -1.0)]
    side = 1.0 if inside[0] >= inside[1] else -1.0
    center_px = stage1 + side * n * radius_px
    z = spec.diameter / 2
    w0, w1 = cam.pixel_to_plane(np.vstack([poly[i] + off, poly[j] + off]), z)
    world_len = float(np.linalg.norm(w1[:2] - w0[:2]))
    inclination = 0.0
    state = "sleeping"
    if world_len < 0.85 * spec.length and _corner_score(poly, j) > 0.6:
        inclination = _slant_from_length(world_len, spec)
        state = "slant" if inclination > math.radians(8) else "sleeping"
        center_px = a + u * edge_len / 2 + side * n * radius_px
    yaw = image_angle_to_yaw(cam, center_px + off, math.atan2(u[1], u[0]), z)
    plane = cam.pixel_to_plane(np.atleast_2d(center_px + off), z)[0]
    c = _pellet_center(spec, state, plane[:2], inclination)
    score = float(min(edge_len / max(length_px, 1e-6), 1.0))
    return Detection(
        state,
        (center_px[0] + off[0], center_px[1] + off[1]),
        tuple(c),
        wrap_pi(yaw),
        inclination,
        True,
        "heuristic",
        score,
    )


def _mask_at(mask: np.ndarray, p: np.ndarray) -> int:
    u, v = int(round(p[0])), int(round(p[1]))
    if 0 <= v < mask.shape[0] and 0 <= u < mask.shape[1]:
        return int(mask[v, u] > 0)
    return 0


def _slant_from_length(length_seen: float, spec: PelletSpec) -> float:
    """Inclination θ with L·cos θ + d·sin θ = ℓ (the pellet's footprint length)."""
    L, d = spec.length, spec.diameter
    best, best_err = 0.0, float("inf")
    for th in np.linspace(0, math.pi / 2, 901):
        err = abs(L * math.cos(th) + d * math.sin(th) - length_seen)
        if err < best_err:
            best, best_err = float(th), err
    return best
