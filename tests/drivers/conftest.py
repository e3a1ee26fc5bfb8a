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



def pick_standing(robot: SimKuka, cfg: CellConfig, width: float = 0.03,
                  diameter: float | None = None) -> int:
    """Stand a pellet at the world origin, grip it from above and lift it to 16 cm; its body."""
    from cell.bus.messages import Grasp, MoveStep
    from trees.common import STANDING_GRIP_DOWN

    L = cfg.pellet.length
    body = robot.world.add_pellet([0.0, 0.0, L / 2 + 0.0005], [0.0, 0.0, 0.0, 1.0],
                                  diameter=diameter)
    robot.world.settle()
    grasp = Grasp.down(0.0, 0.0, L - STANDING_GRIP_DOWN, 0.0)
    robot.begin_gripper("open", width=width)
    assert robot.run_until_idle(3.0)
    robot.begin_move_path([MoveStep(pose=grasp.pose(z=L + 0.06)),
                           MoveStep(pose=grasp.pose(), linear=True)])
    assert robot.run_until_idle(10.0)
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0) and robot.gripper is not None and robot.gripper.holding
    robot.begin_move_path([MoveStep(pose=grasp.pose(z=0.16), linear=True)])
    assert robot.run_until_idle(10.0)
    return body
