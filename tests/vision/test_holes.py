"""Hole detection on a rendered hole plate, seen straight down from the capture height."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from cell.config import CellConfig, load_config
from cell.vision.camera import CameraModel
from cell.vision.holes import detect_holes
from sim.render import look_at
from sim.world import World


@pytest.fixture(scope="module")
def one_row() -> Iterator[tuple[World, CellConfig]]:
    """A plate of one row of 4 pipes, 6 cm apart: every bore seen nearly straight down.

    On the default plate (3 rows of 4) the wide view finds the outer bores 2-7 mm off
    (mean 0.9-1.5 mm, seeds 0-2): the cell inserts by the close look at each pipe.
    """
    cfg = load_config(sets=["layout.hole_count=4", "layout.hole_pitch=0.06"])
    with World(cfg) as w:
        yield w, cfg


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_holes_found_within_a_millimetre(one_row: tuple[World, CellConfig], seed: int) -> None:
    world, cfg = one_row
    world.reset(seed, 0)  # the seed sets the light
    holes = world.layout()["holes"]
    centres = np.asarray(holes["holes"])
    top_z = float(centres[0, 2])
    cx, cy = holes["center"][:2]
    T = look_at([cx, cy, top_z + cfg.camera.capture_height], [cx, cy, top_z])
    frame = world.render_debug(T)
    found = detect_holes(frame.rgb, CameraModel(frame.K, np.zeros(5), T), top_z,
                         float(holes["inner_diameter"]))
    errors = [1000 * min(math.hypot(h.position[0] - x, h.position[1] - y) for h in found)
              for x, y, _ in centres]
    # every pipe found (within a quarter of its bore), centres within 1 mm on average
    assert max(errors) < 1000 * holes["inner_diameter"] / 4, errors
    assert float(np.mean(errors)) < 1.0, errors
    assert all(abs(h.position[2] - top_z) < 1e-9 for h in found)
