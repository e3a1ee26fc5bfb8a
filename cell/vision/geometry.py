"""Pellet geometry seen through the camera: silhouettes, axis angles and plane mappings."""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from cell.vision.camera import CameraModel

RIM_POINTS = 24


def axis_vector(yaw: float, inclination: float) -> np.ndarray:
    """Unit axis of a pellet with a yaw about +z and an inclination above the table."""
    c = math.cos(inclination)
    return np.array([c * math.cos(yaw), c * math.sin(yaw), math.sin(inclination)])


_CIRCLES: dict[int, np.ndarray] = {}


def _circle(n: int) -> np.ndarray:
    if n not in _CIRCLES:
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        _CIRCLES[n] = np.c_[np.cos(ang), np.sin(ang)]
    return _CIRCLES[n]


def silhouette(
    cam: CameraModel, center: np.ndarray, axis: np.ndarray, diameter: float, length: float
) -> np.ndarray:
    """Image polygon (M, 2) of a cylinder's silhouette: the hull of its projected rims."""
    return silhouettes(cam, center, axis, diameter, length)[0]


def silhouettes(
    cam: CameraModel,
    centers: np.ndarray,
    axes: np.ndarray,
    diameter: float,
    length: float,
    n: int = RIM_POINTS,
) -> list[np.ndarray]:
    """Silhouette polygons of many cylinders at once (batched projection)."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    a = np.asarray(axes, np.float64).reshape(-1, 3)
    if len(c) == 1:
        return [_silhouette_one(cam, c[0].tolist(), a[0].tolist(), diameter, length, n)]
    a = a / np.sqrt((a * a).sum(axis=1))[:, None]
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    flat = np.abs(az) < 0.9
    u, v = np.empty_like(a), np.empty_like(a)  # columns filled in place: cheaper than np.stack
    u[:, 0] = np.where(flat, ay, 0.0)
    u[:, 1] = np.where(flat, -ax, az)
    u[:, 2] = np.where(flat, 0.0, -ay)
    u /= np.sqrt((u * u).sum(axis=1))[:, None]
    v[:, 0] = ay * u[:, 2] - az * u[:, 1]
    v[:, 1] = az * u[:, 0] - ax * u[:, 2]
    v[:, 2] = ax * u[:, 1] - ay * u[:, 0]
    cos, sin = _rim(n, diameter)
    ring = cos * u[:, None, :]
    ring += sin * v[:, None, :]
    half = (a * (length / 2))[:, None, :]
    pts = np.empty((len(c), 2 * n, 3))  # both rims written in place: no concatenation
    np.add(c[:, None, :] + half, ring, out=pts[:, :n])
    np.add(c[:, None, :] - half, ring, out=pts[:, n:])
    px = cam.project(pts.reshape(-1, 3)).astype(np.float32).reshape(len(c), 2 * n, 2)
    hull = cv2.convexHull
    return [hull(p)[:, 0] for p in px]


def _silhouette_one(
    cam: CameraModel, c: list[float], a: list[float], diameter: float, length: float, n: int
) -> np.ndarray:
    """`silhouettes` of one cylinder: its frame (u, v, axis) in scalars, the same figures.

    Most silhouettes are asked for one at a time; numpy's per-call cost on 3-vectors is
    most of their time, and Python's float arithmetic is the same IEEE arithmetic.
    """
    norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    ax, ay, az = a[0] / norm, a[1] / norm, a[2] / norm
    u = (ay, -ax, 0.0) if abs(az) < 0.9 else (0.0, az, -ay)
    un = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    ux, uy, uz = u[0] / un, u[1] / un, u[2] / un
    v = np.array([ay * uz - az * uy, az * ux - ax * uz, ax * uy - ay * ux])
    cos, sin = _rim(n, diameter)
    ring = cos[0] * np.array([ux, uy, uz])
    ring += sin[0] * v
    h = length / 2
    hx, hy, hz = ax * h, ay * h, az * h
    pts = np.empty((2 * n, 3))
    np.add(np.array([c[0] + hx, c[1] + hy, c[2] + hz]), ring, out=pts[:n])
    np.add(np.array([c[0] - hx, c[1] - hy, c[2] - hz]), ring, out=pts[n:])
    return np.asarray(cv2.convexHull(cam.project(pts).astype(np.float32))[:, 0])


@functools.lru_cache(maxsize=16)
def _rim(n: int, diameter: float) -> tuple[np.ndarray, np.ndarray]:
    """A rim's cosines and sines (1, n, 1) times its radius (made once per size)."""
    cs = _circle(n) * (diameter / 2)
    return cs[None, :, 0, None].copy(), cs[None, :, 1, None].copy()


def edge_lines(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (P, S, 2) and offsets (P, S) of convex polygons' edge lines.

    Polygons with fewer than S vertices are padded with their last vertex; a padding
    edge has no length and an infinite offset, so no point is ever outside it.
    """
    n = max(len(p) for p in polys)
    if all(len(p) == n for p in polys):
        a = np.array(polys, np.float64)
    else:
        a = np.empty((len(polys), n, 2))
        for k, p in enumerate(polys):
            a[k, : len(p)] = p
            a[k, len(p) :] = p[-1]
    nxt = np.empty_like(a)  # the next vertex, as np.roll would give it (the padding closes)
    nxt[:, :-1] = a[:, 1:]
    nxt[:, -1] = a[:, 0]
    e = nxt - a
    nxt = a + e
    area = (a[..., 0] * nxt[..., 1] - nxt[..., 0] * a[..., 1]).sum(axis=1)
    length = np.hypot(e[..., 0], e[..., 1])
    nrm = np.empty_like(e)  # the hull's orientation decides which side is out
    nrm[..., 0], nrm[..., 1] = e[..., 1], -e[..., 0]
    nrm *= (np.where(area > 0, 1.0, -1.0)[:, None] / np.maximum(length, 1e-12))[..., None]
    off = np.where(length > 1e-9, (nrm * a).sum(axis=2), np.inf)
    return nrm, off


def signed_distances(points: np.ndarray, polys: list[np.ndarray]) -> np.ndarray:
    """Signed distances (P, N) of points to each of many convex polygons, positive outside.

    The largest of a point's signed distances to a polygon's edge lines: exact inside and
    wherever an edge is the nearest feature; beyond a vertex a little short, which for a
    silhouette's dense hull (two rims of 24 points) is a small fraction of a pixel near
    the outline, where the distances are used.
    """
    nrm, off = edge_lines(polys)
    pts = np.asarray(points, np.float64)
    d = (pts @ nrm.reshape(-1, 2).T).reshape(len(pts), *off.shape) - off  # matmul, not einsum
    return np.asarray(d.max(axis=2).T)


def signed_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """`signed_distances` to one convex polygon: (N,)."""
    return signed_distances(points, [poly])[0]


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid of a polygon (M, 2)."""
    m = cv2.moments(poly.astype(np.float32))
    if abs(m["m00"]) < 1e-9:
        return np.asarray(poly, np.float64).mean(axis=0)
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


def image_angle_to_yaw(cam: CameraModel, pixel: np.ndarray, angle: float, z: float) -> float:
    """World yaw in [0, π) of an image direction `angle` (rad, atan2(dv, du)) at a pixel."""
    step = 10.0
    a = np.asarray(pixel, np.float64)
    d = np.array([math.cos(angle), math.sin(angle)]) * step
    w = cam.pixel_to_plane(np.vstack([a - d, a + d]), z)
    return wrap_pi(math.atan2(w[1, 1] - w[0, 1], w[1, 0] - w[0, 0]))


def yaw_to_image_angle(cam: CameraModel, point: np.ndarray, yaw: float) -> float:
    """Image direction angle in [0, π) of a world yaw at a world point."""
    d = np.array([math.cos(yaw), math.sin(yaw), 0.0]) * 0.005
    px = cam.project(np.vstack([point - d, point + d]))
    return wrap_pi(math.atan2(px[1, 1] - px[0, 1], px[1, 0] - px[0, 0]))


def wrap_pi(angle: float) -> float:
    """An axis angle folded into [0, π) (a pellet is symmetric end for end)."""
    return float(angle % math.pi)


def axis_error(a: float, b: float) -> float:
    """Smallest difference (rad, in [0, π/2]) between two axis angles modulo π."""
    d = abs(wrap_pi(a) - wrap_pi(b))
    return min(d, math.pi - d)

