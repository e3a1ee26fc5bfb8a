"""Pellet pose of isolated regions (Hough circles, SVD) and the pieces the cluster methods share.

Isolated regions (paper §3.1): a standing pellet shows its top face as a circle (Hough
transform, radius predicted from the camera height); a sleeping pellet's axis is the
principal direction of its blob (SVD of the pixel covariance). Both hypotheses are
projected back into the image as cylinder silhouettes and the one that overlaps the
blob best wins; the winner's position is refined so its predicted silhouette centroid
meets the observed one, which removes the perspective bias of a centroid.

Clusters are posed elsewhere: by the longest-edge heuristic (Algorithm 2,
`cell.vision.cluster_search`) or by fitting (`cell.vision.fit`).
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


def single_area_px(cam: CameraModel, spec: PelletSpec) -> float:
    """Image area (px²) of one sleeping pellet under the camera: d × L at its axis's depth.

    The unit every region and cluster size is measured in (segmentation's cluster flag,
    the cluster searches' gains and margins).
    """
    f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
    return float(spec.diameter * spec.length * f_px**2)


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
    """Centroid (u, v), principal angle (rad), and major/minor std devs of a blob.

    The SVD of the blob's centred pixel coordinates, done on their 2×2 covariance from the
    image moments (the same axis and spreads without touching every pixel twice).
    """
    m = cv2.moments((mask > 0).astype(np.uint8), binaryImage=True)
    n = m["m00"]
    mean = np.array([m["m10"] / n, m["m01"] / n])
    a, b, c = m["mu20"] / n, m["mu11"] / n, m["mu02"] / n
    half, gap = (a + c) / 2, math.hypot((a - c) / 2, b)
    angle = 0.5 * math.atan2(2 * b, a - c)
    return mean, angle, math.sqrt(half + gap), math.sqrt(max(half - gap, 0.0))


def top_radius_px(cam: CameraModel, spec: PelletSpec, pixel: np.ndarray) -> float:
    """Expected image radius of a standing pellet's top face near a pixel."""
    top = cam.pixel_to_plane(np.atleast_2d(pixel), spec.length)[0]
    return spec.diameter / 2 * cam.focal() / max(cam.depth_of(top), 1e-6)


HOUGH_VOTES = 0.7  # × the radius: outline votes a Hough circle needs (8 at least)


def hough_circles(
    gray: np.ndarray, mask: np.ndarray, radius_px: float, origin: tuple[int, int] = (0, 0),
    votes: float = HOUGH_VOTES,
) -> list[tuple[float, float, float]]:
    """Circles (u, v, r) of about `radius_px` inside a masked region (Hough gradient).

    `mask` is a crop of `gray`'s frame whose top-left pixel is `origin` (the whole frame
    by default); circles are in `gray`'s pixels. A circle needs `votes` × `radius_px`
    votes of the outline (8 at least).
    """
    bx, by, bw, bh = cv2.boundingRect((mask > 0).astype(np.uint8))
    if bw == 0 or bh == 0:
        return []
    bx, by = bx + origin[0], by + origin[1]
    m = int(math.ceil(2 * radius_px)) + 8  # the crop keeps every edge the blur can reach
    x0, y0 = max(bx - m, 0), max(by - m, 0)
    x1, y1 = min(bx + bw + m, gray.shape[1]), min(by + bh + m, gray.shape[0])
    sub_mask = np.zeros((y1 - y0, x1 - x0), mask.dtype)
    _paste(sub_mask, (x0, y0), mask, origin)
    sub_gray = gray[y0:y1, x0:x1]
    img = cv2.GaussianBlur(np.where(sub_mask > 0, sub_gray, 255).astype(np.uint8), (5, 5), 1.2)
    found = cv2.HoughCircles(
        img,
        cv2.HOUGH_GRADIENT,
        dp=1,
        minDist=max(radius_px * 1.5, 4),
        param1=60,
        param2=max(8.0, radius_px * votes),
        minRadius=int(radius_px * 0.8),
        maxRadius=int(math.ceil(radius_px * 1.2)),
    )
    if found is None:
        return []
    out = []
    for u, v, r in found[0]:
        iu, iv = int(round(u)), int(round(v))
        if 0 <= iv < sub_mask.shape[0] and 0 <= iu < sub_mask.shape[1] and sub_mask[iv, iu]:
            out.append((float(u) + x0, float(v) + y0, float(r)))
    return out


def _paste(dst: np.ndarray, dst_origin: tuple[int, int], src: np.ndarray,
           src_origin: tuple[int, int]) -> None:
    """Copy the part of `src` (a crop at `src_origin`) that falls in `dst` (at `dst_origin`)."""
    dx, dy = src_origin[0] - dst_origin[0], src_origin[1] - dst_origin[1]
    x0, y0 = max(dx, 0), max(dy, 0)
    x1, y1 = min(dx + src.shape[1], dst.shape[1]), min(dy + src.shape[0], dst.shape[0])
    if x1 > x0 and y1 > y0:
        dst[y0:y1, x0:x1] = src[y0 - dy : y1 - dy, x0 - dx : x1 - dx]


def silhouette_iou(
    mask: np.ndarray,
    poly: np.ndarray,
    origin: tuple[int, int] = (0, 0),
    frame: tuple[int, int] | None = None,
) -> float:
    """IoU of a binary mask with a filled polygon drawn at the same scale.

    `mask` may be a crop whose top-left pixel is `origin` in a frame of shape `frame`
    (height, width); the polygon is then drawn, clipped to that frame, in the smallest
    window that holds both, which gives the whole frame's IoU.
    """
    pts = np.round(poly).astype(np.int32)
    if frame is None and origin == (0, 0):
        frame = (mask.shape[0], mask.shape[1])
    assert frame is not None
    lo, hi = pts.min(axis=0), pts.max(axis=0) + 1
    x0 = max(min(int(lo[0]), origin[0]), 0)
    y0 = max(min(int(lo[1]), origin[1]), 0)
    x1 = min(max(int(hi[0]), origin[0] + mask.shape[1]), frame[1])
    y1 = min(max(int(hi[1]), origin[1] + mask.shape[0]), frame[0])
    if x1 <= x0 or y1 <= y0:
        return 0.0
    a = np.zeros((y1 - y0, x1 - x0), bool)
    _paste(a, (x0, y0), mask > 0, origin)
    pred = np.zeros(a.shape, np.uint8)
    cv2.fillPoly(pred, [pts - [x0, y0]], 255)
    b = pred > 0
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 0.0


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
    mask, at, frame = region.mask, (x, y), (gray.shape[0], gray.shape[1])
    centroid, angle, _, _ = blob_axis(region.mask)
    centroid = centroid + [x, y]
    best: Detection | None = None
    r_px = top_radius_px(cam, spec, centroid)
    for u, v, _r in hough_circles(gray, mask, r_px, at):
        top = cam.pixel_to_plane(np.array([[u, v]]), spec.length)[0]
        c = np.array([top[0], top[1], spec.length / 2])
        score = silhouette_iou(
            mask, silhouette(cam, c, np.array([0, 0, 1.0]), spec.diameter, spec.length), at,
            frame,
        )
        if best is None or score > best.score:
            best = Detection("standing", (u, v), tuple(c), None, math.pi / 2, False, "hough", score)
    z = spec.diameter / 2
    yaw = yaw_override if yaw_override is not None else image_angle_to_yaw(cam, centroid, angle, z)
    ground = cam.pixel_to_plane(np.atleast_2d(centroid), z)[0]
    axis = axis_vector(yaw, 0.0)
    c = _refine_centroid(cam, spec, centroid, ground, axis)
    score = silhouette_iou(mask, silhouette(cam, c, axis, spec.diameter, spec.length), at, frame)
    if best is None or score > best.score:
        px = cam.project(c[None])[0]
        best = Detection(
            "sleeping", (px[0], px[1]), tuple(c), wrap_pi(yaw), 0.0, False, method, score
        )
    return best
