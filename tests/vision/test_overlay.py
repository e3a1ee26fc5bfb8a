"""Overlay drawing: a decodable PNG of the frame with what was found."""

from __future__ import annotations

import cv2
import numpy as np

from cell.vision.overlay import draw, to_png
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from tests.vision.conftest import Scene


def test_overlay_png_decodes(scenes: list[Scene], spec: PelletSpec) -> None:
    scene = scenes[0]
    rgb = scene.frame.rgb
    result = detect_frame(rgb, scene.cam, spec, cluster="heuristic")
    assert result.pellets
    bgr = draw(rgb, result.regions, result.pellets, scene.cam, spec, holes=[(100.0, 80.0, 12.0)])
    assert bgr.shape == rgb.shape and not np.array_equal(bgr, rgb[..., ::-1])
    png = to_png(bgr)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    back = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert back is not None and np.array_equal(back, bgr)
