"""The world: seeded scenes, states and clusters, station layout, truth locations."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pybullet as p

from cell.config import CellConfig
from sim.world import RobotHandle, World


def poses(world: World) -> np.ndarray:
    """Positions and quaternions of every pellet, one row each."""
    return np.array([np.concatenate(world.pellet_pose(i.body)) for i in world.pellets])


def test_same_seed_same_scene_in_two_worlds(cfg: CellConfig) -> None:
    with World(cfg) as a, World(cfg) as b:
        a.reset(seed=7)
        b.reset(seed=7)
        assert len(a.pellets) == cfg.sim.pellets
        assert np.abs(poses(a) - poses(b)).max() < 1e-6


def test_reset_twice_same_scene_and_seeds_differ(cfg: CellConfig) -> None:
    with World(cfg) as w:
        w.reset(seed=5)
        first = poses(w)
        w.reset(seed=6)
        other = poses(w)
        w.reset(seed=5)
        assert np.abs(poses(w) - first).max() < 1e-6
        assert np.abs(other[:, :3] - first[:, :3]).max() > 0.01
        assert w.sim_time > 0


def test_states_and_clusters_over_seeds(cfg: CellConfig) -> None:
    states: Counter[str] = Counter()
    clustered = 0
    with World(cfg) as w:
        for seed in range(20):
            w.reset(seed=seed)
            truth = w.truth_pellets()
            assert [t["id"] for t in truth] == list(range(len(w.pellets)))
            assert all(t["location"] == "pick_area" for t in truth)
            assert max(t["position"][2] for t in truth) < 0.035  # a single layer
            states.update(t["state"] for t in truth)
            groups = w.truth_clusters()
            clustered += sum(len(g) for g in groups)
            for g in groups:
                assert all(set(truth[i]["touching"]) & set(g) for i in g)
    assert states["standing"] >= 10 and states["sleeping"] >= 10 and states["slant"] >= 5
    assert clustered >= 0.2 * 20 * cfg.sim.pellets


def test_robot_loaded_before_pellets(cfg: CellConfig) -> None:
    seen: list[int] = []

    def loader(client: int) -> RobotHandle:
        seen.append(p.getNumBodies(physicsClientId=client))
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05] * 3, physicsClientId=client)
        body = p.createMultiBody(0, col, basePosition=[-0.55, 0, 0.05], physicsClientId=client)
        return RobotHandle(body, ())

    with World(cfg, robot_loader=loader) as w:
        w.reset(seed=1, pellets=3)
        assert w.robot is not None
        assert seen and seen[0] < min(i.body for i in w.pellets)


def test_layout_stations_reachable_and_apart(cfg: CellConfig, empty_world: World) -> None:
    lay = empty_world.layout()
    base = np.array(lay["robot_base"][:2])
    half_tray = lay["pick_area"]["size"][0] / 2 + lay["pick_area"]["rim_thickness"]
    boxes = {
        "changeover": (lay["changeover"]["center"], lay["changeover"]["size"]),
        "bin": (lay["bin"]["center"], [lay["bin"]["inner_size"][0] + 2 * lay["bin"]["wall"]] * 2),
        "grid": (lay["grid"]["center"], lay["grid"]["size"]),
        "holes": (lay["holes"]["center"], lay["holes"]["size"]),
        "checkerboard": (lay["checkerboard"]["center"], lay["checkerboard"]["size"]),
    }
    for name, (c, size) in boxes.items():
        assert np.linalg.norm(np.array(c[:2]) - base) <= 0.72, name
        gap = max(abs(c[0]) - size[0] / 2, abs(c[1]) - size[1] / 2) - half_tray
        assert gap >= 0.05, name
    names = list(boxes)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            (ca, sa), (cb, sb) = boxes[a], boxes[b]
            apart = (abs(ca[0] - cb[0]) >= (sa[0] + sb[0]) / 2 or
                     abs(ca[1] - cb[1]) >= (sa[1] + sb[1]) / 2)
            assert apart, (a, b)
    assert len(lay["grid"]["slots"]) == cfg.placement.grid.rows * cfg.placement.grid.cols
    assert lay["grid"]["slot_size"] > cfg.pellet.diameter * (1 + cfg.sim.size_spread)
    holes = lay["holes"]
    assert len(holes["holes"]) == cfg.layout.hole_count
    assert math.isclose(holes["inner_diameter"], cfg.pellet.diameter + cfg.layout.hole_clearance)
    board = lay["checkerboard"]
    T = np.array(board["T_world_board"])
    corners = np.array(board["corners"])
    assert corners.shape == (8 * 6, 3) and board["pattern_size"] == [8, 6]
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert np.allclose(corners[0], T[:3, 3])
    assert np.allclose(corners[1] - corners[0], T[:3, 0] * board["square_size"])
    wanted = {"table", "floor", "tray", "bin", "grid", "checkerboard", "hole_plate"}
    assert set(empty_world.sim_bodies()) >= wanted


def test_truth_locations_by_hand(cfg: CellConfig, empty_world: World) -> None:
    w, lay, length = empty_world, empty_world.layout(), cfg.pellet.length
    side = [0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)]
    b = lay["bin"]["center"]
    w.add_pellet([b[0], b[1], 0.06], side)
    pipe = lay["holes"]["holes"][2]
    w.add_pellet([pipe[0], pipe[1], pipe[2] + length / 2 + 0.02], [0, 0, 0, 1])
    w.add_pellet([0.0, 0.0, lay["floor_z"] + 0.05], side)  # under the table
    slot = lay["grid"]["slots"][4]
    w.add_pellet([slot[0], slot[1], slot[2] + length / 2 + 0.002], [0, 0, 0, 1])
    ch = lay["changeover"]["center"]
    w.add_pellet([ch[0], ch[1], ch[2] + cfg.pellet.diameter / 2 + 0.002], side)
    w.add_pellet([0.55, 0.45, cfg.pellet.diameter / 2 + 0.002], side)
    w.settle()
    truth = w.truth_pellets()
    got = [(t["location"], t.get("slot")) for t in truth]
    assert got == [("bin", None), ("hole", 2), ("floor", None), ("grid", 4),
                   ("changeover", None), ("table", None)]
    assert truth[1]["state"] == "standing" and truth[3]["state"] == "standing"


def test_pellet_dropped_into_pipe_goes_inside(cfg: CellConfig, empty_world: World) -> None:
    lay = empty_world.layout()
    holes = lay["holes"]
    pipe = holes["holes"][0]
    d = cfg.pellet.diameter * (1 + cfg.sim.size_spread)  # the widest pellet still fits
    body = empty_world.add_pellet([pipe[0] + 0.0003, pipe[1], pipe[2] + 0.05], [0, 0, 0, 1],
                                  d, cfg.pellet.length)
    empty_world.settle(max_time=2.0)
    pos, _ = empty_world.pellet_pose(body)
    assert math.hypot(pos[0] - pipe[0], pos[1] - pipe[1]) < holes["inner_diameter"] / 2
    assert abs(pos[2] - (holes["bottom_z"] + cfg.pellet.length / 2)) < 0.002  # on the bottom
    assert empty_world.truth_pellets()[0]["location"] == "hole"


def test_gripper_location(cfg: CellConfig) -> None:
    r = cfg.pellet.diameter / 2

    def loader(client: int) -> RobotHandle:
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.005, 0.01, 0.01],
                                     physicsClientId=client)
        body = p.createMultiBody(
            0, -1, basePosition=[0.5, 0.4, 0.2], linkMasses=[0, 0],
            linkCollisionShapeIndices=[box, box], linkVisualShapeIndices=[-1, -1],
            linkPositions=[[-(r + 0.0055), 0, 0], [r + 0.0055, 0, 0]],
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_FIXED] * 2, linkJointAxis=[[0, 0, 1]] * 2,
            physicsClientId=client)
        return RobotHandle(body, (0, 1))

    with World(cfg, robot_loader=loader) as w:
        w.reset(seed=0, pellets=1)
        w.add_pellet([0.5, 0.4, 0.2], [0, 0, 0, 1])
        truth = w.truth_pellets()
        assert truth[0]["location"] == "pick_area"
        assert truth[1]["location"] == "gripper"
