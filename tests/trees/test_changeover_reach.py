"""The change-over's moves in a real PyBullet world: reached, touching no station.

A pedestal too low or too wide makes the wrist camera (below a horizontal tool) or the
forearm press on the table; the arm then stops short and every change-over waits out
the settle timeout with the pellet at the wrong height.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pybullet as p
import pytest

from cell.bus.messages import HeldPellet, MoveStep
from cell.config import CellConfig
from cell.geometry import tool_down
from drivers.bullet.kuka_model import load_kuka
from drivers.bullet.sim_kuka import SimKuka
from sim.world import World
from trees import board
from trees.changeover import make_targets

HELD = {
    "sleeping": HeldPellet(upright=False, inclination=0.0, sign=1.0),
    "sleeping, turned the other way": HeldPellet(upright=False, inclination=0.0, sign=-1.0),
    "slant": HeldPellet(upright=False, inclination=0.6, sign=1.0),
}


class Board:
    """The blackboard as the target functions read it (a key's `read` is `bb.get(path)`)."""

    def __init__(self, values: dict[str, Any]) -> None:
        self.values = values

    def get(self, key: str) -> Any:
        return self.values[key]


@pytest.fixture(scope="module")
def cell() -> Iterator[tuple[CellConfig, World, SimKuka]]:
    cfg = CellConfig()
    world = World(cfg, functools.partial(load_kuka, cfg=cfg))
    world.reset(pellets=0)
    robot = SimKuka(world, cfg)
    with robot:
        yield cfg, world, robot
    world.close()


def station_contacts(world: World, robot: SimKuka) -> list[tuple[str, int]]:
    """(station, robot link) of every contact between the arm and the static cell."""
    names = {body: name for name, body in world.sim_bodies().items()}
    return sorted({(names[c[2]], c[3])
                   for c in p.getContactPoints(bodyA=robot.body, physicsClientId=world.client)
                   if c[2] in names})


# where the pellet was lifted (x, y, yaw): the centre, and a pick whose arm configuration,
# carried over to the pedestal, led the retreat into self-collision
LIFTS = {"centre": (0.0, 0.0, 0.0), "far side": (0.104, -0.044, -0.58)}


@pytest.mark.parametrize("lift", list(LIFTS))
@pytest.mark.parametrize("held", list(HELD), ids=list(HELD))
def test_the_change_over_moves_touch_no_station(
    cell: tuple[CellConfig, World, SimKuka], held: str, lift: str
) -> None:
    cfg, world, robot = cell
    world.reset(pellets=0)
    robot.on_reset()
    targets = make_targets(cfg)
    bb = Board({board.HELD.path: HELD[held]})
    x, y, yaw = LIFTS[lift]
    robot.begin_move_pose(np.asarray(tool_down(x, y, 0.05, yaw)))  # at the pellet
    assert robot.run_until_idle(10.0)
    # lifted, then to the pedestal one move at a time (as robot/move with `then` would
    # plan them, without the blend), then the retreat
    moves = [{"pose": tool_down(x, y, 0.16, yaw), "linear": True},
             *targets["to_pedestal"](bb), *targets["retreat"](bb)]
    for i, body in enumerate(moves):
        step = MoveStep.model_validate({k: v for k, v in body.items() if k != "blend"})
        robot.begin_move_path([step])
        assert robot.run_until_idle(10.0), f"move {i} did not end"
        assert not robot.fault, f"move {i} stopped short: {robot.motion_error}"
        assert station_contacts(world, robot) == [], f"move {i}"
        reached = robot.tcp_pose()[:3, 3]
        assert np.linalg.norm(reached - body["pose"][:3]) < 1e-3, f"move {i}"
    assert math.isfinite(robot.max_tracking_error)
