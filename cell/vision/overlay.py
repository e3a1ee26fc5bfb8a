"""Overlays drawn like the paper's figures 9–13, as PNG bytes."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from cell.vision.camera import CameraModel
from cell.vision.geometry import axis_vector, silhouette
from cell.vision.pose import Detection, PelletSpec
from cell.vision.segmentation import Region

ORANGE = (0, 140, 255)  # BGR
GREEN = (0, 200, 0)
RED = (0, 0, 255)
BLUE = (255, 80, 0)
CYAN = (255, 255, 0)
MAGENTA = (255, 0, 255)


def draw(
    rgb: np.ndarray,
    regions: Sequence[Region],
    pellets: Sequence[Detection],
    cam: CameraModel | None = None,
    spec: PelletSpec | None = None,
    holes: Sequence[tuple[float, float, float]] = (),
) -> np.ndarray:
    """BGR image: approximated polygons orange, longest edge green, its vertices red,
    centres blue, circles for standing pellets, fitted silhouettes thin magenta."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    for region in regions:
        contour = region.contour.reshape(-1, 1, 2).astype(np.int32)
        poly = cv2.approxPolyDP(contour, 3.0, True).reshape(-1, 2)
        cv2.polylines(img, [poly], True, ORANGE, 1, cv2.LINE_AA)
        if len(poly) >= 2:
            lengths = [
                np.linalg.norm(poly[(i + 1) % len(poly)] - poly[i]) for i in range(len(poly))
            ]
            i = int(np.argmax(lengths))
            a, b = poly[i], poly[(i + 1) % len(poly)]
            cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), GREEN, 2, cv2.LINE_AA)
            for p in (a, b):
                cv2.circle(img, tuple(int(v) for v in p), 3, RED, -1, cv2.LINE_AA)
    for det in pellets:
        u, v = (int(round(c)) for c in det.pixel)
        if cam is not None and spec is not None:
            axis = (
                np.array([0, 0, 1.0]) if det.yaw is None else axis_vector(det.yaw, det.inclination)
            )
            sil = silhouette(cam, np.asarray(det.position), axis, spec.diameter, spec.length)
            cv2.polylines(img, [np.round(sil).astype(np.int32)], True, MAGENTA, 1, cv2.LINE_AA)
            if det.state == "standing":
                r = (
                    spec.diameter
                    / 2
                    * cam.focal()
                    / max(cam.depth_of(np.asarray(det.position) + [0, 0, spec.length / 2]), 1e-6)
                )
                cv2.circle(img, (u, v), int(round(r)), CYAN, 1, cv2.LINE_AA)
        if det.yaw is not None and cam is not None and spec is not None:
            half = axis_vector(det.yaw, det.inclination) * spec.length / 2
            ends = cam.project(
                np.vstack([np.asarray(det.position) - half, np.asarray(det.position) + half])
            )
            cv2.line(
                img,
                tuple(int(v) for v in ends[0]),
                tuple(int(v) for v in ends[1]),
                BLUE,
                1,
                cv2.LINE_AA,
            )
        cv2.circle(img, (u, v), 3, BLUE, -1, cv2.LINE_AA)
        cv2.putText(
            img, det.state[:2], (u + 5, v - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, BLUE, 1, cv2.LINE_AA
        )
    for hu, hv, hr in holes:
        centre = (int(round(hu)), int(round(hv)))
        cv2.circle(img, centre, int(round(hr)), GREEN, 1, cv2.LINE_AA)
        cv2.circle(img, centre, 2, RED, -1)
    return img


def to_png(bgr: np.ndarray) -> bytes:
    """PNG bytes of a BGR image."""
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError("PNG encoding failed")
    return bytes(buf)

