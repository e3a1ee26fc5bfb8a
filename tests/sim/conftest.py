"""Small real PyBullet worlds for the sim tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from cell.config import CellConfig
from sim.world import World


@pytest.fixture(scope="module")
def cfg() -> CellConfig:
    """The default configuration."""
    return CellConfig()


@pytest.fixture
def empty_world(cfg: CellConfig) -> Iterator[World]:
    """A world with the static cell and no pellets."""
    with World(cfg) as world:
        world.reset(seed=0, pellets=0)
        yield world
