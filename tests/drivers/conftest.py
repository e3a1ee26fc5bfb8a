"""Fixtures: one real PyBullet world with the KUKA (no pellets) per test module."""

from __future__ import annotations

import functools
from collections.abc import Iterator

import pytest

from cell.config import CellConfig
from drivers.bullet.kinematics import Kinematics
from drivers.bullet.kuka_model import load_kuka
from drivers.bullet.sim_kuka import SimKuka
from sim.world import World


@pytest.fixture(scope="module")
def cfg() -> CellConfig:
    """The default configuration."""
    return CellConfig()


@pytest.fixture(scope="module")
def kin(cfg: CellConfig) -> Iterator[Kinematics]:
    """A kinematic model in its own client."""
    k = Kinematics(cfg)
    yield k
    k.close()


@pytest.fixture(scope="module")
def world(cfg: CellConfig) -> Iterator[World]:
    """A world with the robot and no pellets."""
    w = World(cfg, functools.partial(load_kuka, cfg=cfg))
    w.reset(pellets=0)
    yield w
    w.close()


@pytest.fixture()
def robot(world: World, cfg: CellConfig) -> Iterator[SimKuka]:
    """A connected driver at home, gripper open (the world is reset for every test)."""
    world.reset(pellets=0)
    r = SimKuka(world, cfg)
    with r:
        yield r

