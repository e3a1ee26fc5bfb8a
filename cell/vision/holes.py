"""Hole detection (paper §3.4.3): Hough circles of the pipe openings, in world coordinates."""

from __future__ import annotations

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
        if not _bright_rim(gray, u, v, r_in, r_out):
            continue  # a pipe opening is a light rim around a dark bore
        holes.append(
            Hole((float(u), float(v)), float(r), (float(pos[0]), float(pos[1]), float(pos[2])))
        )
    return _dedupe(holes, 0.6 * inner_diameter)


def _bright_rim(gray: np.ndarray, u: float, v: float, r_in: float, r_out: float) -> bool:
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
    return float(np.mean(rim > bore + 60)) > 0.8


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
