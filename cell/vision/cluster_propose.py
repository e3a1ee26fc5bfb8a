"""Pellet hypotheses in a cluster blob: the paper's longest edge, two-stage centre and Hough circle.

Algorithm 2 proposes pellets from what a blob's outline shows (§3.2):

1. Polygon. The unexplained part of the blob is traced and approximated by a polygon
   (Douglas–Peucker); its longest edges (`EDGES_TRIED`, more in blobs of many pellets:
   `tried`), each refined by a line fit to the contour points along it, are taken in
   turn as the long side of a pellet. Pieces of the mask that a pellet lying across
   another cut apart are joined by their convex hull, so the pellet underneath still
   shows its sides.
2. Edge hypotheses, two-stage centre. From either end of an edge: where the pellet ends
   (the extreme of the outline in the pellet's strip near the vertex), then half a
   pellet along the edge and a radius across it, towards the inside. This is done in the
   world (`register_to_edge`): the side generator's ends are put on the edge, each at
   its own height, and the pellet slides along the edge until its predicted end meets
   the observed one, so perspective and a raised end's magnification are modelled. Each
   end proposes a sleeping pellet and slant ones rising away from or towards it, at a few
   inclinations and at the one the foreshortened edge gives (a side L·cos θ long).
3. Hough correction. A Hough circle in the unexplained mask proposes a standing pellet
   whose top face (or, far from the image centre, bottom face) it is; its centre is
   refitted to the outline around it when that outline is a face's radius.

Every proposal is verified by its silhouette (`cell.vision.cluster_view`); the best is
`ranked` first. A slant must lean on something (the mask reaches out from under its
upper half) and explain clearly more than the best flat hypothesis (`SLANT_MARGIN`):
lying flat is the simpler story, and a slant's silhouette from one edge is hardly
smaller than a flat pellet's. A slant resting on a known pellet touches it (`contact`),
which fixes its inclination far better than its silhouette does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from cell.pellet import SLANT_MIN  # below this inclination a lying pellet is sleeping
from cell.vision.camera import CameraModel
from cell.vision.cluster import (
    EdgeEnd,
    PoseHypothesis,
    align_to_outline,
    densify,
    register_to_edge,
    segment_distance,
    strip_extremes,
)
from cell.vision.cluster_view import MAX_OUTSIDE, BlobView
from cell.vision.geometry import silhouette, silhouettes
from cell.vision.pose import HOUGH_VOTES, PelletSpec, blob_axis, hough_circles, top_radius_px
from cell.vision.segmentation import Region

UP = np.array([0.0, 0.0, 1.0])
EDGES_TRIED = 4  # longest polygon edges that propose pellets, per step (small blobs)
PAIRS_REFINED = 2  # edge ends whose slant inclinations are all tried (small blobs)
SMALL_BLOB = 3.0  # pellet areas: a blob this small or smaller tries only the above
PIECE_EDGES = 3  # longest edges of each piece of the unexplained blob, tried besides those
EDGES_PER_PELLET = 2.0  # more edges tried per pellet area beyond SMALL_BLOB (dense trays)
PAIRS_PER_PELLET = 0.5  # more edge ends refined per pellet area beyond SMALL_BLOB
SLANT_GRID = tuple(math.radians(a) for a in (30.0, 45.0, 60.0))
CIRCLE_VOTES = 0.55  # × the top face's radius: outline votes a circle needs beyond SMALL_BLOB
SLANT_MARGIN = 0.03  # × one pellet's area: what a slant must explain beyond lying flat


class ClusterView(BlobView):
    """A cluster blob with the pellets its outline and circles propose, verified against it."""

    def __init__(self, gray: np.ndarray, region: Region, cam: CameraModel, spec: PelletSpec):
        super().__init__(gray, region, cam, spec)
        x, y = region.bbox[:2]
        centroid = blob_axis(region.mask)[0] + [x, y]
        self.r_top = top_radius_px(cam, spec, centroid)
        # in a dense tray neighbours hide half a top face's outline: fewer votes make a circle
        dense = np.count_nonzero(self.mask) > SMALL_BLOB * self.single
        found = hough_circles(gray, region.mask, self.r_top, (x, y),
                              CIRCLE_VOTES if dense else HOUGH_VOTES)
        self.circles = [(u - self.off[0], v - self.off[1], rr) for u, v, rr in found]
        self._contacts: dict[tuple[object, ...], float | None] = {}
        self._standing: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}  # per circle
        self._registered: dict[tuple[object, ...], tuple[np.ndarray, ...]] = {}

    def edges(
        self, contours: Sequence[np.ndarray] | None = None, holes: Sequence[np.ndarray] = ()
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
        them already; `holes` its holes' (the table seen between pellets), whose edges are
        pellets' sides too, with n pointing out of the hole.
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
        n_outer = len(shapes)  # shapes[n_outer:] are holes
        shapes += [c.reshape(-1, 2) for c in holes if cv2.contourArea(c) >= 0.08 * self.single]
        found = []
        for shape, contour in enumerate(shapes):
            eps = max(2.0, 0.12 * self.radius_px)
            poly = cv2.approxPolyDP(contour.reshape(-1, 1, 2), eps, True)
            poly = poly.reshape(-1, 2).astype(np.float64)
            if len(poly) < 3:
                continue
            x, y = poly[:, 0], poly[:, 1]
            sign = 1.0 if float(x @ np.roll(y, -1) - np.roll(x, -1) @ y) > 0 else -1.0
            if shape >= n_outer:
                sign = -sign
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
            for center, poly in self.standing_at(k):
                out.append(PoseHypothesis("standing", center, UP, math.pi / 2))
                polys.append(poly)
        return self.score_many(out, polys) if out else []

    def standing_at(self, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre, silhouette) of the standing pellets circle k may be (cached per cluster)."""
        if k in self._standing:
            return self._standing[k]
        u, v = self.circles[k][:2]
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for z in (self.spec.length, 0.0):
            face = self.cam.pixel_to_plane(np.array([[u, v]]) + self.off, z)[0]
            center = np.array([face[0], face[1], self.spec.length / 2])
            poly = silhouette(self.cam, center, UP, self.spec.diameter, self.spec.length)
            if out and np.hypot(*(self.cam.project(center[None])[0] - out[0][2])) < 1.0:
                break  # near the image centre both faces are seen at the same place
            if self.score(PoseHypothesis("standing", center, UP), poly).inside >= 0.75:
                for _ in range(3):
                    shift = align_to_outline(poly - self.off, self.outline, 2.5)
                    if shift is None or np.hypot(*shift) < 0.02:
                        break
                    top = self.cam.project((center + UP * self.spec.length / 2)[None])
                    a, b = self.cam.pixel_to_plane(np.vstack([top, top + shift]), self.spec.length)
                    center[:2] += (b - a)[:2]
                    poly = silhouette(self.cam, center, UP, self.spec.diameter, self.spec.length)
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
        if not contours:
            return None, []
        edges = self.edges(contours, self.holes)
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
