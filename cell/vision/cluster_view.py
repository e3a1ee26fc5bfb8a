"""One cluster blob and the verification of pellet hypotheses against it (paper §3.2).

Algorithm 2 hypothesises a pellet from an edge or a circle and keeps it when its
projected silhouette explains the blob. Explaining is counted in pixels, because the
blob's mask is all a black textureless pellet reliably shows: every hypothesis is laid
on the blob as a cylinder silhouette through the calibrated camera, so perspective and a
raised end's magnification are in the prediction, not in a tolerance. The score (`score`)
rewards the unexplained blob pixels it covers and charges for what a real pellet there
would contradict: pixels outside the blob (twice: a pellet cannot be where the table
shows), pixels an earlier pellet explained (a little: pellets do overlap in the image),
and blob pixels left uncovered at the end it was registered to (there the blob is this
pellet's own, so a pellet ending short of it is the wrong one). A silhouette with more
than `MAX_OUTSIDE` of itself outside the blob is no pellet at all.

The view keeps the search's bookkeeping: which blob pixels are unexplained, which an
earlier pellet explained, and caches of what a pose's silhouette is, so that the search,
its branches and the consistency passes (`cell.vision.cluster_settle`) ask again cheaply.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from cell.pellet import SLANT_MIN  # below this inclination a lying pellet is sleeping
from cell.vision.camera import CameraModel
from cell.vision.cluster import EdgeEnd, PoseHypothesis, densify
from cell.vision.geometry import silhouette, wrap_pi
from cell.vision.pose import Detection, PelletSpec, single_area_px
from cell.vision.segmentation import Region

OUTSIDE_WEIGHT = 2.0  # a predicted pixel outside the blob costs two explained ones
OVERLAP_WEIGHT = 0.1  # re-covering a pixel an earlier pellet explained costs a little
END_WEIGHT = 1.0  # a blob pixel left uncovered at the registered end costs one explained
END_BOX = (-2.0, 1.0)  # the end region: from 2 px beyond the tip to a radius inside
MAX_OUTSIDE = 0.12  # share of a silhouette allowed outside the blob
FREE_PX = 1.5  # an outline this close to the blob's is on it

# what the view has explained: (remaining, explained, label), restored to search again
Bookkeeping = tuple[np.ndarray, np.ndarray, np.ndarray]


class BlobView:
    """One cluster blob (a padded crop of the frame), and which of it the pellets found explain."""

    PAD = 6

    def __init__(self, gray: np.ndarray, region: Region, cam: CameraModel, spec: PelletSpec):
        x, y, w, h = region.bbox
        p = self.PAD
        self.cam, self.spec = cam, spec
        self._frame = gray
        self.off = np.array([x - p, y - p], np.float64)
        self.mask = cv2.copyMakeBorder(region.mask, p, p, p, p, cv2.BORDER_CONSTANT, value=0) > 0
        self.remaining = self.mask.copy()
        self.explained = np.zeros_like(self.mask)
        f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
        self.length_px, self.radius_px = spec.length * f_px, spec.diameter / 2 * f_px
        self.single = single_area_px(cam, spec)
        contours, tree = cv2.findContours(
            self.mask.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE
        )
        self.outline = np.vstack([np.zeros((0, 2))] + [c.reshape(-1, 2) for c in contours])
        # the table seen between the blob's pellets: its sides are pellets' sides
        self.holes: list[np.ndarray] = [] if tree is None else [
            c for c, t in zip(contours, tree[0], strict=True) if t[3] >= 0]
        grid = np.indices(self.mask.shape, np.float32)
        self._xx: np.ndarray = grid[1]
        self._yy: np.ndarray = grid[0]
        self._label = self.mask.astype(np.uint8)
        self._ends: dict[tuple[object, ...], EdgeEnd] = {}
        self._rasters: dict[bytes, np.ndarray] = {}  # a pose's raster, by its centre and axis

    def score(self, hyp: PoseHypothesis, poly: np.ndarray | None = None) -> PoseHypothesis:
        """Fill in how well the hypothesis' silhouette explains the blob (its gain).

        gain = unexplained blob pixels it covers − 2 × its pixels outside the blob
        − 0.1 × blob pixels an earlier pellet explained − the blob pixels it leaves
        uncovered at the end it was registered to (there the blob is this pellet's own:
        a flat end's corners, a slant's rounded cap).
        """
        if poly is None:
            poly = silhouette(self.cam, hyp.center, hyp.axis, self.spec.diameter, self.spec.length)
        return self.score_many([hyp], [poly])[0]

    def score_many(
        self, hyps: list[PoseHypothesis], polys: list[np.ndarray]
    ) -> list[PoseHypothesis]:
        """`score` of many hypotheses, their silhouettes laid on the crop all at once."""
        bounds, areas, quarter, cuts = self._layout(polys)
        label = self._label
        calc_hist, fill_poly, count = cv2.calcHist, cv2.fillPoly, cv2.countNonZero
        for k, hyp in enumerate(hyps):
            x0, y0, x1, y1 = bounds[k]
            area = areas[k]
            if x1 <= x0 or y1 <= y0 or area <= 0:
                hyp.gain, hyp.inside = -math.inf, 0.0
                continue
            sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
            fill_poly(sub, [quarter[cuts[k] : cuts[k + 1]]], 1, shift=2)
            # 0: outside the blob, 1: unexplained blob, 2: explained by an earlier pellet,
            # 3: blob pixels the last removal's opening dropped (neither)
            hist = calc_hist([label[y0:y1, x0:x1]], [0], sub, [4], [0, 4])
            h0, h1, h2, h3 = hist.ravel().tolist()
            outside = h0 + max(area - (h0 + h1 + h2 + h3), 0.0)
            missed = 0
            e = hyp.end
            if e is not None:
                ex0, ey0 = e.origin
                ex1, ey1 = ex0 + e.blob.shape[1], ey0 + e.blob.shape[0]
                ix0, iy0, ix1, iy1 = max(x0, ex0), max(y0, ey0), min(x1, ex1), min(y1, ey1)
                covered = 0
                if ix1 > ix0 and iy1 > iy0:
                    covered = count(
                        sub[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
                        & e.blob[iy0 - ey0 : iy1 - ey0, ix0 - ex0 : ix1 - ex0]
                    )
                missed = e.pixels - covered
            hyp.gain = h1 - OUTSIDE_WEIGHT * outside - OVERLAP_WEIGHT * h2 - END_WEIGHT * missed
            hyp.inside = 1.0 - outside / max(area, 1.0)
        return hyps

    def _layout(
        self, polys: list[np.ndarray]
    ) -> tuple[list[list[int]], list[float], np.ndarray, list[int]]:
        """Silhouettes on the crop: boxes [x0, y0, x1, y1], areas, quarter-pixel points, cuts.

        The areas are the shoelace formula's (cv2.contourArea's, of the float32 points);
        polygon k's points are quarter[cuts[k] : cuts[k + 1]], relative to its box.
        """
        h, w = self.mask.shape
        if len(polys) == 1:  # most scores are of one silhouette: no segment bookkeeping
            cat = polys[0].astype(np.float64) - self.off
            x0, y0 = np.floor(cat.min(axis=0)).tolist()
            x1, y1 = np.ceil(cat.max(axis=0)).tolist()
            box = [max(int(x0), 0), max(int(y0), 0), min(int(x1) + 1, w), min(int(y1) + 1, h)]
            xy = cat.astype(np.float32).astype(np.float64)
            nxt = np.concatenate([xy[1:], xy[:1]])
            cross = xy[:, 0] * nxt[:, 1] - nxt[:, 0] * xy[:, 1]
            area = float(np.abs(np.add.reduceat(cross, [0]))[0] / 2)
            quarter = np.round((cat - np.array(box[:2])) * 4).astype(np.int32)
            return [box], [area], quarter, [0, len(cat)]
        sizes = [len(p) for p in polys]
        cat = np.concatenate(polys).astype(np.float64) - self.off
        starts = np.cumsum([0, *sizes[:-1]])
        lo = np.maximum(np.floor(np.minimum.reduceat(cat, starts, axis=0)).astype(np.int64), 0)
        hi = np.ceil(np.maximum.reduceat(cat, starts, axis=0)).astype(np.int64) + 1
        np.minimum(hi, [w, h], out=hi)
        xy = cat.astype(np.float32).astype(np.float64)
        nxt = np.arange(1, len(xy) + 1)
        nxt[starts + np.array(sizes) - 1] = starts
        cross = xy[:, 0] * xy[nxt, 1] - xy[nxt, 0] * xy[:, 1]
        areas = (np.abs(np.add.reduceat(cross, starts)) / 2).tolist()
        quarter = np.round((cat - np.repeat(lo, sizes, axis=0)) * 4).astype(np.int32)
        bounds = np.concatenate([lo, hi], axis=1).tolist()  # Python ints: quicker to slice by
        return bounds, areas, quarter, [*starts.tolist(), len(cat)]

    def edge_end(self, tip: np.ndarray, d: np.ndarray, n: np.ndarray) -> EdgeEnd:
        """An edge's end, with the blob pixels a pellet ending there must cover (made once)."""
        key = (*np.round(tip, 3).tolist(), *np.round(d, 5).tolist(), *np.round(n, 5).tolist())
        if key in self._ends:
            return self._ends[key]
        r = self.radius_px
        along = (END_BOX[0], END_BOX[1] * r)
        (tx, ty), (dx, dy), (nx, ny) = tip.tolist(), d.tolist(), n.tolist()
        cx = [tx + dx * t + nx * s for t in along for s in (-1.0, 2 * r + 1)]
        cy = [ty + dy * t + ny * s for t in along for s in (-1.0, 2 * r + 1)]
        h, w = self.mask.shape
        x0, y0 = min(max(math.floor(min(cx)), 0), w), min(max(math.floor(min(cy)), 0), h)
        x1, y1 = min(max(math.ceil(max(cx)) + 1, 0), w), min(max(math.ceil(max(cy)) + 1, 0), h)
        xx, yy = self._xx[y0:y1, x0:x1] - tip[0], self._yy[y0:y1, x0:x1] - tip[1]
        t, a = xx * d[0] + yy * d[1], xx * n[0] + yy * n[1]
        box = (t >= along[0]) & (t <= along[1]) & (a >= -1.0) & (a <= 2 * r + 1)
        blob = (box & self.mask[y0:y1, x0:x1]).view(np.uint8)
        end = EdgeEnd(tip, d, n, blob, (x0, y0), int(np.count_nonzero(blob)), tuple(key))
        self._ends[key] = end
        return end

    def remove(self, hyp: PoseHypothesis) -> None:
        """Mark a found pellet's silhouette (a little enlarged) as explained."""
        poly = silhouette(
            self.cam, hyp.center, hyp.axis, self.spec.diameter * 1.05, self.spec.length * 1.02
        )
        drawn = np.zeros(self.mask.shape, np.uint8)
        cv2.fillPoly(drawn, [np.round((poly - self.off) * 4).astype(np.int32)], 1, shift=2)
        self.explained = self.explained | ((drawn > 0) & self.mask)  # new: `_Step`s keep the old
        left = (self.remaining & (drawn == 0)).astype(np.uint8)
        self.remaining = cv2.morphologyEx(left, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
        label = np.where(self.remaining, 1, np.where(self.explained, 2, 3)).astype(np.uint8)
        label[~self.mask] = 0
        self._label = label

    def snapshot(self) -> Bookkeeping:
        """What is explained now, to `restore` later (the arrays are never changed in place)."""
        return self.remaining, self.explained, self._label

    def restore(self, state: Bookkeeping) -> None:
        """Back to what was explained at a `snapshot`."""
        self.remaining, self.explained, self._label = state

    def start_from(self, keep: list[PoseHypothesis]) -> None:
        """What the search leaves unexplained when it has kept the pellets `keep`."""
        self.remaining = self.mask.copy()
        self.explained = np.zeros_like(self.mask)
        self._label = self.mask.astype(np.uint8)
        for h in keep:
            self.remove(h)

    def fix(self, others: np.ndarray) -> None:
        """What is left to explain when the pellets covering the crop pixels `others` are fixed."""
        self.remaining = self.mask & ~others
        self.explained = self.mask & others
        label = np.where(others, 2, 1).astype(np.uint8)
        label[~self.mask] = 0
        self._label = label

    def covered(self, hyps: list[PoseHypothesis]) -> np.ndarray:
        """The crop pixels the hypotheses' silhouettes cover (a new array)."""
        union = np.zeros(self.mask.shape, bool)
        for h in hyps:
            union |= self.raster(h)
        return union

    def unexplained(self, hyps: list[PoseHypothesis]) -> float:
        """Blob pixels no pellet covers, + 2 × pellet pixels outside the blob."""
        union = self.covered(hyps)
        return float(np.count_nonzero(self.mask & ~union)
                     + OUTSIDE_WEIGHT * np.count_nonzero(union & ~self.mask))

    def free_share(self, poly: np.ndarray) -> float:
        """Share of a silhouette's outline (frame pixels) that runs on the blob's outline."""
        pts = densify(poly - self.off, 1.0)
        lo, hi = pts.min(axis=0) - FREE_PX, pts.max(axis=0) + FREE_PX
        near = self.outline[np.all((self.outline >= lo) & (self.outline <= hi), axis=1)]
        if not len(near):
            return 0.0
        d = np.min(np.hypot(*(pts[:, None] - near[None]).transpose(2, 0, 1)), axis=1)
        return float(np.mean(d < FREE_PX))

    def frame_outline(self) -> np.ndarray:
        """The blob's outline in frame pixels, without the stretches the frame's border cuts."""
        pts = self.outline + self.off
        h, w = self._frame.shape[:2]
        ok = (pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < w - 1) & (pts[:, 1] < h - 1)
        return np.asarray(pts[ok], np.float64)

    def raster(self, hyp: PoseHypothesis) -> np.ndarray:
        """A hypothesis' silhouette as a crop-sized boolean image (read-only, made once a pose).

        The consistency passes ask again and again for the same pellets' rasters.
        """
        key = hyp.center.tobytes() + hyp.axis.tobytes()
        img = self._rasters.get(key)
        if img is None:
            poly = silhouette(self.cam, hyp.center, hyp.axis, self.spec.diameter,
                              self.spec.length)
            drawn = np.zeros(self.mask.shape, np.uint8)
            cv2.fillPoly(drawn, [np.round((poly - self.off) * 4).astype(np.int32)], 1, shift=2)
            img = drawn > 0
            img.flags.writeable = False
            self._rasters[key] = img
        return img

    def poly(self, hyp: PoseHypothesis) -> np.ndarray:
        """A hypothesis' silhouette in the crop's pixels."""
        poly = silhouette(self.cam, hyp.center, hyp.axis, self.spec.diameter, self.spec.length)
        return poly - self.off

    def gray_crop(self) -> np.ndarray:
        """The grey image under the view's crop (white outside the frame)."""
        h, w = self.mask.shape
        x0, y0 = int(self.off[0]), int(self.off[1])
        out = np.full((h, w), 255.0, np.float32)
        gx0, gy0 = max(x0, 0), max(y0, 0)
        gx1, gy1 = min(x0 + w, self._frame.shape[1]), min(y0 + h, self._frame.shape[0])
        out[gy0 - y0 : gy1 - y0, gx0 - x0 : gx1 - x0] = self._frame[gy0:gy1, gx0:gx1]
        return out

    def detection(self, hyp: PoseHypothesis) -> Detection:
        """A found pellet as a Detection (world frame)."""
        px = self.cam.project(hyp.center[None])[0]
        if hyp.state == "standing":
            return Detection(
                "standing", (px[0], px[1]), tuple(hyp.center), None, math.pi / 2, True,
                "heuristic", hyp.inside,
            )
        slant = hyp.inclination >= SLANT_MIN
        yaw = math.atan2(hyp.axis[1], hyp.axis[0])
        return Detection(
            "slant" if slant else "sleeping",
            (px[0], px[1]),
            tuple(hyp.center),
            wrap_pi(yaw),
            hyp.inclination if slant else 0.0,
            True,
            "heuristic",
            hyp.inside,
            hyp.rise_yaw % (2 * math.pi) if slant and hyp.rise_yaw is not None else None,
        )
