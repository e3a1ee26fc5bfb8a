"""Hole detection (paper §3.4.3): Hough circles of the pipe openings, in world coordinates."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from cell.vision.camera import CameraModel
from cell.vision.segmentation import to_gray


@dataclass
class Hole:
    """One pipe opening: its image circle and the world centre of its top."""

    pixel: tuple[float, float]
    radius_px: float
    position: tuple[float, float, float]

    def to_json(self) -> dict[str, object]:
        """The `holes[]` entry of a perception/holes reply."""
        return {
            "pixel": [round(self.pixel[0], 2), round(self.pixel[1], 2)],
            "radius_px": round(self.radius_px, 2),
            "position": [round(v, 6) for v in self.position],
        }


def detect_holes(
    rgb: np.ndarray, cam: CameraModel, top_z: float, inner_diameter: float, wall: float = 0.004,
    roi: tuple[float, float, float] | None = None,
) -> list[Hole]:
    """Pipe openings as circles about the inner radius; centres mapped onto z = top_z."""
    gray = cv2.GaussianBlur(to_gray(rgb).astype(np.uint8), (5, 5), 1.0)
    centre = cam.project(
        cam.pixel_to_plane(np.array([[rgb.shape[1] / 2, rgb.shape[0] / 2]]), top_z)
    )
    depth = max(cam.depth_of(cam.pixel_to_plane(centre, top_z)[0]), 1e-6)
    r_in = inner_diameter / 2 * cam.focal() / depth
    r_out = (inner_diameter / 2 + wall) * cam.focal() / depth
    found = cv2.HoughCircles(
        gray,
        cv2.HOUGH_GRADIENT,
        dp=1,
        minDist=max(2.5 * r_out, 8),
        param1=80,
        param2=max(10.0, 0.6 * r_in),
        minRadius=int(0.8 * r_in),
        maxRadius=int(np.ceil(1.15 * r_out)),
    )
    if found is None:
        return []
    holes: list[Hole] = []
    for u, v, r in found[0]:
        pos = cam.pixel_to_plane(np.array([[u, v]]), top_z)[0]
        if roi is not None and np.hypot(pos[0] - roi[0], pos[1] - roi[1]) > roi[2]:
            continue  # outside the region asked about (e.g. the hole plate)
        down = _straight_down(cam, pos)
        if not (_bright_rim(gray, u, v, r_in, r_out, SHADED_RIM, SHADED_ROUND) if down
                else _bright_rim(gray, u, v, r_in, r_out)):
            continue  # a pipe opening is a light rim around a dark bore
        if down:
            u, v = _bore_centre(gray, float(u), float(v), r_in, r_out)
            pos = cam.pixel_to_plane(np.array([[u, v]]), top_z)[0]
        holes.append(
            Hole((float(u), float(v)), float(r), (float(pos[0]), float(pos[1]), float(pos[2])))
        )
    return _dedupe(holes, 0.6 * inner_diameter)


RIM_CONTRAST = 60  # grey levels a rim is brighter than its bore, all round
RIM_ROUND = 0.8  # ... on this share of the rays from its centre
# ... for an opening seen straight down (the close look): the arm's shadow falls across
# the pipe under the camera, and a shaded rim keeps 30 % of its light (rims of 57-72
# against bores of 11-14 under the seed-7 and seed-8 lights), with a dark notch of 6-8 of
# the 36 rays on every rim as the renderer draws it: the close look missed them, and the
# insertion aimed at the wide view's guess (6.7 mm off, on the bench: let go over the rim).
# The opening it looks for is within 8 mm of the one chosen (`trees/placement/hole.py`)
SHADED_RIM = 30
SHADED_ROUND = 0.7


def _bright_rim(gray: np.ndarray, u: float, v: float, r_in: float, r_out: float,
                contrast: float = RIM_CONTRAST, share: float = RIM_ROUND) -> bool:
    """A pipe opening is a light rim all round a dark bore: check it angle by angle."""
    h, w = gray.shape
    ang = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    radii = np.linspace(0.85 * r_in, 1.15 * r_out, 6)
    xs = np.clip(np.round(u + np.outer(radii, np.cos(ang))).astype(int), 0, w - 1)
    ys = np.clip(np.round(v + np.outer(radii, np.sin(ang))).astype(int), 0, h - 1)
    rim = gray[ys, xs].max(axis=0).astype(float)  # brightest sample along each ray
    by = np.clip(np.round(v + 0.4 * r_in * np.sin(ang)).astype(int), 0, h - 1)
    bx = np.clip(np.round(u + 0.4 * r_in * np.cos(ang)).astype(int), 0, w - 1)
    bore = float(np.median(gray[by, bx]))
    return float(np.mean(rim > bore + contrast)) > share


EDGE_RAYS = 90  # rays from the Hough centre along which the bore's edge is found
EDGE_STEP = 0.25  # px between the samples along a ray
# rad off straight down (horizontal offset / height of the camera over the opening) that a
# pipe is seen within for its bore's edge to be the rim's: seen further off, the lit inner
# wall shows on the far side and the dark bore's edge there is the wall's foot, pulled
# towards the camera (on the wide view of the plate, 0.40 m up, the edge circle's centres
# were 0.67 mm off the truth (median), Hough's 0.38 mm). The close look (0.25 m over the
# opening, a few mm off it) is within 0.02.
STRAIGHT_DOWN = 0.03


def _straight_down(cam: CameraModel, pos: np.ndarray) -> bool:
    """The opening at `pos` is seen from nearly straight above."""
    c = cam.center
    return bool(np.hypot(pos[0] - c[0], pos[1] - c[1]) < STRAIGHT_DOWN * max(c[2] - pos[2], 1e-6))


def _bore_centre(gray: np.ndarray, u: float, v: float, r_in: float,
                 r_out: float) -> tuple[float, float]:
    """The centre of the bore's edge circle, to a fraction of a pixel; (u, v) when the
    edge is not found all round.

    Hough's centres lie on a half-pixel grid (0.23 or 0.70 mm off at the close look, 0.47
    mm a pixel, in the sim) and it locks onto the inner or the outer rim, while a pipe
    takes a pellet only 0.6 mm narrower a side. Along each ray the grey rises from the
    dark bore to the light rim: where it crosses halfway between the two (interpolated
    between samples) is an edge point, and a least-squares circle through them, outliers
    dropped once, is the bore.
    """
    h, w = gray.shape
    ang = np.linspace(0, 2 * np.pi, EDGE_RAYS, endpoint=False)
    radii = np.arange(0.5 * r_in, 0.5 * (r_in + r_out), EDGE_STEP)
    xs = u + np.outer(np.cos(ang), radii)
    ys = v + np.outer(np.sin(ang), radii)
    if xs.min() < 0 or ys.min() < 0 or xs.max() > w - 2 or ys.max() > h - 2:
        return u, v
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    g = gray.astype(float)
    prof = (g[y0, x0] * (1 - fx) * (1 - fy) + g[y0, x0 + 1] * fx * (1 - fy)
            + g[y0 + 1, x0] * (1 - fx) * fy + g[y0 + 1, x0 + 1] * fx * fy)
    pts = []
    for k in range(EDGE_RAYS):
        row = prof[k]
        lo, hi = float(row[: len(row) // 3].min()), float(row.max())
        if hi - lo < 30:
            continue  # no edge on this ray (a shadow, a pellet beside the pipe)
        half = 0.5 * (lo + hi)
        above = np.nonzero(row >= half)[0]
        j = int(above[0]) if len(above) else 0
        if j == 0:
            continue
        t = (half - row[j - 1]) / max(row[j] - row[j - 1], 1e-6)
        r = radii[j - 1] + t * EDGE_STEP
        pts.append((u + r * np.cos(ang[k]), v + r * np.sin(ang[k])))
    if len(pts) < EDGE_RAYS * 0.6:
        return u, v
    P = np.asarray(pts)
    for _ in range(2):
        A = np.column_stack([2 * P[:, 0], 2 * P[:, 1], np.ones(len(P))])
        b = (P ** 2).sum(axis=1)
        (cu, cv, c), *_ = np.linalg.lstsq(A, b, rcond=None)
        r = float(np.sqrt(max(c + cu * cu + cv * cv, 0.0)))
        res = np.abs(np.hypot(P[:, 0] - cu, P[:, 1] - cv) - r)
        keep = res < max(1.0, 2.5 * float(np.median(res)))
        if keep.all() or keep.sum() < EDGE_RAYS * 0.5:
            break
        P = P[keep]
    if not (0.8 * r_in < r < 1.2 * r_in) or np.hypot(cu - u, cv - v) > 0.25 * r_in:
        return u, v
    return float(cu), float(cv)


def _dedupe(holes: list[Hole], gap: float) -> list[Hole]:
    """Merge circles of one pipe (inner and outer rims) into one hole."""
    out: list[Hole] = []
    for h in holes:
        if all(
            np.hypot(h.position[0] - o.position[0], h.position[1] - o.position[1]) > gap
            for o in out
        ):
            out.append(h)
    return sorted(out, key=lambda h: (round(h.position[1], 2), h.position[0]))


SEAT_DARK_RATIO = 0.27  # this much darker than before: the black pellet, not a shadow (>= 0.3)
SEAT_RADIUS = 0.075  # m around the place: where a pellet that did not go in comes to lie
SEAT_MAX_DARK_MM2 = 25.0  # more plate turned black than this is a pellet (one lies on ~800)
SEAT_GRID = 0.001  # m between the plate points looked at
SEAT_MEAN_PX = 5  # px: the side of the square each point's grey is the mean of
SEAT_FILLED_RATIO = 0.88  # the place's own mean grey, after / before: a seated pellet's top
# face in an empty bore keeps 0.13-0.35 of a pocket floor's light and 0.26-0.77 of a pipe
# bore's (40 lights each); an empty place keeps all of it


@dataclass
class Seat:
    """A seat check: how much of the surface around a pipe or pocket turned pellet-black."""

    dark_mm2: float  # area (outside pipes, pockets) darker than SEAT_DARK_RATIO of before
    filled_ratio: float  # the place's own mean grey, after / before (a pellet's top: < 0.88)
    seated: bool
    cleared_mm2: float = 0.0  # area as much lighter than before: a pellet lying there moved

    def to_json(self) -> dict[str, object]:
        """The perception/seat reply's body."""
        return {"seated": self.seated, "dark_mm2": round(self.dark_mm2, 1),
                "cleared_mm2": round(self.cleared_mm2, 1),
                "filled_ratio": round(self.filled_ratio, 3)}


@dataclass(frozen=True)
class SeatPlace:
    """A pipe or pocket as the seat check sees it (all in m, world frame)."""

    centre: tuple[float, float]
    floor_z: float  # the surface around it, where a pellet that did not go in lies
    top_z: float  # a seated pellet's top face
    face: float  # radius about `centre` that a seated pellet's top face always covers
    keep_out: float  # the pipe or pocket itself: not looked at for a pellet lying there
    radius: float  # a pellet standing within this of `centre` hides what is behind it
    height: float  # ... up to this over `floor_z`


def seat_check(before: np.ndarray, after: np.ndarray, cam: CameraModel, place: SeatPlace,
               filled: Sequence[Sequence[float]] = ()) -> Seat:
    """Whether a pellet let go into a pipe or a pocket went in, from one view before and one after.

    Both frames are taken from the same pose. Two things must hold.

    The place itself turned darker: a seated pellet's black top face now covers the
    middle of the bore or the pocket floor (`face` about `centre`, at `top_z`). An empty
    place keeps its light: a pellet that stayed in the fingers, or bounced off out of
    sight, is no placement.

    The surface around it is as it was, or in its shadow, which keeps at least 30 % of
    the light (`lighting.shadow_strength` at most 0.7): the surface within `keep_out` of
    `centre` is not looked at, nor what a pellet standing within `radius` of it, up to
    `height` over the surface, hides from the camera; the same for the `filled` ones. One
    that did not go in tips over the rim or falls beside it and lies on the surface (at
    `floor_z`): where it lies, the surface turned black (the pellet's albedo is a quarter
    of the dark hole plate's, a twentieth of a pipe's). A pellet that lay there before
    and was knocked a little further (a soak's, tipped in the pocket next door, fell flat
    when the fingers came down beside it) turns as much surface black as it uncovers:
    what counts is the black beyond what turned light again. Measured on rendered hole plates
    (12 lights, 2 pipes each): a seated pellet darkens 0 mm², one leaning over the rim at
    45-60 degrees at least 53, one lying beside the pipe 183.
    """
    centre, floor_z, height, radius = place.centre, place.floor_z, place.height, place.radius
    keep_out = place.keep_out
    axis = np.arange(-SEAT_RADIUS, SEAT_RADIUS + 1e-9, SEAT_GRID)
    gx, gy = np.meshgrid(axis, axis)
    x, y = centre[0] + gx.ravel(), centre[1] + gy.ravel()
    keep = np.hypot(gx, gy).ravel() <= SEAT_RADIUS
    # the ray to each surface point, from the surface up to `height`: a standing pellet
    # hides the points whose ray passes it (A: on the surface, B: at the pellet's top)
    c = cam.center
    lift = height / (c[2] - floor_z)
    bx, by = x + (c[0] - x) * lift, y + (c[1] - y) * lift
    for cx, cy in [centre, *((float(f[0]), float(f[1])) for f in filled)]:
        keep &= (np.hypot(x - cx, y - cy) > keep_out) & (
            _segment_distance(x, y, bx, by, cx, cy) > radius)
    x, y = x[keep], y[keep]
    uv = np.round(cam.project(np.column_stack([x, y, np.full_like(x, floor_z)]))).astype(int)
    h, w = after.shape[:2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    face = _in_view(cam, _disc(centre, place.face, place.top_z), w, h)
    if inside.mean() < 0.5 or face is None:
        return Seat(0.0, 1.0, False)  # the place is not in view: nothing says it is seated
    gray0, gray1 = to_gray(before), to_gray(after)
    ratio = float(gray1[face[1], face[0]].mean() / max(gray0[face[1], face[0]].mean(), 1.0))
    u, v = uv[inside, 0], uv[inside, 1]
    # the surface compared by its local mean: a pellet lying there is a patch many pixels
    # wide; on the dark plate a shadow keeps 30 % of the light, within one pixel's sensor
    # noise of the 27 % limit (a bench run's seated pellet had 29 mm² of lone points
    # scattered where the arm's shadow fell since the look before)
    g0 = cv2.blur(gray0, (SEAT_MEAN_PX, SEAT_MEAN_PX))[v, u].astype(float)
    g1 = cv2.blur(gray1, (SEAT_MEAN_PX, SEAT_MEAN_PX))[v, u].astype(float)
    mm2 = (SEAT_GRID * 1000) ** 2
    dark = float(np.count_nonzero(g1 < SEAT_DARK_RATIO * g0 - 2)) * mm2
    cleared = float(np.count_nonzero(g0 < SEAT_DARK_RATIO * g1 - 2)) * mm2
    return Seat(dark, ratio, dark - cleared <= SEAT_MAX_DARK_MM2 and ratio < SEAT_FILLED_RATIO,
                cleared)


def _disc(centre: tuple[float, float], radius: float, z: float) -> np.ndarray:
    """World points filling a horizontal disc, SEAT_GRID apart."""
    axis = np.arange(-radius, radius + 1e-9, SEAT_GRID / 2)
    gx, gy = (a.ravel() for a in np.meshgrid(axis, axis))
    keep = np.hypot(gx, gy) <= radius
    return np.column_stack([centre[0] + gx[keep], centre[1] + gy[keep],
                            np.full(int(keep.sum()), z)])


def _in_view(cam: CameraModel, points: np.ndarray, w: int, h: int) -> tuple[np.ndarray, ...] | None:
    """Pixel columns and rows of world points, or None unless all of them are in the image."""
    uv = np.round(cam.project(points)).astype(int)
    if not ((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)).all():
        return None
    return uv[:, 0], uv[:, 1]


def _segment_distance(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray,
                      px: float, py: float) -> np.ndarray:
    """Distance from (px, py) to each segment A-B (arrays of end points)."""
    dx, dy = bx - ax, by - ay
    t = np.clip(((px - ax) * dx + (py - ay) * dy) / np.maximum(dx * dx + dy * dy, 1e-18), 0, 1)
    return np.hypot(ax + t * dx - px, ay + t * dy - py)
