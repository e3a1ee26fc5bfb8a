"""The guarded insertion against the real sim driver: a PyBullet world served on loopback.

Each test builds one world with the arm holding a pellet the way an insertion can go
wrong (off-centre in the fingers: its foot lands on the pipe's rim; or too wide for the
bore), serves it with the real driver peer (`drivers.bullet.peer.SimPeer`) on a thread,
and ticks the real `guarded_insertion` subtree at a pipe of the layout. What happened
is read from the simulator's bodies afterwards.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pybullet as p
import pytest
from py_trees.common import Status
from scipy.spatial.transform import Rotation

from cell.bus import keys
from cell.bus.client import wait_alive
from cell.config import CellConfig
from cell.stations import hole_plate
from drivers.bullet.peer import SimPeer
from tests.drivers.conftest import pick_standing
from tests.trees.conftest import Bus, bb_get, last_error, make_tree, tick_until_done
from trees import board
from trees.bus_action import Context
from trees.common import STANDING_GRIP_DOWN, release_width
from trees.motion import Gripper
from trees.placement.hole import HOLE
from trees.placement.insert import (
    AIMS,
    ATTEMPTS,
    CONTACTS,
    INSERT_DEPTH,
    RESTART_AT,
    contact_point,
    grip_to_foot,
    guarded_insertion,
    next_offset,
    provenance,
    search_aim,
    spiral_point,
    start_aim,
)


@pytest.fixture()
def cfg(cfg: CellConfig) -> CellConfig:
    """No pellets of a scene (the test adds its own); the idle clock stands still."""
    data = cfg.model_dump()
    data["sim"].update(pellets=0, idle_clock="frozen", state_path=None)
    return CellConfig.model_validate(data)


class Served:
    """The sim driver peer of one test world, its serving thread started and stopped."""

    def __init__(self, bus: Bus, cfg: CellConfig) -> None:
        self.peer = SimPeer(cfg, bus.driver)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.peer.run, args=(self.stop,), daemon=True)

    def start(self, bus: Bus, cfg: CellConfig) -> None:
        self.thread.start()
        assert wait_alive(bus.control, keys.alive(cfg.cell.id, "driver"), timeout=10.0)

    def halt(self) -> None:
        """Stop serving: the world is the test's to read (and step) again."""
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(timeout=10.0)
            assert not self.thread.is_alive(), "the driver's thread did not stop"

    def close(self) -> None:
        self.halt()
        self.peer.close()


@pytest.fixture()
def served(bus: Bus, cfg: CellConfig) -> Iterator[Served]:
    s = Served(bus, cfg)
    yield s
    s.close()


def hold_upright(s: Served, cfg: CellConfig, off_x: float = 0.0,
                 diameter: float | None = None) -> int:
    """Pick a pellet standing on the tray and hold it upright over the cell, `off_x` (m)
    off the fingers' centre along the pads (the TCP's x axis); returns its body."""
    world, robot = s.peer.world, s.peer.robot
    body = pick_standing(robot, cfg, width=0.034, diameter=diameter)
    if off_x:  # slide it along the pads, as a grasp off the pellet's centre leaves it
        pos, quat = world.pellet_pose(body)
        shifted = pos + robot.tcp_pose()[:3, 0] * off_x
        p.resetBasePositionAndOrientation(body, shifted.tolist(), quat.tolist(),
                                          physicsClientId=world.client)
        for _ in range(60):
            robot.step()
        assert robot.gripper.holding
    return body


def pipe(cfg: CellConfig) -> list[float]:
    return list(hole_plate(cfg).openings[0])


def insertion(ctx: Context, cfg: CellConfig, jams: list[int]) -> Any:
    """The subtree under test, then letting go as the hole placement does."""
    import py_trees

    from trees.common import Compute

    def on_jam(bb: Any) -> None:
        jams.append(1)

    def aim(bb: Any) -> str | None:
        HOLE.write(bb, pipe(cfg))
        return None

    root = py_trees.composites.Sequence("Test", memory=True, children=[
        Compute("Aim", aim, writes=(HOLE,)),
        guarded_insertion(cfg, HOLE.read, on_jam, reads=(HOLE,)),
        Gripper("Release", "open", expect_holding=False, width=release_width(cfg)),
    ])
    return make_tree(root, ctx)


def settled_in_pipe(s: Served, cfg: CellConfig, body: int, hole: list[float]) -> bool:
    """The pellet rests upright on the pipe's bottom (the bench's test of a seat)."""
    for _ in range(480):
        s.peer.world.step()
    pos, quat = s.peer.world.pellet_pose(body)
    axis = Rotation.from_quat(quat).as_matrix()[:, 2]
    plate = hole_plate(cfg)
    tilt = math.degrees(math.acos(min(1.0, abs(float(axis[2])))))
    return (math.hypot(pos[0] - hole[0], pos[1] - hole[1]) < plate.inner_diameter / 2
            and abs(pos[2] - (plate.thickness + cfg.pellet.length / 2)) < 0.004 and tilt < 5.0)


def test_a_pellet_in_hand_goes_straight_in_untouched(
    bus: Bus, cfg: CellConfig, served: Served, ctx: Context, events: list[dict[str, Any]]
) -> None:
    body = hold_upright(served, cfg)
    served.start(bus, cfg)
    jams: list[int] = []
    tree = insertion(ctx, cfg, jams)
    assert tick_until_done(tree, timeout=60.0) == Status.SUCCESS
    assert not [e for e in events if e["kind"] in ("insert.contact", "error")]
    served.halt()
    assert settled_in_pipe(served, cfg, body, pipe(cfg))


def test_a_pellet_landing_on_the_rim_is_recentred_and_goes_in(
    bus: Bus, cfg: CellConfig, served: Served, ctx: Context, events: list[dict[str, Any]]
) -> None:
    """Held 4 mm off the fingers' centre, the pellet's foot lands on the rim (the bore is
    1 mm wider a side): without the guard it turns 17 degrees in the fingers and lies
    over the rim when let go. The guard stops it there, the wrench says which way the
    pipe is, and it goes in at the next descents."""
    body = hold_upright(served, cfg, off_x=0.004)
    served.start(bus, cfg)
    jams: list[int] = []
    tree = insertion(ctx, cfg, jams)
    assert tick_until_done(tree, timeout=90.0) == Status.SUCCESS
    contacts = [e for e in events if e["kind"] == "insert.contact"]
    assert 1 <= len(contacts) < ATTEMPTS and not jams, contacts
    # it stopped with the foot on the rim, before the pellet turned in the fingers
    assert abs(contacts[0]["foot_over_rim"]) < 0.002
    assert not [e for e in events if e["kind"] == "error"]
    # the aim that went in is where the next insertion starts
    (aim,) = bb_get(AIMS.path)["picked"]  # of a pellet picked upright (not changed over)
    assert aim == pytest.approx(contacts[-1]["next_offset"], abs=1e-5) and math.hypot(*aim) > 0.001
    served.halt()
    assert settled_in_pipe(served, cfg, body, pipe(cfg))


def test_a_pellet_that_cannot_go_in_is_taken_out_still_held(
    bus: Bus, cfg: CellConfig, served: Served, ctx: Context, events: list[dict[str, Any]]
) -> None:
    """Too wide for the bore (23 mm in 22): every descent meets the rim; after ATTEMPTS
    the pellet is lifted out in the fingers, the insertion fails `jammed` (an error
    event) and nothing is let go."""
    body = hold_upright(served, cfg, diameter=hole_plate(cfg).inner_diameter + 0.001)
    served.start(bus, cfg)
    jams: list[int] = []
    tree = insertion(ctx, cfg, jams)
    assert tick_until_done(tree, timeout=120.0) == Status.FAILURE
    assert last_error("code") == "jammed" and jams == [1]
    assert len(bb_get(CONTACTS.path)) == ATTEMPTS
    assert bb_get(AIMS.path) is None  # no aim went in
    errors = [e for e in events if e["kind"] == "error"]
    assert [(e["stage"], e["code"]) for e in errors] == [("InsertJammed", "jammed")]
    assert len([e for e in events if e["kind"] == "insert.contact"]) == ATTEMPTS
    served.halt()
    robot, world = served.peer.robot, served.peer.world
    assert robot.gripper is not None and robot.gripper.holding  # never let go
    pos, _ = world.pellet_pose(body)
    top = pipe(cfg)[2]
    assert pos[2] - cfg.pellet.length / 2 > top + 0.05  # its foot well clear of the pipe
    assert robot.tcp_pose()[2, 3] > 0.15


def test_the_contact_point_is_read_from_the_push_and_its_moment() -> None:
    lever = 0.027
    # a push of 10 N up at 8 mm +x of the axis, `lever` below the TCP, and 1 N along +x
    r, f = np.array([0.008, 0.0, -lever]), np.array([1.0, 0.0, 10.0])
    wrench = [*f, *np.cross(r, f)]
    point = contact_point(wrench, lever)
    assert point is not None and point == pytest.approx((0.008, 0.0), abs=1e-9)
    # the next aim steps away from it: towards -x
    aim = next_offset([0.0, 0.0], wrench, lever, 1)
    assert aim[0] < 0 and abs(aim[1]) < 1e-9
    # no push up, a push sideways (the pellet's side on the rim's edge): that way
    side = next_offset([0.0, 0.0], [-3.0, 0.0, 0.5, 0.0, 0.0, 0.0], lever, 1)
    assert side[0] < 0 and abs(side[1]) < 1e-9
    # a pull, or no push: a spiral step instead, never twice the same way
    assert contact_point([0, 0, -5.0, 0, 0, 0], lever) is None
    a, b = next_offset([0, 0], None, lever, 1), next_offset([0, 0], None, lever, 2)
    assert math.hypot(*a) == pytest.approx(math.hypot(*b)) and a != b


def test_the_insertion_depth_leaves_the_foot_inside_the_pipe(cfg: CellConfig) -> None:
    assert 0 < INSERT_DEPTH < hole_plate(cfg).pipe_height
    assert grip_to_foot(cfg) == pytest.approx(cfg.pellet.length - STANDING_GRIP_DOWN)


def test_an_insertion_starts_from_the_mean_of_the_aims_that_went_in() -> None:
    assert start_aim([]) == [0.0, 0.0]
    assert start_aim([[-0.0015, 0.0], [-0.0005, -0.001]]) == pytest.approx([-0.001, -0.0005])




def test_a_search_begun_at_the_kept_aims_begins_again_at_the_opening() -> None:
    lever = 0.027
    weak = [0.1, 0.0, 0.5, 0.0, 0.0, 0.0]  # no guide in it: the spiral
    kept = [-0.0017, -0.0041]  # a mean of aims one pellet held 3 mm off pulled wrong
    offsets = [kept]
    for _ in range(1, RESTART_AT):
        offsets.append(search_aim(offsets, weak, lever))
        # round the kept aim, until RESTART_AT contacts
        assert math.dist(offsets[-1], kept) < 0.0025
    assert search_aim(offsets, weak, lever) == [0.0, 0.0]
    offsets.append([0.0, 0.0])
    assert math.hypot(*search_aim(offsets, weak, lever)) < 0.0012  # round the opening now
    # a search begun at the opening itself spirals round it all the way
    at_opening = [[0.0, 0.0]]
    for _ in range(ATTEMPTS - 1):
        at_opening.append(search_aim(at_opening, weak, lever))
    assert all(math.hypot(*o) <= 0.0008 * math.sqrt(ATTEMPTS) + 1e-9 for o in at_opening)
    assert [0.0, 0.0] not in at_opening[1:]
    # a guiding push re-centres from the last aim, as before
    push = [0.0, 3.0, 6.0, 0.0, 0.0, 0.0]
    assert search_aim([kept, kept], push, lever) == next_offset(kept, push, lever, 2)

class _Board(dict[str, Any]):
    """A blackboard as `Key.get` reads it (KeyError while a key is not set)."""

    def get(self, key: str, default: Any = None) -> Any:  # type: ignore[override]
        return self[key]


def test_each_way_a_pellet_came_to_the_pipe_starts_from_its_own_aims() -> None:
    # picked upright; stood up and gripped blind; stood up and centred both ways (its pads
    # a quarter turn round, creeping another way): three kinds of aims
    assert provenance(_Board()) == "picked"  # type: ignore[arg-type]
    assert provenance(_Board({board.CHANGED_OVER.path: False,
                              board.CENTRED.path: True})) == "picked"  # type: ignore[arg-type]
    assert provenance(_Board({board.CHANGED_OVER.path: True})) == "changed_over"  # type: ignore[arg-type]
    assert provenance(_Board({board.CHANGED_OVER.path: True,
                              board.CENTRED.path: False})) == "changed_over"  # type: ignore[arg-type]
    assert provenance(_Board({board.CHANGED_OVER.path: True,
                              board.CENTRED.path: True})) == "centred"  # type: ignore[arg-type]

def test_the_spiral_round_the_first_aim_spreads_out_and_never_repeats() -> None:
    points = [spiral_point([0.001, 0.0], k) for k in range(1, ATTEMPTS)]
    radii = [math.hypot(x - 0.001, y) for x, y in points]
    assert radii == sorted(radii) and radii[-1] < 0.003
    assert min(math.dist(a, b) for i, a in enumerate(points) for b in points[i + 1:]) > 0.0005
