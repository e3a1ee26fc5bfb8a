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
    max_hole_px: int = 40  # a hole whose outline encloses this little is a highlight, not table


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
    raw = np.subtract(gray, np.float32(params.black_level), dtype=np.float32)  # one new frame
    np.maximum(raw, 1.0, out=raw)
    img = cv2.GaussianBlur(raw, (0, 0), params.blur_sigma) if params.blur_sigma > 0 else raw
    out = np.zeros(img.shape, np.uint8)
    ref = quantile(img[::2, ::2], 0.9)  # the frame's bright level
    level = ref * (1 + CANDIDATE_RATIO) / (1 - CANDIDATE_RATIO)
    # a pellet region's median m has (m − S)/(m + S) < pellet_ratio against a surround S
    # no brighter than the frame's brightest pixel: at least half its pixels are below
    black = (1 + params.pellet_ratio) / (1 - params.pellet_ratio) * float(img.max())
    for x0, y0, x1, y1 in dark_windows(img, min(level, black) * 1.01, ROI_MARGIN):
        sub, sub_raw = img[y0:y1, x0:x1], raw[y0:y1, x0:x1]
        # 1. connectivity by neighbour reflectance ratios
        edge = _ratio_edges(sub, params)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(
            cv2.bitwise_not(edge), connectivity=4, ltype=cv2.CV_32S
        )
        # 2. each region's ratio against its surround
        dark = _dark_regions(sub, labels, stats, ref, params)
        if dark:
            out[y0:y1, x0:x1] = _refine(sub_raw, labels, stats, dark, params)
    return out


ROI_MARGIN = 24  # px around the frame's dark pixels: a pellet region and its ring fit in it
_BLOCK = 4
_BLOCK_KERNEL = np.ones((_BLOCK, _BLOCK), np.uint8)


def dark_windows(img: np.ndarray, level: float, margin: int) -> list[tuple[int, int, int, int]]:
    """Disjoint boxes (x0, y0, x1, y1) that hold every pixel darker than `level`, `margin` around.

    Found on the minima of 4×4 blocks (every dark pixel is in a dark block): the dark
    blocks, grown by the margin, are grouped into connected patches, and the boxes of
    patches that overlap are merged. Regions outside the boxes are lit table and shadows,
    never pellets (half a pellet region's pixels are below `level`, and the margin holds
    the rest), so the segmentation only looks inside them.
    """
    h, w = img.shape
    hb, wb = -(-h // _BLOCK), -(-w // _BLOCK)
    padded = img
    if hb * _BLOCK != h or wb * _BLOCK != w:
        padded = cv2.copyMakeBorder(img, 0, hb * _BLOCK - h, 0, wb * _BLOCK - w,
                                    cv2.BORDER_REPLICATE)
    # each block's minimum: an erosion anchored at its top-left corner, sampled per block
    # (twenty times quicker than numpy's reduction over a reshaped frame, and equal to it)
    block_min = cv2.erode(padded, _BLOCK_KERNEL, anchor=(0, 0))[::_BLOCK, ::_BLOCK]
    grow = 2 * (-(-margin // _BLOCK)) + 1
    blocks = cv2.dilate((block_min < level).astype(np.uint8), np.ones((grow, grow), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(blocks, connectivity=8)
    boxes = [(int(x), int(y), int(x + bw), int(y + bh)) for x, y, bw, bh, _ in stats[1:n]]
    merged = True
    while merged:  # overlapping boxes become their union, until none overlap
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    boxes[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]),
                                max(a[3], b[3]))
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return [(x0 * _BLOCK, y0 * _BLOCK, min(x1 * _BLOCK, w), min(y1 * _BLOCK, h))
            for x0, y0, x1, y1 in boxes]


def _ratio_edges(img: np.ndarray, params: RatioParams) -> np.ndarray:
    """Boundary pixels (uint8 0/255): a 4-neighbour with |r| ≥ `connect` on either side.

    |I_a − I_b| / (I_a + I_b + ε) ≥ c is tested as |I_a − I_b| ≥ c·(I_a + I_b + ε)
    (no division; I ≥ 1 after the black level, so the denominator is positive).
    """
    eps = 2.0 * params.noise_floor  # keeps sensor noise on black pixels from cutting regions
    c = params.connect
    edge = np.zeros(img.shape, np.uint8)
    for a, b, ea, eb in (
        (img[:, 1:], img[:, :-1], edge[:, 1:], edge[:, :-1]),
        (img[1:, :], img[:-1, :], edge[1:, :], edge[:-1, :]),
    ):
        cut = cv2.compare(cv2.absdiff(a, b), cv2.addWeighted(a, c, b, c, c * eps), cv2.CMP_GE)
        np.bitwise_or(ea, cut, out=ea)
        np.bitwise_or(eb, cut, out=eb)
    return edge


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


CANDIDATE_RATIO = -0.2  # a region's median against the frame's bright level, to be looked at


def _dark_regions(
    img: np.ndarray, labels: np.ndarray, stats: np.ndarray, ref: float, params: RatioParams
) -> dict[int, np.ndarray]:
    """Regions whose reflectance ratio to their surround marks a pellet: label -> its ring.

    The ring (`_ring`, in the region's bounding box padded by `_pad`) is reused by `_refine`.

    Candidates are regions darker than the frame's bright level `ref` (its 0.9-quantile,
    taken on every other pixel of every other row) by a clear ratio: median m with
    (m − ref)/(m + ref) < −0.2, i.e. m < ref·2/3. A region's median is below a level only
    if at least half its pixels are, so one count of the pixels below that level per label
    (`np.bincount`) leaves the few regions whose median is worth computing, each on its
    own bounding box (no sort of the frame's labels). A region whose median is too bright
    for a pellet's against even the window's brightest pixel is dropped before its ring is
    drawn (most candidates: lit shadows, about two in three).
    """
    level = ref * (1 + CANDIDATE_RATIO) / (1 - CANDIDATE_RATIO)
    below = np.bincount(labels[img < level * 1.01], minlength=len(stats))
    area = stats[:, cv2.CC_STAT_AREA]
    maybe = np.flatnonzero((area >= 4) & (2 * below >= area))
    # the surround is a quantile of pixels of `img`, so no brighter than its brightest: a
    # median above this is no pellet whatever its ring holds (a hair over, for rounding)
    brightest_median = (1 + params.pellet_ratio) / (1 - params.pellet_ratio) * float(img.max())
    out: dict[int, np.ndarray] = {}
    for lab in maybe[maybe > 0]:
        x, y, w, h = stats[lab, :4]
        sel = labels[y : y + h, x : x + w] == lab
        median = quantile(img[y : y + h, x : x + w][sel], 0.5)
        if (median - ref) / (median + ref) >= CANDIDATE_RATIO:
            continue
        if median >= brightest_median * (1 + 1e-6):
            continue  # no ring needed (two dilations): its ratio is above pellet_ratio
        x0, y0, x1, y1 = _pad((x, y, x + w, y + h), img.shape, params)
        ring = _ring((labels[y0:y1, x0:x1] == lab).astype(np.uint8), params)
        ring_vals = img[y0:y1, x0:x1][ring]
        if ring_vals.size == 0:
            continue
        surround = quantile(ring_vals, params.surround_quantile)
        r = (median - surround) / (median + surround)
        if r < params.pellet_ratio:
            out[int(lab)] = ring
    return out


def _pad(
    box: tuple[int, int, int, int], shape: tuple[int, ...], params: RatioParams
) -> tuple[int, int, int, int]:
    """A box (x0, y0, x1, y1) grown by the ring's reach (and 2 px), clipped to the image."""
    pad = params.ring_gap + params.ring_px + 2
    return (max(box[0] - pad, 0), max(box[1] - pad, 0), min(box[2] + pad, shape[1]),
            min(box[3] + pad, shape[0]))


def _touching(labels: np.ndarray, stats: np.ndarray, dark: list[int]) -> list[list[int]]:
    """The dark regions grouped into 8-connected blobs (union-find over touching pairs).

    Regions are 4-connected components, so two of them may still touch diagonally; only
    pairs whose bounding boxes (grown by a pixel) meet are looked at.
    """
    parent = {lab: lab for lab in dark}

    def root(a: int) -> int:
        while parent[a] != a:
            a = parent[a]
        return a

    box = {lab: stats[lab, :4] for lab in dark}
    for i, a in enumerate(dark):
        xa, ya, wa, ha = box[a]
        for b in dark[i + 1:]:
            xb, yb, wb, hb = box[b]
            x0, y0 = max(min(xa, xb) - 1, 0), max(min(ya, yb) - 1, 0)
            if xb > xa + wa or xa > xb + wb or yb > ya + ha or ya > yb + hb:
                continue
            x1, y1 = max(xa + wa, xb + wb) + 1, max(ya + ha, yb + hb) + 1
            sub = labels[y0:y1, x0:x1]
            near = cv2.dilate((sub == a).astype(np.uint8), np.ones((3, 3), np.uint8))
            if np.any(near.astype(bool) & (sub == b)):
                parent[root(b)] = root(a)
    groups: dict[int, list[int]] = {}
    for lab in dark:
        groups.setdefault(root(lab), []).append(lab)
    return list(groups.values())


def _ring(blob: np.ndarray, params: RatioParams) -> np.ndarray:
    """Pixels `ring_gap` to `ring_gap + ring_px` outside a blob: its surround past the edge blur."""
    gap, far = _disc(params.ring_gap), _disc(params.ring_gap + params.ring_px)
    return cv2.dilate(blob, far).astype(bool) & ~cv2.dilate(blob, gap).astype(bool)


@functools.lru_cache(maxsize=8)
def _disc(radius: int) -> np.ndarray:
    """The elliptic structuring element of a radius (made once)."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)


def _refine(
    img: np.ndarray,
    labels: np.ndarray,
    stats: np.ndarray,
    dark: dict[int, np.ndarray],
    params: RatioParams,
) -> np.ndarray:
    """Grow seed blobs over boundary pixels up to the half-ratio brightness of each blob.

    A seed blob is an 8-connected group of dark regions (`_touching`); a blob of one
    region reuses the ring `_dark_regions` drew for it.
    """
    mask = np.zeros(img.shape, np.uint8)
    grow = _disc(3)
    for group in _touching(labels, stats, list(dark)):
        x0, y0 = (int(min(stats[g, k] for g in group)) for k in (0, 1))
        x1, y1 = (int(max(stats[g, k] + stats[g, k + 2] for g in group)) for k in (0, 1))
        x0, y0, x1, y1 = _pad((x0, y0, x1, y1), img.shape, params)
        sub_labels = labels[y0:y1, x0:x1]
        inside = sub_labels == group[0] if len(group) == 1 else np.isin(sub_labels, group)
        blob = inside.astype(np.uint8)
        sub = img[y0:y1, x0:x1]
        inner = quantile(sub[inside], 0.5)
        zone = cv2.dilate(blob, grow).astype(bool)
        ring = dark[group[0]] if len(group) == 1 else _ring(blob, params)
        if not ring.any():
            continue
        outer = quantile(sub[ring], params.surround_quantile)
        level = np.sqrt(inner * outer)  # ratio midpoint: r(level, inner) == r(outer, level)
        grown = (zone & (sub <= level)).astype(np.uint8)
        # keep only what is connected to the seed blob
        m, glabels = cv2.connectedComponents(grown, connectivity=8)
        keep = np.zeros(m, bool)
        keep[glabels[inside]] = True
        keep[0] = False
        mask[y0:y1, x0:x1][keep[glabels]] = 255
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return fill_small_holes(closed, params.max_hole_px)


def fill_small_holes(mask: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill the holes of a mask whose outline encloses up to `max_hole_px`; larger stay open.

    A small hole in a pellet blob is a highlight on the pellet. A larger one is the table
    seen between touching pellets: filled, the cluster search would explain it with a
    pellet lying across the gap. (The outline is the blob's pixels round the hole: its
    area is the hole's and half its rim.)
    """
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return mask
    small = [c for c, h in zip(contours, hierarchy[0], strict=True)
             if h[3] >= 0 and cv2.contourArea(c) <= max_hole_px]
    if not small:
        return mask
    out = mask.copy()
    cv2.drawContours(out, small, -1, 255, thickness=cv2.FILLED)
    return out


def otsu_mask(gray: np.ndarray) -> np.ndarray:
    """Baseline: Otsu's global threshold of the blurred grey image (dark = pellet)."""
    img = cv2.GaussianBlur(gray.astype(np.uint8), (5, 5), 0)
    _, mask = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    return mask


def regions_from_mask(
    mask: np.ndarray, single_area_px: float, min_area_px: int = 60
) -> list[Region]:
    """Connected blobs of a binary mask as Regions; blobs larger than ~1.5 pellets are clusters.

    A region's contour is its outer boundary; its mask leaves out the holes the mask has
    (the table seen between pellets) and the blobs inside them, which are regions of their
    own.
    """
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return []
    parent = hierarchy[0][:, 3]
    out: list[Region] = []
    for k in map(int, np.flatnonzero(parent < 0)):
        c = contours[k]
        area = float(cv2.contourArea(c))
        if area < min_area_px:
            continue
        x, y, w, h = cv2.boundingRect(c)
        sub = np.zeros((h, w), np.uint8)
        cv2.drawContours(sub, [c - [x, y]], -1, 255, thickness=cv2.FILLED)
        holes = np.flatnonzero(parent == k)
        if len(holes):
            filled = np.count_nonzero(sub)
            for j in map(int, holes):  # its holes, without their outlines (the blob's)
                cv2.drawContours(sub, [contours[j] - [x, y]], -1, 0, thickness=cv2.FILLED)
                cv2.drawContours(sub, [contours[j] - [x, y]], -1, 255, thickness=1)
            area -= filled - np.count_nonzero(sub)
            if area < min_area_px:
                continue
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
