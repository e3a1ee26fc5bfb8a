"""Real rendered sim scenes for the vision tests (built once per session)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.pose import PelletSpec
from sim.render import Frame, capture_pose
from sim.world import World

SCENE_SEEDS = (0, 1, 2)


@dataclass
class Scene:
    """One seeded capture-pose frame with its ground truth and the true camera."""

    seed: int
    frame: Frame
    cam: CameraModel
    bodies: list[int]
    truth: list[dict[str, Any]]


@pytest.fixture(scope="session")
def cfg() -> CellConfig:
    """The default configuration."""
    return CellConfig()


@pytest.fixture(scope="session")
def spec(cfg: CellConfig) -> PelletSpec:
    """The nominal pellet."""
    return PelletSpec(cfg.pellet.diameter, cfg.pellet.length)


@pytest.fixture(scope="session")
def world(cfg: CellConfig) -> Iterator[World]:
    """One PyBullet world shared by the vision tests (each test resets it)."""
    with World(cfg) as w:
        yield w


@pytest.fixture(scope="session")
def scenes(world: World, cfg: CellConfig) -> list[Scene]:
    """Default 10-pellet scenes of a few seeds, seen from the capture pose."""
    out = []
    T = capture_pose(cfg)
    for seed in SCENE_SEEDS:
        world.reset(seed, 10)
        frame = world.render_debug(T, frame_index=0)
        cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)
        out.append(Scene(seed, frame, cam, [i.body for i in world.pellets],
                         world.truth_pellets()))
    return out
