"""The change-over's moves in a real PyBullet world: reached, touching no station, and a
pellet stood up on the pedestal stays standing there.

A pedestal too low or too wide makes the wrist camera (below a horizontal tool) or the
forearm press on the table; the arm then stops short and every change-over waits out
the settle timeout with the pellet at the wrong height. A released pellet that clings
to a pad leaves with the retreat and falls off the pedestal.
"""

from __future__ import annotations

import functools
import math
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from cell.bus.messages import Grasp, HeldPellet, MoveStep
from cell.config import CellConfig
from cell.geometry import tool_down
from cell.stations import Stations
from drivers.bullet.kuka_model import load_kuka
from drivers.bullet.sim_kuka import SimKuka
from sim.truth import inclination
from sim.world import World
from trees import board
from trees.changeover import (
    blind_open_width,
    make_targets,
    quarter_turn_joints,
    stood_up,
)
from trees.common import one_pellet_width, release_width

HELD = {
    "sleeping": HeldPellet(upright=False, inclination=0.0, sign=1.0),
    "sleeping, turned the other way": HeldPellet(upright=False, inclination=0.0, sign=-1.0),
    "slant": HeldPellet(upright=False, inclination=0.6, sign=1.0),
    "slant, its rising end not seen": HeldPellet(upright=False, inclination=0.6, sign=1.0,
                                                 sign_known=False),
}


class Board:
    """The blackboard as the target functions read it and a Compute writes it (a key's
    `read` is `bb.get(path)`, its `write` `bb.set(path, value)`)."""

    def __init__(self, values: dict[str, Any]) -> None:
        self.values = values

    def get(self, key: str) -> Any:
        return self.values[key]

    def set(self, key: str, value: Any, overwrite: bool = True) -> None:
        self.values[key] = value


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


def follow(robot: SimKuka, bodies: list[dict[str, Any]]) -> None:
    """Move through target bodies as `Moves` sends them: a blended run is one path."""
    group: list[MoveStep] = []
    for body in bodies:
        group.append(MoveStep.model_validate({k: v for k, v in body.items() if k != "blend"}))
        if not body.get("blend"):
            robot.begin_move_path(group)
            assert robot.run_until_idle(10.0) and not robot.fault, robot.motion_error
            group = []


def gripper(robot: SimKuka, command: str, **kwargs: float) -> None:
    robot.begin_gripper(command, **kwargs)
    assert robot.run_until_idle(3.0)


SET_DOWNS = 16
# A firm grip (200 solver iterations while the fingers hold, no creep) stands the pellet
# where the grip has it: over 48 seeded set-downs 1.9 mm off the centre (median), 4.5 mm
# (p90), 6.7 mm at most; with the creeping grip (80) the pellet slid straight in the
# fingers: 1.5 / 2.5 / 2.8 mm. Upright on the pedestal's top (60 mm wide) within 10 mm.
SET_DOWN_MAX_OFF = 0.010
SET_DOWN_MEDIAN_OFF = 0.003
# Gripped again blind (`stood_up`), closing along the set-down's tool direction, the pellet
# is held on the TCP axis: over 6 seeded set-downs 0.0-0.2 mm off it along the pads, 1.5 mm
# once (it stood off sideways too); the pads along the tool direction left it 0.4-4.3 mm
# off, as far as it stood, and its foot as far off the pipe at the insertion.
IN_HAND_MEDIAN_OFF = 0.0008
IN_HAND_MAX_OFF = 0.0025


def test_a_pellet_stood_up_on_the_pedestal_stays_there(
    cell: tuple[CellConfig, World, SimKuka]
) -> None:
    # seeded sleeping pellets, gripped a little off their centre at either wrist turn, are
    # carried to the pedestal, stood up, let go and left by the retreat
    cfg, world, robot = cell
    targets = make_targets(cfg)
    bb = Board({board.HELD.path: HeldPellet(upright=False, inclination=0.0, sign=1.0)})
    ped = Stations.from_config(cfg).pedestal
    d, length = cfg.pellet.diameter, cfg.pellet.length
    rng = random.Random(0)
    fallen, offsets, in_hand = [], [], []
    for k in range(SET_DOWNS):
        yaw, turned = rng.uniform(-math.pi, math.pi), rng.random() < 0.5
        along, across = rng.uniform(-0.002, 0.002), rng.uniform(-0.001, 0.001)
        world.reset(pellets=0)
        robot.on_reset()
        axis = Rotation.from_euler("z", yaw) * Rotation.from_euler("y", math.pi / 2)
        body = world.add_pellet([0.0, 0.0, d / 2], axis.as_quat().tolist())
        world.settle()
        x = along * math.cos(yaw) - across * math.sin(yaw)
        y = along * math.sin(yaw) + across * math.cos(yaw)
        g = Grasp.down(x, y, d / 2, yaw + (math.pi if turned else 0.0))
        gripper(robot, "open", width=cfg.robot.gripper_max_width / 2)
        follow(robot, [{"pose": g.pose(z=0.08)}, {"pose": g.pose(), "linear": True}])
        gripper(robot, "close", force=cfg.robot.gripper_default_force)
        follow(robot, [{"pose": g.pose(z=0.16), "linear": True}, *targets["to_pedestal"](bb)])
        gripper(robot, "open", width=blind_open_width(cfg))
        follow(robot, targets["retreat"](bb))
        world.settle()
        pos, quat = world.pellet_pose(body)
        standing = math.degrees(inclination(quat)) > 80
        offsets.append(math.dist(pos[:2], ped.centre))
        if not (standing and abs(pos[2] - (ped.top_z + length / 2)) < 2e-3
                and offsets[-1] < SET_DOWN_MAX_OFF):
            fallen.append((k, pos.round(4).tolist(), round(math.degrees(inclination(quat)), 1)))
            continue
        # gripped again where it was let go, blind, and lifted: on the TCP axis
        regrip = Board({board.HELD.path: bb.values[board.HELD.path]})
        stood_up(cfg)(regrip)
        follow(robot, targets["regrasp_standing"](regrip))
        gripper(robot, "close", force=cfg.robot.gripper_default_force)
        assert robot.gripper is not None and robot.gripper.holding
        follow(robot, targets["lift"](regrip))
        in_hand.append(float(np.hypot(*in_hand_offset(world, robot, body))))
    assert fallen == []
    assert float(np.median(in_hand)) < IN_HAND_MEDIAN_OFF, in_hand
    assert max(in_hand) < IN_HAND_MAX_OFF, in_hand
    # where it stands: the cell looks at the pedestal before the re-grasp, so any place on
    # its top does; near the centre is what the set-down aims at
    assert float(np.median(offsets)) < SET_DOWN_MEDIAN_OFF, offsets


def grip_leaning(cfg: CellConfig, world: World, robot: SimKuka, incl: float, rise: float,
                 yaw: float, size: float = 1.0, shift: float = 0.0) -> tuple[int, Grasp]:
    """A slant pellet at `incl`, rising towards `rise`, gripped straight down at TCP yaw
    `yaw`, `shift` towards its raised end (held still by a joint to the world while the
    fingers close, then free): its body and the grasp."""
    world.reset(pellets=0)
    robot.on_reset()
    axis = Rotation.from_euler("z", rise) * Rotation.from_euler("y", math.pi / 2 - incl)
    centre = [0.0, 0.0, 0.05]
    body = world.add_pellet(centre, axis.as_quat().tolist(), length=cfg.pellet.length * size,
                            diameter=cfg.pellet.diameter * size)
    hold = p.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                              centre, childFrameOrientation=axis.as_quat().tolist(),
                              physicsClientId=world.client)
    run = shift * math.cos(incl)
    g = Grasp.down(run * math.cos(rise), run * math.sin(rise),
                   centre[2] + shift * math.sin(incl), yaw)
    gripper(robot, "open", width=cfg.robot.gripper_max_width / 2)
    follow(robot, [{"pose": g.pose(z=0.12)}, {"pose": g.pose(), "linear": True}])
    gripper(robot, "close", force=cfg.robot.gripper_default_force)
    p.removeConstraint(hold, physicsClientId=world.client)
    return body, g


def set_down(robot: SimKuka, targets: dict[str, Any], bb: Board) -> Any:
    """The guarded line onto the pedestal (`set_down`), as robot/move runs it: the contact
    that stopped it (None: it reached its end)."""
    (down,) = targets["set_down"](bb)
    robot.begin_move_path([MoveStep.model_validate(
        {k: v for k, v in down.items() if k != "stop_force"})], stop_force=down["stop_force"])
    assert robot.run_until_idle(10.0)
    return robot.contact


def in_hand_offset(world: World, robot: SimKuka, body: int) -> tuple[float, float]:
    """The pellet's centre off the TCP axis (along the pads, across them), m."""
    T = robot.tcp_pose()
    pos, _ = world.pellet_pose(body)
    rel = T[:3, :3].T @ (np.asarray(pos) - T[:3, 3])
    return float(rel[0]), float(rel[1])


# a slant pellet's inclination as the worker estimates it (2.1 degrees off on average over
# the bench's 17 slant picks, 4.6 at most, mostly under): the turn at the pedestal
# carries the error into the standing pellet
SLANT_CASES = [(incl, err, sign, 1.0, 0.0) for incl in (25.0, 40.0, 55.0)
               for err in (-5.0, 0.0, 3.0) for sign in (1.0, -1.0)]
# and pellets 4 % shorter or longer (sim.size_spread = 0.04): set down on contact
SLANT_CASES += [(incl, -2.0, 1.0, k, 0.0) for incl in (30.0, 50.0) for k in (0.96, 1.04)]
# and gripped 9 mm off its centre towards the raised end (`evaluate.GRIP_SHIFTS`): it
# hangs 9 mm lower in the fingers
SLANT_CASES += [(incl, err, sign, 1.0, 0.009) for incl in (30.0, 45.0) for err in (-3.0, 2.0)
                for sign in (1.0, -1.0)]


def test_a_slant_pellet_is_stood_up_at_its_first_set_down(
    cell: tuple[CellConfig, World, SimKuka]
) -> None:
    """Gripped as it leans (held still by a joint to the world while the fingers close,
    then free), carried to the pedestal, turned by pi/2 minus the estimate and let go:
    it stands on the pedestal every time. (Let go 2 mm over the pedestal instead of set
    down on contact, 2 of the 18 nominal ones hung on a pad and left with the retreat.)"""
    cfg, world, robot = cell
    targets = make_targets(cfg)
    ped = Stations.from_config(cfg).pedestal
    length = cfg.pellet.length
    pedestal = world.sim_bodies()["changeover"]
    fallen, early = [], []
    for incl_deg, err_deg, sign, size, shift in SLANT_CASES:
        incl, yaw = math.radians(incl_deg), 0.3
        rise = yaw if sign > 0 else yaw + math.pi
        body, g = grip_leaning(cfg, world, robot, incl, rise, yaw, size, shift)
        held = HeldPellet(upright=False, inclination=incl + math.radians(err_deg), sign=sign,
                          shift=shift)
        bb = Board({board.HELD.path: held})
        follow(robot, [{"pose": g.pose(z=0.16), "linear": True}, *targets["to_pedestal"](bb)])
        # the move there brings its foot down to just over the pedestal, not into it
        if p.getContactPoints(bodyA=body, bodyB=pedestal, physicsClientId=world.client):
            early.append((incl_deg, err_deg, sign, size, shift))
        assert set_down(robot, targets, bb) is not None  # a guarded line onto the pedestal
        gripper(robot, "open", width=blind_open_width(cfg))
        follow(robot, targets["retreat"](bb))
        world.settle()
        pos, quat = world.pellet_pose(body)
        tilt = 90.0 - math.degrees(inclination(quat))
        on_top = abs(pos[2] - (ped.top_z + length * size / 2)) < 2e-3
        if not (tilt < 10.0 and on_top and math.dist(pos[:2], ped.centre) < SET_DOWN_MAX_OFF):
            fallen.append((incl_deg, err_deg, sign, size, shift, pos.round(4).tolist(),
                           round(tilt, 1)))
    assert fallen == [], fallen
    assert early == [], early


def test_the_blind_grip_comes_down_round_a_pellet_standing_off_along_its_fingers(
    cell: tuple[CellConfig, World, SimKuka]
) -> None:
    """A bench run's sleeping pellet, 4 % slim, stood 8.2 mm off along the tool: with the
    fingers open `release_width` one came down on its top, tipped it 72 degrees against
    the pedestal and closed on it there (32 mm wide), and it jammed at the pipe. Open
    `blind_open_width`, they come down round it, and a close that wide would be refused."""
    cfg, world, robot = cell
    targets = make_targets(cfg)
    ped = Stations.from_config(cfg).pedestal
    d, length = cfg.pellet.diameter * 0.96, cfg.pellet.length * 1.026
    tool = math.radians(cfg.tree.changeover_tool_yaw_deg)
    bb = Board({board.HELD.path: HeldPellet(upright=False, inclination=0.0, sign=1.0)})
    held = []
    for off in (-0.009, -0.006, 0.006, 0.009):  # along the tool direction
        world.reset(pellets=0)
        robot.on_reset()
        x, y = ped.centre[0] + off * math.cos(tool), ped.centre[1] + off * math.sin(tool)
        body = world.add_pellet([x, y, ped.top_z + length / 2], [0.0, 0.0, 0.0, 1.0],
                                length=length, diameter=d)
        world.settle()
        gripper(robot, "open", width=blind_open_width(cfg))
        follow(robot, targets["retreat"](bb))  # from where the set-down let go, on to its top
        stood_up(cfg)(bb)
        follow(robot, targets["regrasp_standing"](bb))
        gripper(robot, "close", force=cfg.robot.gripper_default_force)
        assert robot.gripper is not None and robot.gripper.holding
        assert robot.gripper.width < one_pellet_width(cfg), (off, robot.gripper.width)
        follow(robot, targets["lift"](bb))
        _, quat = world.pellet_pose(body)
        held.append((off, round(90.0 - math.degrees(inclination(quat)), 1),
                     round(1000 * abs(in_hand_offset(world, robot, body)[1]), 2)))
    assert all(tilt < 2.0 and across < 1.0 for _, tilt, across in held), held


def test_a_slant_pellet_let_go_leaning_is_centred_both_ways(
    cell: tuple[CellConfig, World, SimKuka]
) -> None:
    """Stood up with its inclination 8-10 degrees off, a slant pellet is let go leaning and
    rights itself off the TCP along the blind grip's pads; the quarter turn of the last
    joint (the TCP on its axis stays put) and a second close centre it both ways."""
    cfg, world, robot = cell
    targets = make_targets(cfg)
    results = []
    for incl_deg, err_deg, yaw in ((41.0, -8.0, 0.3), (35.0, -10.0, -2.85), (50.0, 10.0, 1.2)):
        incl = math.radians(incl_deg)
        body, g = grip_leaning(cfg, world, robot, incl, yaw, yaw, size=1.04)
        bb = Board({board.HELD.path: HeldPellet(upright=False, sign=1.0,
                                                inclination=incl + math.radians(err_deg))})
        follow(robot, [{"pose": g.pose(z=0.16), "linear": True}, *targets["to_pedestal"](bb)])
        set_down(robot, targets, bb)
        gripper(robot, "open", width=blind_open_width(cfg))
        follow(robot, targets["retreat"](bb))
        stood_up(cfg)(bb)
        assert bb.values[board.CENTRED.path] is True
        follow(robot, targets["regrasp_standing"](bb))
        gripper(robot, "close", force=cfg.robot.gripper_default_force)
        blind = in_hand_offset(world, robot, body)
        # the tree's `centre_upright`: open, the last joint a quarter turn, close
        gripper(robot, "open", width=release_width(cfg))
        before = robot.tcp_pose()[:3, 3]
        follow(robot, [{"joints": quarter_turn_joints(cfg, robot.state()["q"])}])
        drift = float(np.linalg.norm(robot.tcp_pose()[:3, 3] - before))
        gripper(robot, "close", force=cfg.robot.gripper_default_force)
        follow(robot, targets["lift"](bb))
        _, quat = world.pellet_pose(body)
        results.append((incl_deg, err_deg, round(1000 * abs(blind[0]), 2),
                        round(1000 * float(np.hypot(*in_hand_offset(world, robot, body))), 2),
                        round(1000 * drift, 3), round(90.0 - math.degrees(inclination(quat)), 1)))
    # blind: 0.9-1.5 mm off along the pads here (4-6.5 mm in the bench run); centred
    assert all(centred < 0.5 and drift < 0.2 and tilt < 2.0
               for _, _, _, centred, drift, tilt in results), results
