"""Plane geometry of footprints: oriented rectangles and discs, overlap, distance, walls."""

from __future__ import annotations

import math
from dataclasses import dataclass

from cell.planning.model import Obs, PlanParams

Point = tuple[float, float]


@dataclass(frozen=True)
class Rect:
    """An oriented rectangle: centre, direction of its x side (rad), half extents."""

    cx: float
    cy: float
    angle: float
    hx: float
    hy: float

    def axes(self) -> tuple[Point, Point]:
        """Unit vectors of the rectangle's x and y sides in the world."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        return (c, s), (-s, c)

    def corners(self) -> list[Point]:
        """The four corners, counter-clockwise."""
        (ux, uy), (vx, vy) = self.axes()
        out = []
        for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            du, dv = a * self.hx, b * self.hy
            out.append((self.cx + du * ux + dv * vx, self.cy + du * uy + dv * vy))
        return out

    def to_local(self, x: float, y: float) -> Point:
        """A world point in the rectangle's own frame."""
        (ux, uy), (vx, vy) = self.axes()
        dx, dy = x - self.cx, y - self.cy
        return dx * ux + dy * uy, dx * vx + dy * vy

    def grown(self, margin: float) -> Rect:
        """The rectangle with every side moved out by margin."""
        return Rect(self.cx, self.cy, self.angle, self.hx + margin, self.hy + margin)

    def swept(self, dx: float, dy: float) -> Rect:
        """The area covered while translating by (dx, dy); exact along its own axes."""
        (ux, uy), (vx, vy) = self.axes()
        du, dv = dx * ux + dy * uy, dx * vx + dy * vy
        return Rect(self.cx + dx / 2, self.cy + dy / 2, self.angle,
                    self.hx + abs(du) / 2, self.hy + abs(dv) / 2)


@dataclass(frozen=True)
class Disc:
    """A disc: centre and radius."""

    cx: float
    cy: float
    r: float


Shape = Rect | Disc


def half_along(shape: Shape, ex: float, ey: float) -> float:
    """Half the shape's extent along the unit direction (ex, ey)."""
    if isinstance(shape, Disc):
        return shape.r
    (ux, uy), (vx, vy) = shape.axes()
    return shape.hx * abs(ux * ex + uy * ey) + shape.hy * abs(vx * ex + vy * ey)


def moved(shape: Shape, dx: float, dy: float) -> Shape:
    """The shape translated by (dx, dy)."""
    if isinstance(shape, Disc):
        return Disc(shape.cx + dx, shape.cy + dy, shape.r)
    return Rect(shape.cx + dx, shape.cy + dy, shape.angle, shape.hx, shape.hy)


def footprint(obs: Obs, params: PlanParams) -> Shape:
    """A pellet's shadow on the table: a disc if standing, else its projected rectangle."""
    x, y = obs.position[0], obs.position[1]
    if not obs.lying or obs.yaw is None:
        return Disc(x, y, params.diameter / 2)
    return Rect(x, y, obs.yaw, params.projected_length(obs) / 2, params.diameter / 2)


def _rect_point_distance(rect: Rect, x: float, y: float) -> float:
    """Distance from a point to a rectangle (0 inside)."""
    u, v = rect.to_local(x, y)
    return math.hypot(max(abs(u) - rect.hx, 0.0), max(abs(v) - rect.hy, 0.0))


def _rects_overlap(a: Rect, b: Rect) -> bool:
    """Separating-axis test of two oriented rectangles (touching does not count)."""
    dx, dy = b.cx - a.cx, b.cy - a.cy
    a_axes, b_axes = a.axes(), b.axes()
    for ax, ay in (*a_axes, *b_axes):
        ra = a.hx * abs(a_axes[0][0] * ax + a_axes[0][1] * ay) + a.hy * abs(
            a_axes[1][0] * ax + a_axes[1][1] * ay)
        rb = b.hx * abs(b_axes[0][0] * ax + b_axes[0][1] * ay) + b.hy * abs(
            b_axes[1][0] * ax + b_axes[1][1] * ay)
        if abs(dx * ax + dy * ay) >= ra + rb:
            return False
    return True


def depth_into(a: Rect, b: Rect) -> float:
    """How deep the deepest corner of `a` lies inside `b` (0 when none is inside)."""
    deepest = 0.0
    for x, y in a.corners():
        u, v = b.to_local(x, y)
        deepest = max(deepest, min(b.hx - abs(u), b.hy - abs(v)))
    return deepest


def overlaps(a: Shape, b: Shape, margin: float = 0.0) -> bool:
    """True when the shapes come nearer than margin (rectangles grown square-cornered)."""
    if isinstance(a, Disc) and isinstance(b, Disc):
        return math.hypot(a.cx - b.cx, a.cy - b.cy) < a.r + b.r + margin
    if isinstance(a, Disc):
        a, b = b, a
    if isinstance(b, Disc):
        assert isinstance(a, Rect)
        return _rect_point_distance(a, b.cx, b.cy) < b.r + margin
    assert isinstance(a, Rect)
    return _rects_overlap(a.grown(margin), b)


def _segment_point_distance(p: Point, q: Point, x: float, y: float) -> float:
    """Distance from a point to the segment pq."""
    ex, ey = q[0] - p[0], q[1] - p[1]
    n2 = ex * ex + ey * ey
    t = 0.0 if n2 == 0 else min(max(((x - p[0]) * ex + (y - p[1]) * ey) / n2, 0.0), 1.0)
    return math.hypot(x - p[0] - t * ex, y - p[1] - t * ey)


def distance(a: Shape, b: Shape) -> float:
    """Smallest distance between two shapes (0 when they overlap)."""
    if isinstance(a, Disc) and isinstance(b, Disc):
        return max(math.hypot(a.cx - b.cx, a.cy - b.cy) - a.r - b.r, 0.0)
    if isinstance(a, Disc):
        a, b = b, a
    if isinstance(b, Disc):
        assert isinstance(a, Rect)
        return max(_rect_point_distance(a, b.cx, b.cy) - b.r, 0.0)
    assert isinstance(a, Rect)
    if _rects_overlap(a, b):
        return 0.0
    best = math.inf
    for one, other in ((a, b), (b, a)):
        pts = other.corners()
        for x, y in one.corners():
            for k in range(4):
                best = min(best, _segment_point_distance(pts[k], pts[(k + 1) % 4], x, y))
    return best


def wall_clearance(shape: Shape, tray_size: float) -> float:
    """Distance from a shape to the tray's rim (negative when it reaches into the rim)."""
    half = tray_size / 2
    if isinstance(shape, Disc):
        return half - max(abs(shape.cx), abs(shape.cy)) - shape.r
    return min(half - max(abs(x), abs(y)) for x, y in shape.corners())


def hits_wall(shape: Shape, params: PlanParams) -> bool:
    """True when a shape comes nearer than the safety margin to the tray's rim."""
    return wall_clearance(shape, params.tray_size) < params.safety_margin
