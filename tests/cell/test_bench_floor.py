"""The task's lower bound (cell/bench/floor.py): real kinematics, real Ruckig."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from cell.bench.floor import Floor, gripper_floor_s, run_floor_s
from cell.config import CellConfig
from drivers.motion import JointLimits, plan_joint_move


@pytest.fixture(scope="module")
def floor() -> Iterator[Floor]:
    f = Floor(CellConfig())
    yield f
    f.close()


def test_the_gripper_floor_is_its_travel_over_its_speed() -> None:
    cfg = CellConfig()
    assert gripper_floor_s(cfg) == pytest.approx(
        (0.008 + 0.006) / cfg.robot.gripper_speed, rel=1e-6)  # each finger: 8 mm in, 6 out


def test_a_pellet_floor_is_three_time_optimal_moves_and_the_gripper(floor: Floor) -> None:
    cfg = floor.cfg
    start, grid = [0.05, 0.02, 0.02], [-0.16, -0.31, 0.025]
    s = floor.pellet_s("grid", start, grid)
    assert s is not None
    moves = s - floor.gripper_s
    # more than one move straight from the pick to the place, less than four slow ones
    limits = JointLimits.from_config(cfg.robot)
    q_pick = floor._ik(floor._held_at(start), floor.q_view)
    q_place = floor._ik(floor._held_at(grid), q_pick)
    direct = plan_joint_move(q_pick, q_place, limits).duration
    assert direct < moves < 4 * direct + 2.0
    # a farther end costs more
    far = floor.pellet_s("grid", start, [0.08, -0.31, 0.025])
    near = floor.pellet_s("grid", start, [0.05, -0.10, 0.025])
    assert near is not None and far is not None and near < far
    # the bin lets go from above it: another place pose, another time
    assert floor.pellet_s("bin", start, [0.05, 0.33, 0.01]) != floor.pellet_s(
        "grid", start, [0.05, 0.33, 0.01])


def test_a_run_floor_sums_its_placed_pellets(floor: Floor) -> None:
    initial = [{"id": 0, "position": [0.0, 0.0, 0.02]}, {"id": 1, "position": [0.05, 0.05, 0.02]}]
    final = [{"id": 0, "position": [-0.16, -0.31, 0.025]},
             {"id": 1, "position": [-0.12, -0.31, 0.025]}]
    one = run_floor_s(floor, "grid", initial, final, {0})
    both = run_floor_s(floor, "grid", initial, final, {0, 1})
    assert 0 < one < both
    assert run_floor_s(floor, "grid", initial, final, set()) == 0.0
    # out of reach: no bound for that pellet (it adds nothing)
    away = [{"id": 0, "position": [3.0, 3.0, 0.02]}]
    assert run_floor_s(floor, "grid", initial, away, {0}) == 0.0
