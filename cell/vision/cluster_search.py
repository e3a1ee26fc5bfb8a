"""Pellets in a cluster blob by the longest-edge heuristic (paper §3.2, Algorithm 2).

Hypothesise and verify, one pellet at a time:

1. Polygon. The unexplained part of the cluster's mask is traced and approximated by a
   polygon (Douglas–Peucker); its longest edges (`EDGES_TRIED`, more in blobs of many
   pellets: `_ClusterView.tried`), each refined by a line
   fit to the contour points along it, are taken in turn as the long side of a pellet.
   Pieces of the mask that a pellet lying across another cut apart are joined by their
   convex hull, so the pellet underneath still shows its sides.
2. Edge hypotheses, two-stage centre. From either end of an edge: where the pellet ends
   (the extreme of the outline in the pellet's strip near the vertex), then half a
   pellet along the edge and a radius across it, towards the inside. This is done in the
   world (`register_to_edge`): the side generator's ends are put on the edge, each at its
   own height, and the pellet slides along the edge until its predicted end meets the
   observed one, so perspective and a raised end's magnification are modelled. Each end
   proposes a sleeping pellet and slant ones rising away from or towards it, at a few
   inclinations and at the one the foreshortened edge gives (a side L·cos θ long).
3. Hough correction. A Hough circle in the unexplained mask proposes a standing pellet
   whose top face (or, far from the image centre, bottom face) it is; its centre is
   refitted to the outline around it when that outline is a face's radius.
4. Verification. Every hypothesis is projected as a cylinder silhouette and scored
   against the mask: unexplained pixels it covers, minus twice its pixels outside the
   mask, minus a little for pixels an earlier pellet explained, minus the mask pixels it
   leaves uncovered at the end it was registered to (a flat end's corners, a slant's
   rounded cap). A hypothesis with more than `MAX_OUTSIDE` of its silhouette outside the
   mask is rejected, e.g. a slant's raised end face that Hough takes for a standing
   pellet. A slant must lean on something (the mask reaches out from under its upper
   half) and explain clearly more than the best flat hypothesis.
5. The best hypothesis is kept, its silhouette removed from the mask, and the search
   repeats until what is left is too small or nothing explains it.
6. Search again. Greedy coverage has one blind spot: inside a blob nearly every proposal
   lies wholly in the mask, so a silhouette straddling two pellets (its side along one's,
   its end along the other's) covers as much as either, and a slant's foreshortened
   silhouette covers less. Kept, the straddler leaves pieces no pellet explains. So when
   the consistent result (below) leaves much of the blob unexplained (`RETRY_LEFT`), the
   search is run again from its closest call, keeping at that step another pellet than it
   did (`ALTERNATIVES`; a slant need not beat lying flat there); the new search's own close
   calls join those still to try, and the result that explains the blob best is kept. Only
   in small blobs (`BRANCH_PELLETS`), and for a few times the first search's steps
   (`BRANCH_STEPS`): in a pile of many, what is left is mostly pellets buried under
   others, which no other choice uncovers, and every search again costs the rest of one.

Then the found pellets are made physically consistent (`_ClusterView.settle`): two
lying pellets whose silhouettes overlap cannot both lie flat, so one rests on the other,
and a slant resting on a sleeping pellet touches it: its axis passes one diameter from
the support's axis, which fixes its inclination far better than its silhouette does.
But its axis is still the edge's it was registered to, a few degrees off where its
support breaks that edge up, and then it may explain less than lying flat from the same
end: so when the two come close (`CLOSE_CALL`), both are first refined against the
outline, as below, and the flat one must still lose by the slant's margin.
A standing pellet's silhouette is about half a lying one's, so the greedy order (biggest
gain first) may keep a lying pellet straddling one and its neighbour, in blobs of any
size (the search again runs in small ones only). So a Hough circle whose standing
silhouette runs mostly on the blob's outline, and which a lying pellet covers, is tried
as a standing pellet, the rest of that pellet found again and the blob settled again;
kept if it explains the blob better (`_stand_up`).
Last, every lying pellet is refined against the blob's outline where that outline is
its own (`cell.vision.refine`): one edge's side placed it, all its free sides and ends
measure it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from cell.pellet import SLANT_MIN  # below this inclination a lying pellet is sleeping
from cell.vision.camera import CameraModel
from cell.vision.cluster import (
    EdgeEnd,
    PoseHypothesis,
    align_to_outline,
    densify,
    edge_support,
    occlusion_edges,
    register_to_edge,
    segment_distance,
    strip_extremes,
)
from cell.vision.geometry import silhouette, silhouettes, wrap_pi
from cell.vision.pose import (
    Detection,
    PelletSpec,
    blob_axis,
    hough_circles,
    single_area_px,
    top_radius_px,
)
from cell.vision.refine import refine_cluster, refine_proposals
from cell.vision.segmentation import Region

_UP = np.array([0.0, 0.0, 1.0])
EDGES_TRIED = 4  # longest polygon edges that propose pellets, per step (small blobs)
PAIRS_REFINED = 2  # edge ends whose slant inclinations are all tried (small blobs)
SMALL_BLOB = 3.0  # pellet areas: a blob this small or smaller tries only the above
PIECE_EDGES = 3  # longest edges of each piece of the unexplained blob, tried besides those
EDGES_PER_PELLET = 2.0  # more edges tried per pellet area beyond SMALL_BLOB (dense trays)
PAIRS_PER_PELLET = 0.5  # more edge ends refined per pellet area beyond SMALL_BLOB
SLANT_GRID = tuple(math.radians(a) for a in (30.0, 45.0, 60.0))
OUTSIDE_WEIGHT = 2.0  # a predicted pixel outside the blob costs two explained ones
OVERLAP_WEIGHT = 0.1  # re-covering a pixel an earlier pellet explained costs a little
END_WEIGHT = 1.0  # a blob pixel left uncovered at the registered end costs one explained
END_BOX = (-2.0, 1.0)  # the end region: from 2 px beyond the tip to a radius inside
MAX_OUTSIDE = 0.12  # share of a silhouette allowed outside the blob
ORDER_EVIDENCE = 1.2  # × the brightness step: what the swapped pair's occluding outline shows
ORDER_MARGIN = 0.05  # × one pellet's area: how much worse the swapped pair may explain the blob
MIN_GAIN = 0.2  # × one pellet's image area: a weaker best hypothesis ends the search
SLANT_MARGIN = 0.03  # × one pellet's area: what a slant must explain beyond lying flat
RETRY_LEFT = 0.3  # × one pellet's area: a blob left this unexplained is searched again
ALTERNATIVES = 2  # hypotheses per step the search might have kept instead
BRANCH_STEPS = 5  # × the first search's steps: what all the searches again take, at most
BRANCH_PELLETS = 4  # a blob the search found more pellets in is not searched again
STAND_COVER = 0.6  # × a standing silhouette: a lying pellet covering this much straddles it
STAND_MARGIN = 0.05  # × one pellet's area: how much better a standing pellet must explain
STAND_FREE = 0.6  # share of its outline on the blob's: a standing pellet, not a raised end
FREE_PX = 1.5  # an outline this close to the blob's is on it
SAME_TURN_DEG = 10.0  # two hypotheses closer in axis, place and tilt are one pellet
SAME_TILT_DEG = 20.0
CLOSE_CALL = 0.1  # × one pellet's area: a slant and a flat offer this close are refined
CONFLICT = 0.1  # × one pellet's area: two flat pellets' silhouettes overlap no more


@dataclass
class _Step:
    """One step of the greedy search: what was unexplained, the kept hypothesis, the ranking."""

    state: tuple[np.ndarray, np.ndarray, np.ndarray]  # remaining, explained, label before it
    pick: PoseHypothesis
    ranked: list[PoseHypothesis]  # the step's hypotheses inside the blob, best first


class _ClusterView:
    """One cluster blob (a padded crop of the frame) and the pellets found in it so far."""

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
        centroid = blob_axis(region.mask)[0] + [x, y]
        self.r_top = top_radius_px(cam, spec, centroid)
        found = hough_circles(gray, region.mask, self.r_top, (x, y))
        self.circles = [(u - self.off[0], v - self.off[1], rr) for u, v, rr in found]
        contours, _ = cv2.findContours(
            self.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        self.outline = np.vstack([np.zeros((0, 2))] + [c.reshape(-1, 2) for c in contours])
        grid = np.indices(self.mask.shape, np.float32)
        self._xx: np.ndarray = grid[1]
        self._yy: np.ndarray = grid[0]
        self._label = self.mask.astype(np.uint8)
        self._ends: dict[tuple[object, ...], EdgeEnd] = {}
        self._contacts: dict[tuple[object, ...], float | None] = {}
        self._standing: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}  # per circle
        self._registered: dict[tuple[object, ...], tuple[np.ndarray, ...]] = {}
        self._rasters: dict[bytes, np.ndarray] = {}  # a pose's raster, by its centre and axis

    # -- verification ----------------------------------------------------------------------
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

    # -- hypotheses ------------------------------------------------------------------------
    def edges(
        self, contours: Sequence[np.ndarray] | None = None
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """The longest edges of the unexplained blob's polygon(s), as (a, b, p0, u, n) lines.

        Each Douglas–Peucker edge a→b is refined by a line fit (p0, unit u) to the contour
        points along its middle; n is its normal into the polygon. Pieces of the blob that
        a pellet lying across another left apart are also joined by their convex hull, so
        the pellet underneath still shows its long edges. The longest edges of all shapes
        are tried (`tried`), and each piece's own longest `PIECE_EDGES` too: the hulls'
        edges span the gaps between pieces and are the longest, so once the search has cut
        a blob into pieces they would crowd out the sides of the pellets left in the
        pieces. `contours` are the unexplained blob's outer contours when the caller has
        them already.
        """
        if contours is None:
            contours, _ = cv2.findContours(
                self.remaining.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
            )
        pieces = [c.reshape(-1, 2) for c in contours if cv2.contourArea(c) >= 0.08 * self.single]
        shapes = [c for c in pieces if cv2.contourArea(c) >= 0.2 * self.single]
        n_pieces = len(shapes)  # shapes[:n_pieces] are pieces, the rest hulls of two
        for i in range(len(pieces)):
            for j in range(i + 1, len(pieces)):
                gap = np.min(np.hypot(*(pieces[i][:, None] - pieces[j][None]).transpose(2, 0, 1)))
                if gap < self.length_px:
                    hull = cv2.convexHull(np.vstack([pieces[i], pieces[j]])).reshape(-1, 2)
                    shapes.append(densify(hull).round().astype(np.int32))
        found = []
        for shape, contour in enumerate(shapes):
            eps = max(2.0, 0.12 * self.radius_px)
            poly = cv2.approxPolyDP(contour.reshape(-1, 1, 2), eps, True)
            poly = poly.reshape(-1, 2).astype(np.float64)
            if len(poly) < 3:
                continue
            x, y = poly[:, 0], poly[:, 1]
            sign = 1.0 if float(x @ np.roll(y, -1) - np.roll(x, -1) @ y) > 0 else -1.0
            pts = contour.reshape(-1, 2).astype(np.float64)
            for i in range(len(poly)):
                a, b = poly[i], poly[(i + 1) % len(poly)]
                if np.hypot(*(b - a)) >= 1.6 * self.radius_px:
                    found.append((float(np.hypot(*(b - a))), shape, a, b, pts, sign))
        found.sort(key=lambda e: -e[0])
        n_tried = self.tried(EDGES_TRIED, EDGES_PER_PELLET)
        per_piece = [0] * n_pieces
        out = []
        for rank, (_, shape, a, b, pts, sign) in enumerate(found):
            own = shape < n_pieces and per_piece[shape] < PIECE_EDGES
            if shape < n_pieces:
                per_piece[shape] += 1
            if rank < n_tried or own:
                p0, u = _fit_edge(pts, a, b)
                out.append((a, b, p0, u, sign * np.array([-u[1], u[0]])))
        return out

    def tried(self, base: int, per_pellet: float) -> int:
        """How many edges (or ends) a step tries: `base`, more in a blob of many pellets.

        A blob of many pellets has many long edges, and the pellets the longest ones
        belong to are not always those that explain the blob best (a slant's foreshortened
        side is short): beyond `SMALL_BLOB` pellet areas, `per_pellet` more per area.
        """
        pellets = np.count_nonzero(self.remaining) / self.single
        return base + math.ceil(per_pellet * max(pellets - SMALL_BLOB, 0.0))

    def tips(
        self, pts: np.ndarray, edges: Sequence[tuple[np.ndarray, ...]]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(tip, d, n) of both ends of every edge: where a pellet seen along it ends.

        At each end, the extreme of the blob's outline inside the pellet's strip near the
        vertex (on the edge line): a sleeping pellet's flat end, a slant pellet's rounded
        cap, or the vertex itself when a neighbour hides the end. All ends' strips at once.
        """
        if not edges:
            return []
        r = self.radius_px
        ends = [(p0, d, n, float((vertex - p0) @ d))
                for a, b, p0, u, n in edges for vertex, d in ((a, u), (b, -u))]
        t_v = np.array([e[3] for e in ends])
        windows = np.stack([t_v - 1.3 * r, t_v + 0.6 * r], axis=1)
        t = strip_extremes(pts, np.array([e[0] for e in ends]), np.array([e[1] for e in ends]),
                           np.array([e[2] for e in ends]), (0.3 * r, 1.7 * r), windows)
        t = np.where(np.isnan(t), t_v, t).tolist()
        return [(p0 + d * tk, d, n) for (p0, d, n, _), tk in zip(ends, t, strict=True)]

    def lying(self, wanted: list[tuple[EdgeEnd, float, bool]]) -> list[PoseHypothesis]:
        """Lying pellets registered to edge ends, scored against the blob.

        `wanted` lists (edge end, inclination, rising away from the end) to try.
        """
        if not wanted:
            return []
        keys = [(*e.key, round(th, 5), aw) for e, th, aw in wanted]
        todo = [i for i, key in enumerate(keys) if key not in self._registered]
        if todo:  # registration depends on the edge end only: edges a removal left alone recur
            e = [wanted[i][0] for i in todo]
            centers, axes = register_to_edge(
                self.cam, self.spec, np.array([x.tip for x in e]) + self.off,
                np.array([x.d for x in e]), np.array([x.n for x in e]),
                np.array([wanted[i][1] for i in todo]), np.array([wanted[i][2] for i in todo]),
            )
            polys = silhouettes(self.cam, centers, axes, self.spec.diameter, self.spec.length)
            for i, c, a, poly in zip(todo, centers, axes, polys, strict=True):
                self._registered[keys[i]] = (c, a, poly)
        out, polys = [], []
        for key, (end, th, aw) in zip(keys, wanted, strict=True):
            c, a, poly = self._registered[key]
            rise = None
            if th > 0:
                rise = math.atan2(a[1], a[0]) if aw else math.atan2(-a[1], -a[0])
            out.append(PoseHypothesis("lying", c, a, th, rise, away=aw, end=end))
            polys.append(poly)
        return self.score_many(out, polys)

    def standing(self) -> list[PoseHypothesis]:
        """Standing pellets at the Hough circles in the unexplained blob (the paper's step 3).

        The circles' radii are within 20 % of a top face's (`hough_circles`). A circle is
        a standing pellet's top face or, far from the image centre where the pellet's side
        shows, its bottom face: both are proposed. One whose silhouette is mostly in the
        blob is slid on the table until its outline meets the blob's where the blob's is
        free (`align_to_outline`). Like every hypothesis, it is then scored against the blob.
        """
        out, polys = [], []
        for k, (cu, cv_, _cr) in enumerate(self.circles):
            if not _mask_at(self.remaining, np.array([cu, cv_])):
                continue
            for center, poly in self._standing_at(k):
                out.append(PoseHypothesis("standing", center, _UP, math.pi / 2))
                polys.append(poly)
        return self.score_many(out, polys) if out else []

    def _standing_at(self, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre, silhouette) of the standing pellets circle k may be (cached per cluster)."""
        if k in self._standing:
            return self._standing[k]
        u, v = self.circles[k][:2]
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for z in (self.spec.length, 0.0):
            face = self.cam.pixel_to_plane(np.array([[u, v]]) + self.off, z)[0]
            center = np.array([face[0], face[1], self.spec.length / 2])
            poly = silhouette(self.cam, center, _UP, self.spec.diameter, self.spec.length)
            if out and np.hypot(*(self.cam.project(center[None])[0] - out[0][2])) < 1.0:
                break  # near the image centre both faces are seen at the same place
            if self.score(PoseHypothesis("standing", center, _UP), poly).inside >= 0.75:
                for _ in range(3):
                    shift = align_to_outline(poly - self.off, self.outline, 2.5)
                    if shift is None or np.hypot(*shift) < 0.02:
                        break
                    top = self.cam.project((center + _UP * self.spec.length / 2)[None])
                    a, b = self.cam.pixel_to_plane(np.vstack([top, top + shift]), self.spec.length)
                    center[:2] += (b - a)[:2]
                    poly = silhouette(self.cam, center, _UP, self.spec.diameter, self.spec.length)
            out.append((center, poly, self.cam.project(center[None])[0]))
        self._standing[k] = [(c, p) for c, p, _ in out]
        return self._standing[k]

    def best(self) -> PoseHypothesis | None:
        """The hypothesis that explains most of the unexplained blob."""
        return self.ranked()[0]

    def ranked(self) -> tuple[PoseHypothesis | None, list[PoseHypothesis]]:
        """The best hypothesis of the unexplained blob, and all those inside it, best first.

        Each of the longest edges proposes, from each of its ends, a sleeping pellet and
        slant ones (two-stage centre); the ends whose proposals explain most get the full
        inclination search. Hough circles propose standing pellets. The best must, if a
        slant, lean on another pellet and explain clearly more than the best flat one.
        """
        contours, _ = cv2.findContours(
            self.remaining.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        edges = self.edges(contours)
        if not contours:
            return None, []
        pts = np.vstack([c.reshape(-1, 2) for c in contours]).astype(np.float64)
        ends = [self.edge_end(tip, d, n) for tip, d, n in self.tips(pts, edges)]
        mid = SLANT_GRID[len(SLANT_GRID) // 2]
        hyps = self.lying([(e, th, True) for e in ends for th in (0.0, mid)])
        # the slant inclinations in full, for the edge ends that explain most
        ranked: list[int] = []
        for k in sorted(range(len(hyps)), key=lambda k: -hyps[k].gain):
            if k // 2 not in ranked:
                ranked.append(k // 2)
        wanted = [
            (ends[i], th, away)
            for i in ranked[: self.tried(PAIRS_REFINED, PAIRS_PER_PELLET)]
            for th in (*SLANT_GRID, self.foreshortened(edges[i // 2]))
            for away in (True, False)
            if (th != mid or not away) and th >= SLANT_MIN
        ]
        hyps += self.lying(wanted)
        hyps += self.standing()
        ok = sorted((h for h in hyps if h.inside >= 1 - MAX_OUTSIDE), key=lambda h: -h.gain)
        flat = max((h.gain for h in ok if h.inclination == 0), default=-math.inf)
        for top in ok:
            slant = top.state == "lying" and top.inclination > 0
            # a slant must lean on something, and explain clearly more than lying flat
            if slant and (top.gain < flat + SLANT_MARGIN * self.single or not self.supported(top)):
                continue
            return top, ok
        return None, ok

    def search(self, limit: int, first: PoseHypothesis | None = None) -> list[_Step]:
        """The greedy search from the view's state: the best hypothesis kept, removed, again.

        `first`, a hypothesis of the view's state, is kept first whatever the ranking says.
        Ends when what is left is too small or its best hypothesis explains too little.
        """
        steps: list[_Step] = []
        for _ in range(limit):
            if np.count_nonzero(self.remaining) < 0.35 * self.single:
                break
            state = (self.remaining, self.explained, self._label)
            hyp, ranked = (first, []) if first is not None else self.ranked()
            first = None
            if hyp is None or hyp.gain < MIN_GAIN * self.single:
                break
            steps.append(_Step(state, hyp, ranked))
            self.remove(hyp)
        return steps

    def restore(self, step: _Step) -> None:
        """Back to what was unexplained before a step of the search."""
        self.remaining, self.explained, self._label = step.state

    def start_from(self, keep: list[PoseHypothesis]) -> None:
        """What the search leaves unexplained when it has kept the pellets `keep`."""
        self.remaining = self.mask.copy()
        self.explained = np.zeros_like(self.mask)
        self._label = self.mask.astype(np.uint8)
        for h in keep:
            self.remove(h)

    def free_share(self, poly: np.ndarray) -> float:
        """Share of a silhouette's outline (frame pixels) that runs on the blob's outline."""
        pts = densify(poly - self.off, 1.0)
        lo, hi = pts.min(axis=0) - FREE_PX, pts.max(axis=0) + FREE_PX
        near = self.outline[np.all((self.outline >= lo) & (self.outline <= hi), axis=1)]
        if not len(near):
            return 0.0
        d = np.min(np.hypot(*(pts[:, None] - near[None]).transpose(2, 0, 1)), axis=1)
        return float(np.mean(d < FREE_PX))

    def alternatives(self, steps: list[_Step]) -> list[tuple[int, PoseHypothesis]]:
        """(step, hypothesis) the search might have kept instead, the closest calls first.

        At each step, the best `ALTERNATIVES` hypotheses other than the kept one, each a
        different pellet from it and from one another (`_same`); a slant among them must
        lean on something, but need not beat lying flat.
        """
        out: list[tuple[float, int, PoseHypothesis]] = []
        for k, step in enumerate(steps):
            taken = [step.pick]
            for h in step.ranked:
                if len(taken) > ALTERNATIVES or h.gain < MIN_GAIN * self.single:
                    break
                if any(self._same(h, t) for t in taken):
                    continue
                if h.state == "lying" and h.inclination > 0 and not self.supported(h):
                    continue
                taken.append(h)
                out.append((step.pick.gain - h.gain, k, h))
        out.sort(key=lambda o: o[0])
        return [(k, h) for _, k, h in out]

    def _same(self, a: PoseHypothesis, b: PoseHypothesis) -> bool:
        """Whether two hypotheses are about the same pellet: place, axis and inclination."""
        if a.state != b.state:
            return False
        pa, pb = self.cam.project(np.vstack([a.center, b.center]))
        turn = abs(wrap_pi(math.atan2(a.axis[1], a.axis[0]) - math.atan2(b.axis[1], b.axis[0])))
        turn = min(turn, math.pi - turn)  # an axis either way round
        return bool(np.hypot(*(pa - pb)) < 0.5 * self.radius_px
                    and turn < math.radians(SAME_TURN_DEG)
                    and abs(a.inclination - b.inclination) < math.radians(SAME_TILT_DEG))

    def unexplained(self, hyps: list[PoseHypothesis]) -> float:
        """Blob pixels no pellet covers, + 2 × pellet pixels outside the blob."""
        union = np.zeros(self.mask.shape, bool)
        for h in hyps:
            union |= self.raster(h)
        return float(np.count_nonzero(self.mask & ~union)
                     + OUTSIDE_WEIGHT * np.count_nonzero(union & ~self.mask))

    def supported(self, hyp: PoseHypothesis) -> bool:
        """Whether another pellet shows under a slant hypothesis' upper half (it leans on one).

        The blob must reach out of the silhouette's upper half: a band half a radius wide
        around it must hold at least a quarter of a pellet's width × the band in blob pixels.
        """
        poly = silhouette(self.cam, hyp.center, hyp.axis, self.spec.diameter, self.spec.length)
        poly = poly - self.off
        band = max(int(round(0.5 * self.radius_px)), 2)
        x0, y0 = np.floor(poly.min(axis=0)).astype(int) - band
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int) + band + 1
        h, w = self.mask.shape
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return False
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(sub, [np.round((poly - [x0, y0]) * 4).astype(np.int32)], 1, shift=2)
        shell = cv2.dilate(sub, np.ones((5, 5), np.uint8))  # the segmentation's own slack
        ring = (cv2.dilate(sub, np.ones((2 * band + 5, 2 * band + 5), np.uint8)) > 0) & (shell == 0)
        up = hyp.axis if hyp.axis[2] > 0 else -hyp.axis
        ends = self.cam.project(np.vstack([hyp.center, hyp.center + up * self.spec.length / 2]))
        ends -= self.off
        xx, yy = self._xx[y0:y1, x0:x1] - ends[0][0], self._yy[y0:y1, x0:x1] - ends[0][1]
        upper = xx * (ends[1][0] - ends[0][0]) + yy * (ends[1][1] - ends[0][1]) > 0
        held = np.count_nonzero(ring & upper & self.mask[y0:y1, x0:x1])
        return bool(held >= 0.25 * 2 * self.radius_px * band)

    def foreshortened(self, edge: tuple[np.ndarray, ...]) -> float:
        """Inclination θ at which a pellet's side, L·cos θ long, is as long as the edge.

        The paper's slant cue: a side edge shorter than a pellet is a pellet rising out of
        the table plane. 0 when the edge is a pellet long or longer.
        """
        ends = self.cam.pixel_to_plane(np.vstack(edge[:2]) + self.off, self.spec.diameter / 2)
        seen = float(np.hypot(*(ends[1] - ends[0])[:2]))
        return math.acos(min(seen / self.spec.length, 1.0))

    def frame_outline(self) -> np.ndarray:
        """The blob's outline in frame pixels, without the stretches the frame's border cuts."""
        pts = self.outline + self.off
        h, w = self._frame.shape[:2]
        ok = (pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < w - 1) & (pts[:, 1] < h - 1)
        return np.asarray(pts[ok], np.float64)

    # -- consistency -----------------------------------------------------------------------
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

    def contact(self, end: EdgeEnd, away: bool, support: PoseHypothesis) -> PoseHypothesis | None:
        """The slant registered to `end` that rests on a lying `support` pellet, if any.

        It leans on the support where its axis passes one diameter from the support's axis
        (the two cylinders touch); the inclination is the smallest at which that happens
        with the contact well away from the slant's lower end (beyond 30 % of its length).
        """
        key = (*end.key, away, *support.center.round(7).tolist(), *support.axis.round(6).tolist())
        if key not in self._contacts:  # settle's passes ask again for what did not move
            self._contacts[key] = self._contact_inclination(end, away, support)
        th = self._contacts[key]
        return None if th is None else self.lying([(end, th, away)])[0]

    def _contact_inclination(
        self, end: EdgeEnd, away: bool, support: PoseHypothesis
    ) -> float | None:
        """The inclination of `contact` (None when the slant never meets the support)."""
        half = self.spec.length / 2
        s0, s1 = support.center - support.axis * half, support.center + support.axis * half

        def gaps(th: np.ndarray) -> np.ndarray:
            m = len(th)
            centers, axes = register_to_edge(
                self.cam, self.spec, np.tile(end.tip + self.off, (m, 1)),
                np.tile(end.d, (m, 1)), np.tile(end.n, (m, 1)), th, np.full(m, away),
            )
            up = axes * np.where(axes[:, 2:] >= 0, 1.0, -1.0)
            dist, s, _ = segment_distance(centers - up * half, centers + up * half, s0, s1)
            return np.where(s > 0.3, dist - self.spec.diameter, math.inf)

        grid = np.radians(np.arange(5.0, 75.1, 5.0))
        g = gaps(grid)
        for k in range(len(grid) - 1):
            if g[k] < 0 <= g[k + 1] < math.inf:
                lo, hi, glo, ghi = grid[k], grid[k + 1], g[k], g[k + 1]
                th = lo + glo / (glo - ghi) * (hi - lo)
                gm = gaps(np.array([th]))[0]  # one regula falsi step more
                if gm < 0:
                    lo, glo = th, gm
                elif gm < math.inf:
                    hi, ghi = th, gm
                return float(lo + glo / (glo - ghi) * (hi - lo))
        return None

    def settle(self, hyps: list[PoseHypothesis]) -> list[PoseHypothesis]:
        """Make the found pellets physically consistent, each against all the others.

        Two lying pellets whose silhouettes overlap cannot both lie flat: one leans on the
        other. So each slant, and each flat pellet that overlaps another flat one, is
        found again with the others fixed (which also undoes the greedy order's mistakes),
        and offered as flat (unless that overlaps a flat pellet) and as a slant resting on
        each flat pellet it overlaps (`contact`). The offer that best explains what the
        others leave of the blob is kept; lying flat wins unless a slant explains clearly
        more (`SLANT_MARGIN`). Uses the view's bookkeeping: `restore` it to search again.
        """
        hyps = list(hyps)
        for _ in range(2):
            changed = False
            masks = [self.raster(h) for h in hyps]
            for k, h in enumerate(hyps):
                top = self._resettle(k, hyps, masks)
                if top is not None and (
                    top.state != h.state
                    or np.linalg.norm(top.center - h.center) > 1e-4
                    or abs(top.inclination - h.inclination) > 0.01
                ):
                    hyps[k], masks[k], changed = top, self.raster(top), True
            if not changed:
                break
        return self.order_pairs(hyps)

    def order_pairs(self, hyps: list[PoseHypothesis]) -> list[PoseHypothesis]:
        """Which of two overlapping pellets lies on the other, by the edge the upper one shows.

        The union of two black silhouettes hardly says which pellet is on top, but the
        image does: the upper pellet's outline runs on across the lower one as a brightness
        step (`occlusion_edges`). For each slant resting on a flat pellet, the swapped pair
        (the slant laid flat from its end, the flat one resting on it, `contact`) is tried;
        it is taken when its occluding outline shows a clearly stronger step
        (`ORDER_EVIDENCE` ×) and it explains the blob about as well (`ORDER_MARGIN`).
        """
        out = list(hyps)
        lying = [h.state == "lying" and h.end is not None for h in out]
        slants = [ok and h.inclination >= SLANT_MIN for ok, h in zip(lying, out, strict=True)]
        if not any(slants) or sum(lying) < 2:
            return out
        edges: np.ndarray | None = None
        masks = [self.raster(h) for h in out]
        for k in range(len(out)):
            s = out[k]
            if s.state != "lying" or s.inclination < SLANT_MIN or s.end is None:
                continue
            for j in range(len(out)):
                f = out[j]
                if (j == k or f.state != "lying" or f.inclination >= SLANT_MIN or f.end is None
                        or np.count_nonzero(masks[k] & masks[j]) < CONFLICT * self.single):
                    continue
                if edges is None:
                    edges = occlusion_edges(self._gray_crop(), self.mask)
                swapped = self._swap(k, j, out, masks)
                if swapped is None:
                    continue
                s2, f2 = swapped
                now, n_now = edge_support(edges, self._poly(s), masks[j])
                then, n_then = edge_support(edges, self._poly(f2), self.raster(s2))
                if n_then < 0.5 * self.radius_px or then < ORDER_EVIDENCE * now:
                    continue
                gain_now = self._pair_gain(out, masks, k, j, s, f)
                gain_then = self._pair_gain(out, masks, k, j, s2, f2)
                if gain_then >= gain_now - ORDER_MARGIN * self.single:
                    out[k], out[j] = s2, f2
                    masks[k], masks[j] = self.raster(s2), self.raster(f2)
                    break
        return out

    def _swap(
        self, k: int, j: int, hyps: list[PoseHypothesis], masks: list[np.ndarray]
    ) -> tuple[PoseHypothesis, PoseHypothesis] | None:
        """Slant k laid flat from its end, and flat pellet j resting on it (None if it can't)."""
        s, f = hyps[k], hyps[j]
        assert s.end is not None and f.end is not None
        flat = self.lying([(s.end, 0.0, True)])[0]
        mid = self.cam.project(f.center[None])[0] - self.off
        there = self.cam.project(flat.center[None])[0] - self.off
        lean = self.contact(f.end, bool((there - mid) @ f.end.d > 0), flat)
        if lean is None or lean.inside < 1 - MAX_OUTSIDE:
            return None
        return flat, lean

    def _pair_gain(
        self, hyps: list[PoseHypothesis], masks: list[np.ndarray], k: int, j: int,
        a: PoseHypothesis, b: PoseHypothesis,
    ) -> float:
        """Blob pixels a and b (for k and j) cover beyond the others, − 2 × their pixels outside."""
        others = np.zeros(self.mask.shape, bool)
        for i, m in enumerate(masks):
            if i not in (k, j):
                others |= m
        both = self.raster(a) | self.raster(b)
        new = np.count_nonzero(both & self.mask & ~others)
        outside = np.count_nonzero(both & ~self.mask)
        return float(new - OUTSIDE_WEIGHT * outside)

    def _poly(self, hyp: PoseHypothesis) -> np.ndarray:
        """A hypothesis' silhouette in the crop's pixels."""
        poly = silhouette(self.cam, hyp.center, hyp.axis, self.spec.diameter, self.spec.length)
        return poly - self.off

    def _gray_crop(self) -> np.ndarray:
        """The grey image under the view's crop (white outside the frame)."""
        h, w = self.mask.shape
        x0, y0 = int(self.off[0]), int(self.off[1])
        out = np.full((h, w), 255.0, np.float32)
        gx0, gy0 = max(x0, 0), max(y0, 0)
        gx1, gy1 = min(x0 + w, self._frame.shape[1]), min(y0 + h, self._frame.shape[0])
        out[gy0 - y0 : gy1 - y0, gx0 - x0 : gx1 - x0] = self._frame[gy0:gy1, gx0:gx1]
        return out

    def _flat_overlap(self, px: np.ndarray, k: int, hyps: list[PoseHypothesis],
                      masks: list[np.ndarray]) -> list[tuple[int, int]]:
        """(index, overlapping pixels) of the flat lying pellets other than k."""
        return [
            (j, int(np.count_nonzero(px & masks[j])))
            for j, o in enumerate(hyps)
            if j != k and o.state == "lying" and o.inclination < SLANT_MIN
        ]

    def _resettle(
        self, k: int, hyps: list[PoseHypothesis], masks: list[np.ndarray]
    ) -> PoseHypothesis | None:
        """Pellet k again, consistent with the others; None to keep it as it is."""
        h = hyps[k]
        if h.state != "lying" or h.end is None:
            return None
        limit = CONFLICT * self.single
        if h.inclination < SLANT_MIN and all(
            v <= limit for _, v in self._flat_overlap(masks[k], k, hyps, masks)
        ):
            return None  # a flat pellet with room to lie flat
        others = np.zeros(self.mask.shape, bool)
        for j, mk in enumerate(masks):
            if j != k:
                others |= mk
        self.remaining = self.mask & ~others
        self.explained = self.mask & others
        label = np.where(others, 2, 1).astype(np.uint8)
        label[~self.mask] = 0
        self._label = label
        options = self._offers(h, k, hyps, masks)
        if not any(o.inclination >= SLANT_MIN for o in options):
            # no support for it: find it again with the others fixed (a standing pellet the
            # greedy order took for a slant, a pellet it registered to the wrong edge)
            again = self.best()
            if again is not None and again.state == "standing":
                options.append(again)
            elif again is not None:
                options += self._offers(again, k, hyps, masks)
        return max(self._refined(options, k, hyps), key=lambda o: o.gain) if options else None

    def _refined(
        self, options: list[PoseHypothesis], k: int, hyps: list[PoseHypothesis]
    ) -> list[PoseHypothesis]:
        """A close call between lying flat and a slant, both refined against the outline.

        Registered to one edge end, a slant's axis is that edge's; where neighbours break
        its sides up, it is a few degrees off and explains less than the flat pellet the
        same end proposes. When the best slant offer comes within `CLOSE_CALL` of the flat
        one, both are refined against the outline beside the others (`refine_proposals`)
        and scored again, the flat one still counting `SLANT_MARGIN` more.
        """
        flats = [o for o in options if o.inclination < SLANT_MIN]
        slants = [o for o in options if o.inclination >= SLANT_MIN]
        if not flats or not slants:
            return options
        flat, slant = max(flats, key=lambda o: o.gain), max(slants, key=lambda o: o.gain)
        if abs(flat.gain - slant.gain) > CLOSE_CALL * self.single:
            return options
        others = [h for j, h in enumerate(hyps) if j != k]
        ref = refine_proposals(self.cam, self.spec, self.frame_outline(), others,
                               [flat, slant])
        flat2, slant2 = (self.score(replace(h)) for h in ref)
        flat2.gain += SLANT_MARGIN * self.single
        return [*options, flat2, slant2]

    def _offers(
        self, seed: PoseHypothesis, k: int, hyps: list[PoseHypothesis], masks: list[np.ndarray]
    ) -> list[PoseHypothesis]:
        """Pellet k from a lying seed's edge end: flat if it has room, resting on a support."""
        assert seed.end is not None
        options: list[PoseHypothesis] = []
        flat = seed if seed.inclination < SLANT_MIN else self.lying([(seed.end, 0.0, True)])[0]
        flat_px = self.raster(flat)
        for j, v in self._flat_overlap(flat_px | self.raster(seed), k, hyps, masks):
            if v:
                # the support is under the upper part: beyond the middle, it rises away
                mid = self.cam.project(flat.center[None])[0] - self.off
                there = self.cam.project(hyps[j].center[None])[0] - self.off
                c = self.contact(seed.end, bool((there - mid) @ seed.end.d > 0), hyps[j])
                if c is not None and c.inside >= 1 - MAX_OUTSIDE:
                    options.append(c)
        limit = CONFLICT * self.single
        if all(v <= limit for _, v in self._flat_overlap(flat_px, k, hyps, masks)):
            flat = self.score(replace(flat))  # lying flat is the simpler story: a slant
            flat.gain += SLANT_MARGIN * self.single  # must beat it clearly
            options.append(flat)
        return options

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


def cluster_poses(
    gray: np.ndarray, region: Region, cam: CameraModel, spec: PelletSpec, max_pellets: int = 12
) -> list[Detection]:
    """Pellets in a cluster region by the longest-edge heuristic, one after another.

    Pure function of the frame's grey image, the region, the camera and the pellet size;
    see the module docstring for the formulation. At most `max_pellets` are found.
    """
    view = _ClusterView(gray, region, cam, spec)
    max_pellets = max(max_pellets, math.ceil(2 * np.count_nonzero(view.mask) / view.single))
    steps = view.search(max_pellets)
    settled = view.settle([s.pick for s in steps])
    if len(steps) <= BRANCH_PELLETS:
        settled = _search_again(view, steps, settled, max_pellets)
    settled = _stand_up(view, settled)
    if settled:
        settled = refine_cluster(cam, spec, view.frame_outline(), settled)
    return [view.detection(h) for h in settled]


def _search_again(
    view: _ClusterView, steps: list[_Step], settled: list[PoseHypothesis], max_pellets: int
) -> list[PoseHypothesis]:
    """The settled pellets, or those of a search again that explain the blob better.

    While more than `RETRY_LEFT` of the blob is left unexplained, the closest call of all
    searches so far (`alternatives`: a straddler kept where a slant nearly won) is taken
    the other way and the search goes on from there; its own close calls join the queue.
    All the searches again take at most `BRANCH_STEPS` × as many steps as the first.
    """
    left = view.unexplained(settled)
    if left <= RETRY_LEFT * view.single:
        return settled
    queue = [(steps[k].pick.gain - alt.gain, k, alt, steps)
             for k, alt in view.alternatives(steps)]
    budget = BRANCH_STEPS * len(steps)
    while queue and budget > 0 and left > RETRY_LEFT * view.single:
        queue.sort(key=lambda q: q[0])
        _, k, alt, path = queue.pop(0)
        view.restore(path[k])
        tail = view.search(max_pellets - k, first=alt)
        budget -= len(tail)
        trial = view.settle([s.pick for s in path[:k] + tail])
        trial_left = view.unexplained(trial)
        if trial_left < left:
            settled, left = trial, trial_left
        queue += [(tail[j].pick.gain - a.gain, k + j, a, path[:k] + tail)
                  for j, a in view.alternatives(tail)]
    return settled


def _stand_up(view: _ClusterView, settled: list[PoseHypothesis]) -> list[PoseHypothesis]:
    """The settled pellets, or with a standing pellet where a lying one straddles its circle.

    A standing pellet's silhouette is about half a lying one's, so beside another pellet
    the greedy order prefers a lying pellet across both (its end round the standing
    pellet's top face, its sides along the other's) to either. For each Hough circle no
    standing pellet was kept at, whose standing silhouette runs mostly on the blob's
    outline (`STAND_FREE`: a slant's raised end face, the other circle Hough finds, lies
    against the rest of its own pellet), each lying pellet covering most of that
    silhouette (`STAND_COVER`) is replaced by the standing pellet and the best pellet for
    what that leaves, and the blob settled again; kept when it explains the blob better
    (`STAND_MARGIN`).
    """
    best, best_left = settled, view.unexplained(settled)
    for k in range(len(view.circles)):
        for center, poly in view._standing_at(k):
            stand = view.score(PoseHypothesis("standing", center, _UP, math.pi / 2), poly)
            if stand.inside < 1 - MAX_OUTSIDE or view.free_share(poly) < STAND_FREE:
                continue
            px = view.raster(stand)
            area = max(int(np.count_nonzero(px)), 1)
            if any(h.state == "standing" and np.count_nonzero(view.raster(h) & px) > 0.5 * area
                   for h in best):
                continue
            over = [j for j, h in enumerate(best) if h.state == "lying"
                    and np.count_nonzero(view.raster(h) & px) >= STAND_COVER * area]
            for j in over:
                keep = [h for i, h in enumerate(best) if i != j] + [stand]
                view.start_from(keep)
                again = view.best()
                trial = view.settle(keep + ([again] if again is not None else []))
                trial_left = view.unexplained(trial)
                if trial_left < best_left - STAND_MARGIN * view.single:
                    best, best_left = trial, trial_left
                    break
    return best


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


def _mask_at(mask: np.ndarray, p: np.ndarray) -> int:
    u, v = int(round(p[0])), int(round(p[1]))
    if 0 <= v < mask.shape[0] and 0 <= u < mask.shape[1]:
        return int(mask[v, u] > 0)
    return 0
