"""SimKuka in a real PyBullet world: tracking, limits, lines, picks, e-stop, rejections."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np
import pybullet as p
import pytest

from cell.bus.messages import MoveStep
from cell.config import CellConfig
from cell.geometry import tool_down
from drivers.bullet.kuka_model import capture_pose
from drivers.bullet.sim_kuka import SimKuka
from drivers.errors import MotionError
from drivers.motion import JointLimits, finite_differences, limit_ratio
from drivers.transforms import matrix_to_pose, pose_to_matrix
from sim.world import World
from tests.drivers.conftest import pick_standing

TOL = 1 + 1e-6


def top_down(x: float, y: float, z: float, yaw: float = 0.0) -> list[float]:
    """TCP pose [x, y, z, qx, qy, qz, qw] pointing straight down, fingers closing along yaw+90."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([-1.0, 1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return matrix_to_pose(T).tolist()


def _go(robot: SimKuka, pose: list[float], linear: bool, speed: float = 1.0) -> None:
    robot.begin_move_pose(pose, linear=linear, speed=speed)
    assert robot.run_until_idle(10.0)


def test_joint_targets_converge_and_respect_limits(robot: SimKuka, cfg: CellConfig) -> None:
    home = np.array(cfg.robot.home)
    limits = JointLimits.from_config(cfg.robot)
    targets = [home + [0.5, 0.3, -0.4, 0.4, 0.6, -0.5, 1.0],
               home + [-0.7, -0.2, 0.5, -0.3, -0.8, 0.4, -1.5], home]
    for target in targets:
        robot.begin_move_joints(list(target), speed=1.0)
        assert robot.state()["mode"] == "moving"
        assert robot.run_until_idle(10.0)
        state = robot.state()
        assert state["mode"] == "idle"
        assert np.max(np.abs(np.array(state["q"]) - target)) < 1e-3
        assert robot.max_tracking_error < 1e-3
        t, q, qd, qdd = robot.last_trajectory
        assert np.allclose(np.diff(t), robot.world.dt)
        assert np.all(np.abs(qd) <= limits.velocity * TOL)
        assert np.all(np.abs(qdd) <= limits.acceleration * TOL)
        v, a, j = finite_differences(q, robot.world.dt)
        assert np.all(np.abs(v) <= limits.velocity * TOL)
        assert np.all(np.abs(a) <= limits.acceleration * TOL)
        assert np.all(np.abs(j) <= limits.jerk * TOL)


def test_linear_move_keeps_measured_tcp_on_line(robot: SimKuka, cfg: CellConfig) -> None:
    _go(robot, matrix_to_pose(capture_pose(cfg)).tolist(), linear=False)
    start = robot.tcp_pose()
    goal = start.copy()
    goal[:3, 3] += [0.15, -0.15, -0.25]
    robot.begin_move_pose(matrix_to_pose(goal).tolist(), linear=True)
    p0, p1 = start[:3, 3], goal[:3, 3]
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    worst = 0.0
    while not robot.step():
        v = robot.tcp_pose()[:3, 3] - p0
        worst = max(worst, float(np.linalg.norm(v - np.dot(v, u) * u)))
    assert worst < 1e-3
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - p1) < 1e-3
    limits = JointLimits.from_config(cfg.robot)
    _, q, _, _ = robot.last_trajectory
    v, a, j = finite_differences(q, robot.world.dt)
    assert np.all(np.abs(v) <= limits.velocity * TOL)
    assert np.all(np.abs(a) <= limits.acceleration * TOL)
    assert np.all(np.abs(j) <= limits.jerk * TOL)


@pytest.mark.parametrize("standing", [True, False], ids=["standing", "sleeping"])
def test_pick_isolated_pellet(robot: SimKuka, world: World, cfg: CellConfig,
                              standing: bool) -> None:
    d, length = cfg.pellet.diameter, cfg.pellet.length
    yaw = 0.4
    if standing:
        body = world.add_pellet([0.02, 0.04, length / 2 + 0.001], [0, 0, 0, 1], d, length)
        grasp_z = 0.02
    else:  # axis along the tool's x, so the fingers close across the diameter
        quat = p.getQuaternionFromEuler([math.pi / 2, 0, yaw + math.pi / 2])
        body = world.add_pellet([0.02, 0.04, d / 2 + 0.001], list(quat), d, length)
        grasp_z = 0.011
    world.step(120)
    pos0, _ = world.pellet_pose(body)
    x, y = float(pos0[0]), float(pos0[1])
    _go(robot, top_down(x, y, 0.12, yaw), linear=False)
    _go(robot, top_down(x, y, grasp_z, yaw), linear=True, speed=0.5)
    robot.begin_gripper("close", 30.0)
    assert robot.run_until_idle(2.0)
    assert robot.state()["gripper"]["holding"]
    assert robot.state()["gripper"]["width"] == pytest.approx(d, abs=1e-3)
    _go(robot, top_down(x, y, grasp_z + 0.1, yaw), linear=True)
    assert world.pellet_pose(body)[0][2] - pos0[2] >= 0.05
    _go(robot, top_down(x + 0.1, y - 0.25, grasp_z + 0.25, yaw + 0.5), linear=True)
    tcp = robot.tcp_pose()
    offset = tcp[:3, :3].T @ (world.pellet_pose(body)[0] - tcp[:3, 3])
    assert np.linalg.norm(offset) < 3e-3  # still centred between the pads
    assert robot.state()["gripper"]["holding"]
    robot.begin_gripper("open")
    assert robot.run_until_idle(2.0)
    world.step(240)
    assert world.pellet_pose(body)[0][2] < 0.03  # released: it fell to the table
    assert not robot.state()["gripper"]["holding"]


def test_close_on_nothing_is_not_holding(robot: SimKuka) -> None:
    robot.begin_gripper("close")
    assert robot.run_until_idle(2.0)
    assert robot.state()["gripper"]["width"] < 1e-3
    assert not robot.state()["gripper"]["holding"]


def test_estop_brakes_and_blocks(robot: SimKuka, cfg: CellConfig) -> None:
    home = np.array(cfg.robot.home)
    robot.begin_move_joints(list(home + [-0.7, 0.2, 0.5, 0.3, -0.8, 0.4, -1.5]), speed=1.0)
    for _ in range(60):  # 0.25 s: near full speed
        robot.step()
    assert np.max(np.abs(robot.state()["qd"])) > 1.0
    t_stop = robot.world.sim_time
    robot.engage_estop("test")
    assert robot.state()["mode"] == "estop"
    while robot.world.sim_time - t_stop < 0.5:
        robot.step()
    assert np.max(np.abs(robot.state()["qd"])) < 1e-2
    assert robot.motion_error is not None and robot.motion_error.code == "estop"
    with pytest.raises(MotionError) as err:
        robot.begin_move_joints(list(home))
    assert err.value.code == "estop"
    limits = JointLimits.from_config(cfg.robot)
    _, q, qd, qdd = robot.last_trajectory  # the move plus its braking
    assert np.all(np.abs(qd) <= limits.velocity * TOL)
    assert np.all(np.abs(qdd) <= limits.acceleration * TOL)
    _, _, jerk = finite_differences(q, robot.world.dt)
    assert np.all(np.abs(jerk) <= limits.jerk * TOL)
    robot.release_estop()
    robot.begin_move_joints(list(home))
    assert robot.run_until_idle(10.0)


@pytest.mark.parametrize(
    ("kind", "target", "code"),
    [
        ("joints", [0, 0, 0, 0, 0, 0, 3.2], "out_of_limits"),
        ("joints", [0, 1.5, 0, -2.09, 0, 1.2, 0], "self_collision"),
        ("joints", [0, math.nan, 0, 0, 0, 0, 0], "invalid"),
        ("joints", "garbage", "invalid"),
        ("pose", top_down(0.7, 0.0, 0.1), "outside_workspace"),
        ("pose", top_down(0.0, 0.0, -0.02), "outside_workspace"),
        ("pose", top_down(0.55, 0.55, 0.05), "unreachable"),
        ("pose", [0.1, 0.0, 0.2, 0, 0, 0, 0], "invalid"),
        ("pose", [0.1, 0.0, 0.2, math.inf, 0, 0, 1], "invalid"),
        ("pose", [0.1, 0.0], "invalid"),
    ],
)
def test_rejections_change_nothing(robot: SimKuka, kind: str, target: object, code: str) -> None:
    before = robot.state()
    with pytest.raises(MotionError) as err:
        if kind == "joints":
            robot.begin_move_joints(target)  # type: ignore[arg-type]
        else:
            robot.begin_move_pose(target, linear=True)  # type: ignore[arg-type]
    assert err.value.code == code
    assert not robot.busy
    robot.step()
    assert np.allclose(robot.state()["q"], before["q"], atol=1e-5)


def test_linear_path_through_unreachable_region_rejected(robot: SimKuka) -> None:
    _go(robot, top_down(0.0, 0.0, 0.2), linear=False)
    with pytest.raises(MotionError) as err:  # passes too close to the base
        robot.begin_move_pose(top_down(-0.40, 0.0, 0.2), linear=True)
    assert err.value.code in ("unreachable", "self_collision", "out_of_limits")
    assert not robot.busy


def _path(*bodies: dict[str, object]) -> list[MoveStep]:
    return [MoveStep.model_validate(b) for b in bodies]


def test_a_blended_approach_and_descent_is_sooner_and_ends_on_its_line(
    robot: SimKuka, cfg: CellConfig
) -> None:
    view = matrix_to_pose(capture_pose(cfg)).tolist()
    above, grasp = top_down(0.05, -0.04, 0.08, 0.7), top_down(0.05, -0.04, 0.012, 0.7)
    _go(robot, view, linear=False)
    t_apart = robot.begin_move_pose(above)
    assert robot.run_until_idle(10.0)
    t_apart += robot.begin_move_pose(grasp, linear=True)
    assert robot.run_until_idle(10.0)
    end_apart = robot.tcp_pose()

    _go(robot, view, linear=False)
    steps = _path({"pose": above}, {"pose": grasp, "linear": True})
    t_blend = robot.begin_move_path(steps)
    assert t_blend < t_apart - 0.05  # no stop above the grasp
    tcp = []
    while not robot.step():
        tcp.append(robot.tcp_pose()[:3, 3].copy())
    np.testing.assert_allclose(robot.tcp_pose()[:3, 3], end_apart[:3, 3], atol=1e-3)
    limits = JointLimits.from_config(cfg.robot)
    _, q, _, _ = robot.last_trajectory
    assert limit_ratio(q, robot.world.dt, limits) <= TOL
    # the last 5 cm are the straight descent: x, y those of the grasp
    low = [p for p in tcp if p[2] < 0.062]
    assert low and max(np.hypot(p[0] - 0.05, p[1] + 0.04) for p in low) < 1e-3
    assert min(p[2] for p in tcp) > 0.012 - 1e-3


def test_a_path_with_an_unreachable_step_changes_nothing(robot: SimKuka) -> None:
    before = robot.state()["q"]
    steps = _path({"pose": top_down(0.0, 0.0, 0.1)}, {"pose": top_down(0.0, 0.0, -0.2)})
    with pytest.raises(MotionError) as err:
        robot.begin_move_path(steps)
    assert err.value.code == "outside_workspace"
    assert not robot.busy and robot.state()["q"] == before


def test_near_home_reaches_a_pose_in_the_same_configuration_from_anywhere(
    robot: SimKuka, cfg: CellConfig
) -> None:
    pose = top_down(0.06, 0.05, cfg.robot.workspace.min[2] + 0.15, 0.5)
    ends = []
    for start in ([*cfg.robot.home], [0.9, 0.6, -1.2, -1.3, 1.0, 1.1, -1.5]):
        robot.begin_move_joints(start)
        assert robot.run_until_idle(10.0)
        robot.begin_move_path(_path({"pose": pose, "near_home": True}))
        assert robot.run_until_idle(10.0)
        ends.append(np.array(robot.state()["q"]))
        assert np.linalg.norm(robot.tcp_pose()[:3, 3] - pose[:3]) < 1e-3
    np.testing.assert_allclose(ends[0], ends[1], atol=2e-2)


def test_a_free_yaw_joint_move_takes_the_quickest_turn(robot: SimKuka, cfg: CellConfig) -> None:
    """The turn nearest the current yaw can need a far configuration (A4 flipped: a 2.5 s
    swing up over the cell) where a turn 30 degrees on needs none: the quickest is taken."""
    _go(robot, tool_down(0.0, 0.0, 0.16, 0.0), linear=False)  # a pellet lifted off the tray
    q0, width = robot.plan_start()
    target = pose_to_matrix(tool_down(0.005, -0.36, 0.115, math.atan2(-0.36, 0.555)))  # a pipe
    spin = math.atan2(*(target[:3, :3].T @ robot.tcp_pose()[:3, :3])[[1, 0], 0])
    c, s = math.cos(spin), math.sin(spin)
    at_current_yaw = target.copy()  # the same pose with no wrist turn
    at_current_yaw[:3, :3] = target[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    def plan(pose: np.ndarray, free_yaw: bool) -> tuple[float, np.ndarray]:
        step = MoveStep(pose=matrix_to_pose(pose).tolist(), free_yaw=free_yaw)
        (t, q, _, _), _ = robot.plan_path([step], q0, width)
        return float(t[-1]), q[-1]

    nearest, _ = plan(at_current_yaw, free_yaw=False)
    quickest, q1 = plan(target, free_yaw=True)
    assert nearest > 2.0, nearest  # the case this test is about: the near turn swings
    assert quickest < 0.5 * nearest, (quickest, nearest)
    assert np.max(np.abs(q1[:6] - q0[:6])) < 1.0, np.round(q1 - q0, 2)
    assert q1[3] * cfg.robot.home[3] > 0  # the elbow bent as at home


def test_a_free_yaw_move_turns_the_tool_no_more_than_it_must(
    robot: SimKuka, cfg: CellConfig
) -> None:
    """Over this pipe, a turn of 30 or 60 degrees is 0.1 s quicker than none: none is taken
    (within TURN_SLACK), for a turn about a held upright pellet's axis costs it grip."""
    from drivers.bullet.sim_kuka import TURN_SLACK, TURN_SLACK_S

    _go(robot, tool_down(0.0, 0.0, 0.16, 0.0), linear=False)
    q0, width = robot.plan_start()
    before = robot.tcp_pose()[:3, :3]
    target = tool_down(0.005, -0.26, 0.115, math.atan2(-0.26, 0.555))
    step = MoveStep(pose=target, free_yaw=True)
    (t, q, _, _), _ = robot.plan_path([step], q0, width)
    after = robot._require().fk(q[-1])[:3, :3]
    turn = math.degrees(math.atan2(*(after.T @ before)[[1, 0], 0]))
    assert abs(turn) < 1.0, turn  # the tool's yaw kept
    quickest = min(
        float(robot.plan_path([MoveStep(pose=matrix_to_pose(T).tolist())], q0, width)[0][0][-1])
        for T in robot._turns(q0, pose_to_matrix(target))[1:3])  # +-30 degrees
    assert quickest < float(t[-1]) <= TURN_SLACK * quickest + TURN_SLACK_S, (quickest, t[-1])


def test_a_held_upright_pellet_does_not_creep_over_when_the_tool_turns(
    robot: SimKuka, cfg: CellConfig
) -> None:
    """Turning the tool 2 rad about a held upright pellet's axis and back: the pellet keeps
    its axis in the fingers (with the world's 80 solver iterations on the grip it crept
    over by 3.4 degrees; the driver gives a closed grip 200)."""
    from scipy.spatial.transform import Rotation

    body = pick_standing(robot, cfg)

    def tilt() -> float:
        axis = Rotation.from_quat(robot.world.pellet_pose(body)[1]).as_matrix()[:, 2]
        return math.degrees(math.acos(min(1.0, abs(float(axis @ robot.tcp_pose()[:3, 2])))))

    before = tilt()
    q = list(robot.state()["q"])
    for turn in (2.0, -2.0):
        q[6] += turn
        robot.begin_move_joints(q)
        assert robot.run_until_idle(10.0)
    assert tilt() - before < 0.5, (before, tilt())


def test_the_force_on_the_tool_is_told_by_the_joint_torques_and_guards_a_motion(
    robot: SimKuka, cfg: CellConfig
) -> None:
    """At rest in free air the estimate is near zero; a guarded descent onto an upright
    pellet stops where the closed fingers meet its top (not at the target below it), held
    still, and the static push is the pellet's reaction, up."""
    L = cfg.pellet.length
    robot.world.add_pellet([0.05, 0.0, L / 2 + 0.0005], [0.0, 0.0, 0.0, 1.0])
    robot.world.settle()
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0)
    _go(robot, tool_down(0.05, 0.0, L + 0.03, 0.0), linear=False)
    free = robot.tcp_wrench()
    assert np.linalg.norm(free[:3]) < 1.0, free
    assert robot.state()["tcp_wrench"] == pytest.approx(free.tolist(), abs=1e-3)
    target = L - 0.012  # 12 mm into the pellet: the fingers' tips meet its top first
    robot.begin_move_path([MoveStep(pose=tool_down(0.05, 0.0, target, 0.0), linear=True,
                                    speed=0.5)], stop_force=10.0)
    assert robot.run_until_idle(10.0)
    assert robot.contact is not None and robot.motion_error is None
    stopped = robot.tcp_pose()[2, 3]
    assert stopped > target + 0.004, stopped
    assert robot.contact["tcp"][2] == pytest.approx(stopped, abs=1e-3)
    assert np.linalg.norm(robot.contact["wrench"][:3]) > 10.0
    push = robot.tcp_wrench()
    assert push[2] > 2.0 and abs(push[2]) > np.linalg.norm(push[:2]), push
    # the next motion is unguarded unless asked: the contact is forgotten
    _go(robot, tool_down(0.05, 0.0, L + 0.05, 0.0), linear=True)
    assert robot.contact is None
    with pytest.raises(MotionError) as exc:
        robot.begin_move_path([MoveStep(pose=tool_down(0.05, 0.0, L, 0.0))], stop_force=500.0)
    assert exc.value.code == "out_of_range"


@pytest.mark.parametrize("target", [(0.005, -0.36, 0.115), (-0.2, -0.31, 0.10), (0.05, 0.33, 0.14)])
def test_a_free_yaw_move_from_two_ik_solves_is_as_quick_as_from_one_for_every_turn(
    robot: SimKuka, target: tuple[float, float, float]
) -> None:
    """A free-yaw move's turns get their goals from two IK solves and A7 turns: each
    reaches its turn, every turn IK reaches has one, and the move is as quick as the one
    chosen the same way from IK's goal of every turn."""
    from drivers.bullet.sim_kuka import TURN_SLACK, TURN_SLACK_S
    from drivers.motion import plan_joint_move
    from drivers.transforms import pose_error

    _go(robot, tool_down(0.0, 0.0, 0.16, 0.0), linear=False)
    q0, width = robot.plan_start()
    x, y, z = target
    pose = tool_down(x, y, z, math.atan2(y, 0.55))
    turns = robot._turns(q0, pose_to_matrix(pose))
    goals = robot._turn_goals(q0, turns, False, [])
    kin = robot._require()
    by_ik: list[np.ndarray] = []
    for T in turns:
        with contextlib.suppress(MotionError):
            by_ik.append(robot._joint_goal(q0, T))
    assert len(goals) >= len(by_ik) > 0
    assert max(pose_error(kin.fk(q), turns[k])[0] for k, q in goals) < 2e-4
    times = [plan_joint_move(q0, q, robot.limits).duration for q in by_ik]
    limit = TURN_SLACK * min(times) + TURN_SLACK_S
    as_before = next(t for t in times if t <= limit)  # the first turn within the slack
    (t, _, _, _), _ = robot.plan_path([MoveStep(pose=pose, free_yaw=True)], q0, width)
    assert float(t[-1]) <= 1.02 * as_before + 0.01, (float(t[-1]), as_before)


def _sweep_and_close(robot: SimKuka, cfg: CellConfig, grasp: Any,
                     start: tuple[float, float]) -> float:
    """The recorded pick: open, down at `start` to push height, sweep to the grasp, down,
    close; the finger opening it holds."""
    from trees.common import grasp_width

    robot.begin_gripper("open", width=grasp_width(cfg))
    assert robot.run_until_idle(3.0)
    robot.begin_move_path([MoveStep(pose=grasp.pose(*start, 0.06)),
                           MoveStep(pose=grasp.pose(*start, 0.012), linear=True),
                           MoveStep(pose=grasp.pose(z=0.012), linear=True, speed=0.3),
                           MoveStep(pose=grasp.pose(), linear=True)])
    assert robot.run_until_idle(15.0)
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0)
    gripper = robot.state()["gripper"]
    assert gripper["holding"]
    return float(gripper["width"])


# seen in a grid run (seed 0): a slant pellet (35 deg) leans on a sleeping one and was
# seen lying; the sleeping one was picked after a sweep from its free end at push height
SUPPORT = ([0.07465, -0.06776, 0.01006], [-0.69381, 0.13648, 0.69388, 0.13611])
LEANING = ([0.05546, -0.0824, 0.01888], [-0.14952, 0.4395, 0.2866, 0.83806])


@pytest.mark.parametrize("leaning", [False, True])
def test_a_pellet_leaning_on_the_grasped_one_holds_the_fingers_wider_than_one(
    robot: SimKuka, world: World, cfg: CellConfig, leaning: bool
) -> None:
    from cell.bus.messages import Grasp
    from trees.common import one_pellet_width

    for pos, quat in (SUPPORT, LEANING) if leaning else (SUPPORT,):
        world.add_pellet(pos, quat, cfg.pellet.diameter, cfg.pellet.length)
    world.settle()
    width = _sweep_and_close(robot, cfg, Grasp.down(0.074513, -0.068145, 0.01, 2.750461),
                             (0.104096, -0.080345))
    assert (width > one_pellet_width(cfg)) is leaning


def _close_again(robot: SimKuka, cfg: CellConfig) -> float:
    """Open to the grasp's width where the fingers are and close again: the opening held."""
    from trees.common import grasp_width

    robot.begin_gripper("open", width=grasp_width(cfg))
    assert robot.run_until_idle(3.0)
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0)
    return float(robot.state()["gripper"]["width"])


def test_closing_again_squares_a_lone_pellet_met_off_its_axis(
    robot: SimKuka, world: World, cfg: CellConfig
) -> None:
    """Why the pick closes twice before it lets go of two (trees/pick.py, `_close_on_one`)."""
    from cell.bus.messages import Grasp
    from trees.common import grasp_width, one_pellet_width

    yaw = 0.3  # the fingers close across the pellet at this yaw; it lies 8 deg off that
    quat = p.getQuaternionFromEuler([math.pi / 2, 0.0, yaw + math.pi])
    world.add_pellet([0.0, 0.0, 0.0101], list(quat), cfg.pellet.diameter, cfg.pellet.length)
    world.settle()
    grasp = Grasp.down(0.0, 0.0, 0.01, yaw + math.radians(8.0))
    robot.begin_gripper("open", width=grasp_width(cfg))
    assert robot.run_until_idle(3.0)
    robot.begin_move_path([MoveStep(pose=grasp.pose(z=0.06)),
                           MoveStep(pose=grasp.pose(), linear=True)])
    assert robot.run_until_idle(15.0)
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0)
    assert robot.state()["gripper"]["width"] > one_pellet_width(cfg)  # as if one were caught
    assert _close_again(robot, cfg) == pytest.approx(cfg.pellet.diameter, abs=5e-4)  # square


def test_closing_again_leaves_a_caught_pellet_caught(
    robot: SimKuka, world: World, cfg: CellConfig
) -> None:
    from cell.bus.messages import Grasp
    from trees.common import one_pellet_width

    for pos, quat in (SUPPORT, LEANING):
        world.add_pellet(pos, quat, cfg.pellet.diameter, cfg.pellet.length)
    world.settle()
    first = _sweep_and_close(robot, cfg, Grasp.down(0.074513, -0.068145, 0.01, 2.750461),
                             (0.104096, -0.080345))
    assert first > one_pellet_width(cfg)
    assert _close_again(robot, cfg) > one_pellet_width(cfg)


def test_a_lone_slant_pellet_can_hold_the_fingers_wider_than_one_lying(
    robot: SimKuka, world: World, cfg: CellConfig
) -> None:
    """Why a slant pick's close may be wider than a lying pellet's (`trees.pick.SLANT_GIVE`)."""
    from cell.bus.messages import Grasp
    from trees.common import one_pellet_width
    from trees.pick import SLANT_GIVE

    # grid seed 2: a slant pellet (42.5 deg, 20.37 mm) on a sleeping one, picked alone
    world.add_pellet([-0.04616, 0.02555, 0.0207], [0.26134, 0.30654, -0.57633, 0.71105],
                     0.020374, 0.040293)
    world.add_pellet([-0.04197, 0.00597, 0.01006], [-0.23964, 0.6653, 0.23173, 0.66802],
                     0.020144, 0.040559)
    world.settle()
    grasp = Grasp.down(-0.046204, 0.025148, 0.020696, -1.3969097)
    width = _sweep_and_close(robot, cfg, grasp, (-0.052023, 0.058277))
    assert one_pellet_width(cfg) < width < one_pellet_width(cfg) + SLANT_GIVE
    robot.begin_move_path([MoveStep(pose=grasp.pose(z=0.16), linear=True)])
    assert robot.run_until_idle(10.0)
    lifted = [i for i, info in enumerate(world.pellets) if world.pellet_pose(info.body)[0][2] > 0.1]
    assert lifted == [0]  # one pellet in the fingers all the same


@pytest.mark.parametrize("rim", ["+y", "-x"])
def test_a_pellet_along_the_rim_is_gripped_by_its_end_faces_and_lifted(
    robot: SimKuka, world: World, cfg: CellConfig, rim: str
) -> None:
    """The planner's end grip (cell/planning/evaluate.py, `_end_grip`), carried out."""
    from cell.planning import Obs, plan_next_pick
    from cell.planning.model import PlanParams
    from trees.common import one_pellet_length
    from trees.pick import push_targets

    d, length = cfg.pellet.diameter, cfg.pellet.length
    # lying along the rim, its side 3 mm from the rim's inner face
    off = cfg.layout.pick_area_size / 2 - d / 2 - 0.003
    x, y, yaw = (-0.03, off, 0.0) if rim == "+y" else (-off, 0.02, math.pi / 2)
    quat = p.getQuaternionFromEuler([math.pi / 2, 0.0, yaw + math.pi / 2])
    body = world.add_pellet([x, y, d / 2 + 0.0005], list(quat), d, length)
    world.settle()
    pos0, _ = world.pellet_pose(body)
    params = PlanParams.from_config(cfg)
    plan, _ = plan_next_pick([Obs("sleeping", (float(pos0[0]), float(pos0[1]), d / 2), yaw)],
                             params)
    assert plan is not None and plan.end_grip, "across its diameter a finger meets the rim"
    robot.begin_gripper("open", width=params.end_span)
    assert robot.run_until_idle(3.0)
    first = plan.path[0] if plan.path else plan.grasp
    moves = [MoveStep(pose=plan.grasp.pose(first.x, first.y, 0.06))]
    moves += [MoveStep(**m) for m in push_targets(plan)]
    robot.begin_move_path(moves)
    assert robot.run_until_idle(15.0)
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0)
    gripper = robot.state()["gripper"]
    assert gripper["holding"]
    assert length - 1e-3 < gripper["width"] <= one_pellet_length(cfg)
    _go(robot, plan.grasp.pose(z=0.12), linear=True)
    assert world.pellet_pose(body)[0][2] - pos0[2] >= 0.08
    assert robot.state()["gripper"]["holding"]


@pytest.mark.parametrize("standing", [True, False], ids=["standing", "lying"])
def test_a_stir_meeting_a_pellet_by_the_rim_stops_on_it_and_pushes_it_inwards(
    robot: SimKuka, world: World, cfg: CellConfig, standing: bool
) -> None:
    """The stir of trees/plan.py comes down on the rim side of the pellet farthest out,
    clipped inside the rim: on the pellet. Pressed down to push height there, one standing
    against the rim went into the table (dense seed 1, replayed: z -9 mm). Guarded
    (trees/pick.py `StirSweep`), the pusher stops on it and sweeps from there."""
    from cell.bus.messages import Pellet
    from trees.pick import STIR_DIP, push_targets
    from trees.plan import nudge_plan

    d, length = cfg.pellet.diameter, cfg.pellet.length
    if standing:  # its side 1 mm from the -x rim
        x, y, yaw, quat = -0.119, 0.011, None, [0.0, 0.0, 0.0, 1.0]
    else:  # lying along the +y rim, 13 deg off it, its side 4 mm from it
        x, y, yaw = -0.046, 0.116, 0.23
        quat = list(p.getQuaternionFromEuler([math.pi / 2, 0.0, yaw + math.pi / 2]))
    body = world.add_pellet([x, y, (length if standing else d) / 2 + 0.0005], quat, d, length)
    world.settle()
    pos0, _ = world.pellet_pose(body)
    seen = Pellet(state="standing" if standing else "sleeping", pixel=[0.0, 0.0],
                  position=[float(pos0[0]), float(pos0[1]), float(pos0[2])], yaw=yaw)
    plan = nudge_plan(cfg, [seen], 1)
    hover, descent, _ = push_targets(plan)
    robot.begin_gripper("open", width=0.008)
    assert robot.run_until_idle(3.0)
    _go(robot, hover["pose"], linear=False)
    robot.begin_move_path([MoveStep(pose=descent["pose"], linear=True, speed=descent["speed"])],
                          stop_force=descent["stop_force"])
    assert robot.run_until_idle(10.0)
    assert robot.contact is not None, "the pusher comes down on the pellet"
    z = max(plan.push_z, float(robot.contact["tcp"][2]) - STIR_DIP)
    _go(robot, plan.grasp.pose(z=z), linear=True, speed=0.5)
    _go(robot, plan.grasp.pose(z=0.1), linear=True)
    world.settle()
    pos1, _ = world.pellet_pose(body)
    assert pos1[2] == pytest.approx(d / 2, abs=0.002), "lying on the tray floor, not in it"
    half = cfg.layout.pick_area_size / 2
    assert half - max(abs(pos1[0]), abs(pos1[1])) > half - max(abs(pos0[0]), abs(pos0[1])) + 0.005


# dense seed 3 (a bin run), at a standing pellet's pick: (state, position, quat, diameter,
# length) of the pellets within 9 cm of it, the target first; the look saw it 1.3 mm off.
# Less the sleeping pellet that lay between it and the rim (at 0.00414, -0.11084): its 4b
# path would push that one into the rim (cell/planning/evaluate.py, `pushed_into_rim`)
CROWD_4B = [
    ("standing", (0.00224, -0.07978, 0.02028), (5e-05, 0.0, 0.2898, 0.95709), 0.01977, 0.04057),
    ("standing", (-0.05682, -0.08432, 0.01977), (3e-05, -0.00014, -0.60826, 0.79374), 0.02018,
     0.03955),
    ("sleeping", (0.06699, -0.11527, 0.00996), (-0.02976, 0.70648, 0.03165, 0.7064), 0.01994,
     0.04041),
    ("standing", (0.02649, -0.06199, 0.02037), (0.0, 0.0, 0.72482, 0.68893), 0.02009, 0.04075),
    ("sleeping", (0.03666, -0.04154, 0.00981), (0.37896, 0.59699, 0.41149, 0.57504), 0.01964,
     0.03979),
    ("sleeping", (0.04349, -0.07317, 0.01018), (0.03683, 0.70615, 0.63619, 0.30866), 0.02037,
     0.04033),
    ("standing", (-0.04514, -0.10072, 0.02001), (0.00011, 0.00013, 0.39466, 0.91883), 0.02014,
     0.04004),
    ("standing", (-0.02801, -0.08754, 0.02002), (2e-05, -5e-05, 0.9915, 0.13007), 0.01998,
     0.04006),
    ("sleeping", (-0.0682, -0.06076, 0.00993), (-0.45182, -0.54393, 0.30331, 0.63875), 0.01988,
     0.03976),
]
CROWD_4B_SEEN = (0.002467, -0.080976)


def _recorded_pick(robot: SimKuka, world: World, cfg: CellConfig,
                   scene: list[tuple[Any, ...]], seen: tuple[float, float]) -> Any:
    """A recorded pick replayed: the pellets where they lay, the first one's pick planned
    from where the look saw it (the others where they are), moved as trees/pick.py moves
    (blended down to the sweep, then a stop at every point) and closed; its plan."""
    from cell.planning import Obs, plan_next_pick
    from cell.planning.model import PlanParams
    from cell.vision.evaluate import true_yaw
    from trees.common import grasp_width
    from trees.pick import approach_targets, push_targets

    for _, pos, quat, d, length in scene:
        world.add_pellet(pos, quat, d, length)
    world.settle()
    obs = [Obs(state, (*(seen if i == 0 else pos[:2]), pos[2]),
               None if state == "standing" else true_yaw(quat))
           for i, (state, pos, quat, _, _) in enumerate(scene)]
    plan, _ = plan_next_pick(obs, PlanParams.from_config(cfg), exclude=range(1, len(obs)))
    assert plan is not None and plan.index == 0
    robot.begin_gripper("open", width=grasp_width(cfg))
    assert robot.run_until_idle(3.0)
    sweep = push_targets(plan)
    for group in ([*approach_targets(plan), sweep[0]], *([m] for m in sweep[1:])):
        robot.begin_move_path([MoveStep(**m) for m in group])
        assert robot.run_until_idle(15.0)
    robot.begin_gripper("close")
    assert robot.run_until_idle(3.0)
    return plan


def test_a_standing_pellet_hemmed_in_is_picked_after_the_sweep_round_it(
    robot: SimKuka, world: World, cfg: CellConfig
) -> None:
    """Case 4b comes down beside the pellet `end_gap` farther out than its section
    (cell/planning/evaluate.py, `_clear_descent`): at the section's place the near finger
    came down on the standing pellet's rim, 1.3 mm off where the look saw it, and toppled
    it; the fingers closed on nothing."""
    from trees.common import one_pellet_width

    plan = _recorded_pick(robot, world, cfg, CROWD_4B, CROWD_4B_SEEN)
    assert plan.case == "4b"
    gripper = robot.state()["gripper"]
    assert gripper["holding"] and gripper["width"] <= one_pellet_width(cfg)
    _go(robot, plan.grasp.pose(z=0.12), linear=True)
    assert world.pellet_pose(world.pellets[0].body)[0][2] > 0.08, "in the fingers"


# dense seed 2 (a bin run), at a standing pellet's pick (case 3a, one hurdle): the pellets
# within 9 cm of it, the target first; the look saw it 0.3 mm off
CROWD_3A = [
    ("standing", (-0.03570, 0.07690, 0.02007), (-0.00001, 0.00001, 0.38911, 0.92119), 0.01974,
     0.04017),
    ("standing", (0.01168, 0.11705, 0.02001), (0.00002, -0.00006, 0.03270, 0.99947), 0.01987,
     0.04004),
    ("sleeping", (-0.05297, 0.11315, 0.00981), (-0.14432, 0.69222, 0.02445, 0.70668), 0.01963,
     0.04032),
    ("sleeping", (-0.01017, 0.10484, 0.00991), (0.57232, -0.41528, -0.56787, -0.42133), 0.01984,
     0.04068),
    ("sleeping", (-0.03973, 0.09618, 0.00981), (-0.11599, 0.69753, 0.05293, 0.70512), 0.01964,
     0.03982),
    ("sleeping", (0.03735, 0.10853, 0.00987), (-0.11599, 0.69753, 0.28850, 0.64558), 0.01977,
     0.04010),
    ("sleeping", (-0.09886, 0.10334, 0.00986), (-0.01923, 0.70685, 0.01805, 0.70688), 0.01975,
     0.03993),
]
CROWD_3A_SEEN = (-0.035926, 0.077006)


def test_after_a_sweep_the_fingers_back_off_the_hurdle_before_they_close(
    robot: SimKuka, world: World, cfg: CellConfig
) -> None:
    """The sweep goes on `SWEEP_OVERSHOOT` past the grasp and back (trees/pick.py): ended
    against the fingers' leading edge, the hurdle it pushed was dragged in by the closing
    finger and held the fingers wider than one pellet (22.9 mm), twice."""
    from trees.common import one_pellet_width

    plan = _recorded_pick(robot, world, cfg, CROWD_3A, CROWD_3A_SEEN)
    assert plan.case == "3a" and plan.hurdles
    gripper = robot.state()["gripper"]
    assert gripper["holding"] and gripper["width"] <= one_pellet_width(cfg)
