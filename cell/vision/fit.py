"""Cluster decomposition by silhouette fitting: the blob is the union of its pellets' silhouettes.

All pellets are black, so a cluster's mask is exactly the union of the projected
silhouettes of the pellets in it, whatever occludes what. Hypotheses seeded by the
paper's longest-edge heuristic and Hough circles are added greedily while they explain
more of the blob, each refined by coordinate descent on (x, y, yaw, inclination) so the
union matches the blob (`score = inside − 2·outside` pixels). A slant pellet rests with
its lower end on the table, so its height follows from its inclination; its footprint
is foreshortened, which is what fixes the inclination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from cell.pellet import SLANT_MIN
from cell.vision.camera import CameraModel
from cell.vision.geometry import axis_vector, silhouette, silhouettes, wrap_pi
from cell.vision.pose import Detection, PelletSpec, hough_circles, single_area_px, top_radius_px

OUTSIDE_PENALTY = 2.0


@dataclass(frozen=True)
class Hyp:
    """A pellet hypothesis: state, table-plane position of its centre, yaw, inclination."""

    state: str  # standing | lying (sleeping or slant, by inclination)
    x: float  # standing: the axis on the table; lying: the lower end's centre (x, y)
    y: float
    yaw: float = 0.0  # for lying pellets: direction from the lower end to the upper end
    incl: float = 0.0

    @classmethod
    def lying(cls, center_xy: np.ndarray, yaw: float, incl: float, spec: PelletSpec) -> Hyp:
        """A lying pellet given the table-plane position of its centre."""
        a = axis_vector(yaw, incl)
        end = np.asarray(center_xy[:2]) - a[:2] * spec.length / 2
        return cls("lying", float(end[0]), float(end[1]), yaw, incl)

    def center_axis(self, spec: PelletSpec) -> tuple[np.ndarray, np.ndarray]:
        """Centre and unit axis in the world."""
        if self.state == "standing":
            return np.array([self.x, self.y, spec.length / 2]), np.array([0.0, 0.0, 1.0])
        a = axis_vector(self.yaw, self.incl)
        end = np.array([self.x, self.y, spec.diameter / 2 * math.cos(self.incl)])
        return end + a * spec.length / 2, a


class ClusterFitter:
    """Fits pellet hypotheses to one cluster blob (a crop of the frame)."""

    def __init__(
        self, blob: np.ndarray, offset: np.ndarray, cam: CameraModel, spec: PelletSpec
    ) -> None:
        self.blob = blob > 0
        self._blob8 = self.blob.astype(np.uint8)
        self.offset = offset
        self.cam = cam
        self.spec = spec
        self.area = int(np.count_nonzero(self.blob))
        self._gray: np.ndarray | None = None

    # -- rasterisation ---------------------------------------------------------------------
    def raster(self, hyp: Hyp, into: np.ndarray | None = None) -> np.ndarray:
        """Fill a hypothesis' silhouette into a crop-sized uint8 image."""
        img = np.zeros(self.blob.shape, np.uint8) if into is None else into
        c, a = hyp.center_axis(self.spec)
        poly = silhouette(self.cam, c, a, self.spec.diameter, self.spec.length) - self.offset
        cv2.fillPoly(img, [np.round(poly * 4).astype(np.int32)], 1, shift=2)
        return img

    def score(self, union: np.ndarray) -> float:
        """Pixels of the blob covered minus a penalty for pixels outside it."""
        covered = int(np.count_nonzero(union))
        inside = int(np.count_nonzero(union & self._blob8))
        return inside - OUTSIDE_PENALTY * (covered - inside)

    def _score_many(self, base: np.ndarray, hyps: list[Hyp]) -> list[float]:
        """Scores of `base` united with each hypothesis in turn (silhouettes batched)."""
        geo = [h.center_axis(self.spec) for h in hyps]
        polys = silhouettes(
            self.cam,
            np.array([g[0] for g in geo]),
            np.array([g[1] for g in geo]),
            self.spec.diameter,
            self.spec.length,
        )
        out = []
        for poly in polys:
            img = base.copy()
            cv2.fillPoly(img, [((poly - self.offset) * 4 + 0.5).astype(np.int32)], 1, shift=2)
            out.append(self.score(img))
        return out

    def score_with(self, base: np.ndarray, hyp: Hyp) -> float:
        """Score of the union of `base` and one hypothesis."""
        return self.score(self.raster(hyp, base.copy()))

    # -- refinement ------------------------------------------------------------------------
    def refine(self, hyp: Hyp, base: np.ndarray, tilt: bool = True) -> tuple[Hyp, float]:
        """Coordinate descent of one hypothesis with the others (`base`) fixed."""
        best, best_s = hyp, self.score_with(base, hyp)
        steps = [(0.002, 0.035), (0.0007, 0.012), (0.00025, 0.004)]
        for dxy, dang in steps:
            improved = True
            while improved:
                improved = False
                cands = self._neighbours(best, dxy, dang, tilt)
                for cand, s in zip(cands, self._score_many(base, cands), strict=True):
                    if s > best_s + 1e-9:
                        best, best_s, improved = cand, s, True
        return best, best_s

    def _neighbours(self, h: Hyp, dxy: float, dang: float, tilt: bool = True) -> list[Hyp]:
        out = [
            replace(h, x=h.x + dxy),
            replace(h, x=h.x - dxy),
            replace(h, y=h.y + dxy),
            replace(h, y=h.y - dxy),
        ]
        if h.state != "standing":
            out += [replace(h, yaw=h.yaw + dang), replace(h, yaw=h.yaw - dang)]
        if h.state != "standing" and tilt:
            out += [
                replace(h, incl=min(h.incl + dang * 2, math.radians(75))),
                replace(h, incl=max(h.incl - dang * 2, 0.0)),
            ]
        return out

    # -- seeds -----------------------------------------------------------------------------
    def seeds(self, residual: np.ndarray, gray: np.ndarray | None) -> list[Hyp]:
        """Hypotheses from the residual blob: Hough circles and its polygon's long edges."""
        cam, spec = self.cam, self.spec
        out: list[Hyp] = self._circle_seeds(residual) if gray is not None else []
        contours, _ = cv2.findContours(
            residual.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
        length_px, radius_px = spec.length * f_px, spec.diameter / 2 * f_px
        big = [
            c for c in contours if cv2.contourArea(c) >= 0.1 * spec.diameter * spec.length * f_px**2
        ]
        if len(big) > 1:  # pieces of one pellet split by another lying across it
            out.extend(self._blob_seeds(np.vstack(big), residual, hull=True))
        for contour in big:
            out.extend(self._blob_seeds(contour, residual))
            poly = (
                cv2.approxPolyDP(contour, max(2.0, 0.12 * radius_px), True)
                .reshape(-1, 2)
                .astype(float)
            )
            if len(poly) < 3:
                continue
            edges = sorted(
                ((i, (i + 1) % len(poly)) for i in range(len(poly))),
                key=lambda e: -float(np.linalg.norm(poly[e[1]] - poly[e[0]])),
            )[:3]
            for i, j in edges:
                out.extend(self._edge_seeds(poly[i], poly[j], residual, length_px, radius_px))
        return out

    def _circle_seeds(self, residual: np.ndarray) -> list[Hyp]:
        """Standing pellets where Hough finds a top-face circle in the residual."""
        if self._gray is None or not np.count_nonzero(residual):
            return []
        ys, xs = np.nonzero(residual)
        centre = np.array([xs.mean(), ys.mean()]) + self.offset
        r_px = top_radius_px(self.cam, self.spec, centre)
        out = []
        for u, v, _ in hough_circles(self._gray, (residual > 0).astype(np.uint8) * 255, r_px):
            top = self.cam.pixel_to_plane(np.array([[u, v]]) + self.offset, self.spec.length)[0]
            out.append(Hyp("standing", float(top[0]), float(top[1])))
        return out

    def _blob_seeds(
        self, contour: np.ndarray, residual: np.ndarray, hull: bool = False
    ) -> list[Hyp]:
        """Seeds from residual pixels: standing at the thickest point, lying along them."""
        comp = np.zeros(residual.shape, np.uint8)
        shape = cv2.convexHull(contour) if hull else contour
        cv2.drawContours(comp, [shape], -1, 1, thickness=cv2.FILLED)
        comp &= residual.astype(np.uint8)
        dist = cv2.distanceTransform(comp, cv2.DIST_L2, 5)
        v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
        top = self.cam.pixel_to_plane(np.array([[u, v]], float) + self.offset, self.spec.length)[0]
        out = [Hyp("standing", float(top[0]), float(top[1]))]
        ys, xs = np.nonzero(comp)
        if len(xs) > 10:
            pts = np.c_[xs, ys].astype(float)
            mean = pts.mean(axis=0)
            _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
            z = self.spec.diameter / 2
            p0, p1 = self.cam.pixel_to_plane(np.vstack([mean, mean + vt[0] * 10]) + self.offset, z)
            yaw = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
            out.append(Hyp.lying(p0, yaw, 0.0, self.spec))
        return out

    def _edge_seeds(
        self, a: np.ndarray, b: np.ndarray, residual: np.ndarray, length_px: float, radius_px: float
    ) -> list[Hyp]:
        d = b - a
        edge = float(np.linalg.norm(d))
        if edge < 2 * radius_px * 0.8:
            return []
        u = d / edge
        n = np.array([-u[1], u[0]])
        side = (
            1.0
            if _at(residual, (a + b) / 2 + n * radius_px)
            >= _at(residual, (a + b) / 2 - n * radius_px)
            else -1.0
        )
        out = []
        z = self.spec.diameter / 2
        for anchor, direction in ((a, u), (b, -u)):
            px = anchor + direction * min(length_px, edge) / 2 + side * n * radius_px
            p0, p1 = self.cam.pixel_to_plane(np.vstack([px, px + direction * 10]) + self.offset, z)
            yaw = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
            out.append(Hyp.lying(p0, yaw, 0.0, self.spec))
            if edge < 0.9 * length_px:
                incl = math.acos(max(min(edge / length_px, 1.0), 0.0))
                mid = (a + b) / 2 + side * n * radius_px
                m0 = self.cam.pixel_to_plane((mid + self.offset)[None], z)[0]
                for yw in (yaw, yaw + math.pi):
                    out.append(Hyp.lying(m0, yw, incl, self.spec))
        return out

    # -- the whole cluster -----------------------------------------------------------------
    def fit(self, gray: np.ndarray | None, max_pellets: int = 6) -> list[tuple[Hyp, float]]:
        """Decompose the blob into pellet hypotheses (with their gains in pixels)."""
        self._gray = gray
        best: list[tuple[Hyp, float]] = []
        best_score = -float("inf")
        circles = self._circle_seeds(self.blob.astype(np.uint8))
        for standing_first in (False, True) if circles else (False,):
            chosen = self._grow([], max_pellets, standing_first)
            if standing_first and not chosen:
                continue
            if self._enforce_support(chosen):
                chosen = self._grow(chosen, max_pellets)
            chosen = self._polish(chosen)
            self._enforce_support(chosen)
            # total fit, with a small price per pellet so a blob is not split for nothing
            total = self.score(self._union([h for h, _ in chosen])) - 0.05 * self._single * len(
                chosen
            )
            if total > best_score:
                best, best_score = chosen, total
        return best

    @property
    def _single(self) -> float:
        return single_area_px(self.cam, self.spec)

    def _union(self, hyps: list[Hyp], skip: int = -1) -> np.ndarray:
        union = np.zeros(self.blob.shape, np.uint8)
        for k, h in enumerate(hyps):
            if k != skip:
                self.raster(h, union)
        return union

    def _grow(
        self, chosen: list[tuple[Hyp, float]], max_pellets: int, standing_first: bool = False
    ) -> list[tuple[Hyp, float]]:
        """Greedily add the hypothesis that explains most of what is left, while it pays."""
        chosen = list(chosen)
        union = self._union([h for h, _ in chosen])
        current = self.score(union)
        single = self._single
        while len(chosen) < max_pellets:
            residual = (self.blob & (union == 0)).astype(np.uint8)
            residual = cv2.morphologyEx(residual, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
            if np.count_nonzero(residual) < 0.25 * single:
                break
            seeds = self.seeds(residual, self._gray)
            if standing_first and not chosen:
                seeds = [h for h in seeds if h.state == "standing"]
            if not seeds:
                break
            scored = sorted(((self.score_with(union, h), h) for h in seeds), key=lambda t: -t[0])
            best_h, best_s = None, current
            for _, h in scored[:2]:
                h2, s2 = self.refine(h, union)
                if s2 > best_s:
                    best_h, best_s = h2, s2
            if best_h is None or best_s - current < 0.12 * single:
                break
            best_h, best_s = self._try_inclinations(best_h, best_s, union)
            chosen.append((best_h, best_s - current))
            self.raster(best_h, union)
            current = best_s
        return chosen

    def _supported(self, h: Hyp, others: list[Hyp]) -> bool:
        """A slant pellet needs another pellet under its upper end."""
        d, L = self.spec.diameter, self.spec.length
        top = np.array([h.x, h.y]) + L * math.cos(h.incl) * np.array(
            [math.cos(h.yaw), math.sin(h.yaw)]
        )
        for o in others:
            if o.state == "standing":
                if np.hypot(*(top - [o.x, o.y])) < 1.1 * d:
                    return True
                continue
            a = np.array([o.x, o.y])
            b = a + L * math.cos(o.incl) * np.array([math.cos(o.yaw), math.sin(o.yaw)])
            t = float(np.clip((top - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12), 0, 1))
            if np.hypot(*(top - (a + t * (b - a)))) < 1.3 * d:
                return True
        return False

    def _enforce_support(self, chosen: list[tuple[Hyp, float]]) -> bool:
        """Lay down slant hypotheses that nothing holds up; True if any changed."""
        changed = False
        for k, (h, gain) in enumerate(chosen):
            if h.state == "standing" or h.incl < SLANT_MIN:
                continue
            # a pellet that rests on this one cannot hold it up: only lower pellets support
            others = [
                o
                for m, (o, _) in enumerate(chosen)
                if m != k
                and not (o.state != "standing" and o.incl > h.incl and self._supported(o, [h]))
            ]
            if self._supported(h, others):
                continue
            base = self._union(others)
            c, _ = h.center_axis(self.spec)
            flat, fs = self.refine(Hyp.lying(c, h.yaw, 0.0, self.spec), base, tilt=False)
            stand, ss = self.refine(Hyp("standing", float(c[0]), float(c[1])), base)
            chosen[k] = (flat if fs >= ss else stand, gain)
            changed = True
        return changed

    def _try_inclinations(self, h: Hyp, s: float, base: np.ndarray) -> tuple[Hyp, float]:
        """Restart a lying pellet at a few inclinations, rising towards either end."""
        if h.state == "standing":
            return h, s
        c, a = h.center_axis(self.spec)
        best, best_s = h, s
        for yaw in (h.yaw, h.yaw + math.pi):
            for incl in (0.4, 0.75):
                cand, cs = self.refine(Hyp.lying(c, yaw, incl, self.spec), base)
                if cs > best_s + 1e-9:
                    best, best_s = cand, cs
        return best, best_s

    def _polish(self, chosen: list[tuple[Hyp, float]]) -> list[tuple[Hyp, float]]:
        """Refine each hypothesis once more with all the others fixed."""
        hyps = [h for h, _ in chosen]
        if len(hyps) < 2:
            return chosen
        for k in range(len(hyps)):
            base = np.zeros(self.blob.shape, np.uint8)
            for m, h in enumerate(hyps):
                if m != k:
                    self.raster(h, base)
            # re-seed this pellet from what the others leave unexplained
            residual = (self.blob & (base == 0)).astype(np.uint8)
            cands = [hyps[k], *self.seeds(residual, self._gray)]
            ranked = sorted(cands, key=lambda h: -self.score_with(base, h))[:2]
            hyps[k] = max((self.refine(h, base) for h in ranked), key=lambda t: t[1])[0]
        return [(h, g) for h, (_, g) in zip(hyps, chosen, strict=True)]


def _at(mask: np.ndarray, p: np.ndarray) -> int:
    u, v = int(round(p[0])), int(round(p[1]))
    if 0 <= v < mask.shape[0] and 0 <= u < mask.shape[1]:
        return int(mask[v, u] > 0)
    return 0


def to_detection(
    h: Hyp, cam: CameraModel, spec: PelletSpec, gain: float, single: float
) -> Detection:
    """A fitted hypothesis as a Detection."""
    c, _ = h.center_axis(spec)
    px = cam.project(c[None])[0]
    if h.state == "standing":
        return Detection(
            "standing",
            (px[0], px[1]),
            tuple(c),
            None,
            math.pi / 2,
            True,
            "fit",
            min(gain / single, 1.0),
        )
    state = "slant" if h.incl >= SLANT_MIN else "sleeping"
    return Detection(
        state,
        (px[0], px[1]),
        tuple(c),
        wrap_pi(h.yaw),
        h.incl,
        True,
        "fit",
        min(gain / single, 1.0),
        h.yaw % (2 * math.pi) if state == "slant" else None,
    )


def fit_cluster(
    gray: np.ndarray,
    mask: np.ndarray,
    bbox: tuple[int, int, int, int],
    cam: CameraModel,
    spec: PelletSpec,
) -> list[Detection]:
    """Pellets of one cluster region (its bbox-sized mask) by silhouette fitting."""
    x, y, w, h = bbox
    pad = 6
    blob = cv2.copyMakeBorder(mask, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    off = np.array([x - pad, y - pad], np.float64)
    gcrop = np.full(blob.shape, 255, np.uint8)
    y0, x0 = max(y - pad, 0), max(x - pad, 0)
    part = gray[y0 : y + h + pad, x0 : x + w + pad]
    gcrop[
        y0 - (y - pad) : y0 - (y - pad) + part.shape[0],
        x0 - (x - pad) : x0 - (x - pad) + part.shape[1],
    ] = part
    fitter = ClusterFitter(blob, off, cam, spec)
    single = single_area_px(cam, spec)
    return [to_detection(hh, cam, spec, g, single) for hh, g in fitter.fit(gcrop)]
