"""Pellet segmentation: Nayar & Bolle reflectance ratios (and Otsu as the baseline).

Formulation (after S. K. Nayar and R. M. Bolle, "Computing reflectance ratios from an
image", Pattern Recognition 26(10), 1993). For two nearby points under the same
illumination, image brightness is I = k·E·ρ (gain k, irradiance E, albedo ρ), so the
*reflectance ratio*

    r(a, b) = (I_a − I_b) / (I_a + I_b) = (ρ_a − ρ_b) / (ρ_a + ρ_b)

does not depend on gain, light level or smooth shading. We use it twice:

1. Connectivity. After subtracting the sensor's black level and a light Gaussian blur,
   two 4-neighbours are connected when |r| < `connect`; pixels with a larger ratio to
   any neighbour are boundary pixels. Regions are the connected components of the
   non-boundary pixels (`cv2.connectedComponents`).
2. Region reflectance. Each region's ratio against its surround,
   r_R = (I_R − I_S) / (I_R + I_S), with I_R the region's median and I_S a high quantile
   of a thin ring of pixels just outside it (the brighter side of its boundary: lit or
   shadowed table next to it, under the same light). A black pellet against the table
   keeps r_R ≈ −0.8 whether it sits in light or in shadow; a cast shadow against the lit
   table only reaches the (weaker) illumination ratio. Regions with r_R < `pellet_ratio`
   are pellets.

Boundary pixels left between regions are then assigned by a per-blob threshold halfway
(in the ratio sense) between the pellet's and its surround's brightness, which puts the
contour where the true edge is. Touching pellets form one connected blob; blobs much
larger than one pellet, or not shaped like one, are flagged as clusters.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RatioParams:
    """Tuning of the reflectance-ratio segmentation."""

    black_level: float = 4.0
    blur_sigma: float = 0.8
    connect: float = 0.06
    noise_floor: float = 6.0
    pellet_ratio: float = -0.62
    ring_gap: int = 3
    ring_px: int = 4
    surround_quantile: float = 0.8
    min_area_px: int = 60


@dataclass
class Region:
    """One segmented blob: contour in pixels, area, cluster flag and its mask bbox."""

    contour: np.ndarray  # (N, 2) int32 [u, v]
    area_px: float
    cluster: bool = False
    ratio: float = 0.0
    bbox: tuple[int, int, int, int] = (0, 0, 0, 0)  # x, y, w, h
    mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.uint8), repr=False)

    def to_json(self) -> dict[str, object]:
        """The `regions[]` entry of a perception/segment reply."""
        return {
            "contour": self.contour.tolist(),
            "area_px": float(self.area_px),
            "cluster": bool(self.cluster),
            "ratio": round(float(self.ratio), 4),
        }


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """Luminance of an RGB8 image as float32."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def ratio_image_mask(gray: np.ndarray, params: RatioParams = RatioParams()) -> np.ndarray:
    """Binary pellet mask (uint8 0/255) from reflectance ratios of a grey image."""
    raw = np.maximum(gray.astype(np.float32) - params.black_level, 1.0)
    img = cv2.GaussianBlur(raw, (0, 0), params.blur_sigma) if params.blur_sigma > 0 else raw
    # 1. connectivity by neighbour reflectance ratios
    eps = 2.0 * params.noise_floor  # keeps sensor noise on black pixels from cutting regions
    rx = (img[:, 1:] - img[:, :-1]) / (img[:, 1:] + img[:, :-1] + eps)
    ry = (img[1:, :] - img[:-1, :]) / (img[1:, :] + img[:-1, :] + eps)
    edge = np.zeros(img.shape, bool)
    bx = np.abs(rx) >= params.connect
    by = np.abs(ry) >= params.connect
    edge[:, 1:] |= bx
    edge[:, :-1] |= bx
    edge[1:, :] |= by
    edge[:-1, :] |= by
    n, labels = cv2.connectedComponents((~edge).astype(np.uint8), connectivity=4)
    # 2. each region's ratio against its surround
    dark = _dark_regions(img, labels, n, params)
    seed = np.isin(labels, dark).astype(np.uint8)
    if not seed.any():
        return np.zeros(img.shape, np.uint8)
    return _refine(raw, seed, params)


def quantile(values: np.ndarray, q: float) -> float:
    """The q-quantile of an array, linearly interpolated (np.quantile's default), by partition.

    Twenty times quicker than np.quantile on a frame's 300k pixels, which copies and
    sorts more than it must; equal to it but for the last float32 bit.
    """
    x = values.ravel()
    pos = q * (x.size - 1)
    k = int(pos)
    if k + 1 >= x.size:
        return float(np.partition(x, k)[k])
    lo, hi = (float(v) for v in np.partition(x, (k, k + 1))[k:k + 2])
    return lo + (hi - lo) * (pos - k)


def _dark_regions(img: np.ndarray, labels: np.ndarray, n: int, params: RatioParams) -> list[int]:
    """Labels of regions whose reflectance ratio to their surround marks a pellet."""
    flat = labels.ravel()
    vals = img.ravel()
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(n + 1))
    # candidate regions: darker than the image's bright level by a clear ratio
    ref = quantile(img, 0.9)
    candidates = []
    medians = np.zeros(n, np.float32)
    for lab in range(1, n):
        if bounds[lab + 1] - bounds[lab] < 4:
            continue
        medians[lab] = quantile(vals[order[bounds[lab] : bounds[lab + 1]]], 0.5)
        if (medians[lab] - ref) / (medians[lab] + ref) < -0.2:
            candidates.append(lab)
    out: list[int] = []
    pad = params.ring_gap + params.ring_px + 2
    for lab in candidates:
        ys, xs = np.unravel_index(order[bounds[lab] : bounds[lab + 1]], labels.shape)
        y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, img.shape[0])
        x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, img.shape[1])
        sub = (labels[y0:y1, x0:x1] == lab).astype(np.uint8)
        ring = _ring(sub, params)
        ring_vals = img[y0:y1, x0:x1][ring]
        if ring_vals.size == 0:
            continue
        surround = quantile(ring_vals, params.surround_quantile)
        r = (medians[lab] - surround) / (medians[lab] + surround)
        if r < params.pellet_ratio:
            out.append(lab)
    return out


def _ring(blob: np.ndarray, params: RatioParams) -> np.ndarray:
    """Pixels `ring_gap` to `ring_gap + ring_px` outside a blob: its surround past the edge blur."""
    gap, far = _disc(params.ring_gap), _disc(params.ring_gap + params.ring_px)
    return cv2.dilate(blob, far).astype(bool) & ~cv2.dilate(blob, gap).astype(bool)


@functools.lru_cache(maxsize=8)
def _disc(radius: int) -> np.ndarray:
    """The elliptic structuring element of a radius (made once)."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)


def _refine(img: np.ndarray, seed: np.ndarray, params: RatioParams) -> np.ndarray:
    """Grow seed blobs over boundary pixels up to the half-ratio brightness of each blob."""
    mask = np.zeros(img.shape, np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(seed, connectivity=8)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    for lab in range(1, n):
        x, y, w, h, _area = stats[lab]
        pad = params.ring_gap + params.ring_px + 2
        x0, y0 = max(x - pad, 0), max(y - pad, 0)
        x1, y1 = min(x + w + pad, img.shape[1]), min(y + h + pad, img.shape[0])
        blob = (labels[y0:y1, x0:x1] == lab).astype(np.uint8)
        sub = img[y0:y1, x0:x1]
        inner = quantile(sub[blob.astype(bool)], 0.5)
        zone = cv2.dilate(blob, grow).astype(bool)
        ring = _ring(blob, params)
        if not ring.any():
            continue
        outer = quantile(sub[ring], params.surround_quantile)
        level = np.sqrt(inner * outer)  # ratio midpoint: r(level, inner) == r(outer, level)
        grown = (zone & (sub <= level)).astype(np.uint8)
        # keep only what is connected to the seed blob
        m, glabels = cv2.connectedComponents(grown, connectivity=8)
        keep = np.unique(glabels[blob.astype(bool) & (glabels > 0)])
        part = np.isin(glabels, keep[keep > 0])
        mask[y0:y1, x0:x1][part] = 255
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return _fill_holes(closed)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros_like(mask)
    cv2.drawContours(out, contours, -1, 255, thickness=cv2.FILLED)
    return out


def otsu_mask(gray: np.ndarray) -> np.ndarray:
    """Baseline: Otsu's global threshold of the blurred grey image (dark = pellet)."""
    img = cv2.GaussianBlur(gray.astype(np.uint8), (5, 5), 0)
    _, mask = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    return mask


def regions_from_mask(
    mask: np.ndarray, single_area_px: float, min_area_px: int = 60
) -> list[Region]:
    """Contours of a binary mask as Regions; blobs larger than ~1.5 pellets are clusters."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out: list[Region] = []
    for c in contours:
        area = float(cv2.contourArea(c))
        if area < min_area_px:
            continue
        x, y, w, h = cv2.boundingRect(c)
        sub = np.zeros((h, w), np.uint8)
        cv2.drawContours(sub, [c - [x, y]], -1, 255, thickness=cv2.FILLED)
        hull_area = float(cv2.contourArea(cv2.convexHull(c))) or 1.0
        cluster = area > 1.5 * single_area_px or (
            area / hull_area < 0.85 and area > 0.8 * single_area_px
        )
        out.append(Region(c.reshape(-1, 2).astype(np.int32), area, cluster, 0.0, (x, y, w, h), sub))
    return out


def segment(
    rgb: np.ndarray,
    method: str,
    single_area_px: float,
    params: RatioParams = RatioParams(),
) -> tuple[np.ndarray, list[Region]]:
    """Segment pellets: returns the binary mask and the regions (contours, clusters)."""
    gray = to_gray(rgb)
    if method == "nayar":
        mask = ratio_image_mask(gray, params)
    elif method == "otsu":
        mask = otsu_mask(gray)
    else:
        raise ValueError(f"unknown segmentation method {method!r}")
    return mask, regions_from_mask(mask, single_area_px, params.min_area_px)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two binary masks."""
    a, b = a.astype(bool), b.astype(bool)
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0
