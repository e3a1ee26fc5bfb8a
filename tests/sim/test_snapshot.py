"""The world snapshot: a restarted sim comes back to the world as it was, held pellet and all."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cell.bus.messages import MoveStep
from cell.config import CellConfig
from cell.geometry import tool_down
from drivers.bullet.kuka_model import load_kuka
from drivers.bullet.sim_kuka import SimKuka
from sim import snapshot
from sim.world import World


def robot_world(cfg: CellConfig) -> tuple[World, SimKuka]:
    world = World(cfg, functools.partial(load_kuka, cfg=cfg))
    return world, SimKuka(world, cfg)


def save_world(world: World, robot: SimKuka, path: Path) -> None:
    snapshot.save(path, snapshot.WorldSnapshot.model_validate({
        "seed": world.seed, "sim_time": world.sim_time, "frame_id": 7,
        "pellets": world.snapshot_pellets(), "robot": robot.snapshot()}))


def test_the_world_comes_back_as_it_was_with_the_pellet_still_held(
    cfg: CellConfig, tmp_path: Path
) -> None:
    path = tmp_path / "world.json"
    world, robot = robot_world(cfg)
    world.reset(seed=3, pellets=5)
    robot.on_reset()
    # grip a standing pellet at its top and lift it
    top = max(world.truth_pellets(), key=lambda t: t["inclination"])
    assert top["state"] == "standing"
    x, y, z = top["position"]
    for pose, linear in ((tool_down(x, y, 0.12, 0.0), False), (tool_down(x, y, z + 0.007, 0.0),
                                                              True)):
        robot.begin_move_path([MoveStep(pose=pose, linear=linear)])
        assert robot.run_until_idle(10.0) and not robot.fault
    robot.begin_gripper("close", 20.0)
    assert robot.run_until_idle(3.0) and robot.gripper is not None and robot.gripper.holding
    robot.begin_move_path([MoveStep(pose=tool_down(x, y, 0.2, 0.0), linear=True)])
    assert robot.run_until_idle(10.0)
    save_world(world, robot, path)
    before = world.truth_pellets()
    q_before = robot.state()["q"]
    world.close()

    back, robot2 = robot_world(cfg)
    snap = snapshot.load(path)
    back.restore(snap.seed, snap.sim_time, [p.model_dump() for p in snap.pellets])
    robot2.restore(snap.robot.model_dump())
    assert back.sim_time == pytest.approx(snap.sim_time)
    for _ in range(240):  # a second of the driver's loop: held stays held, lying stays put
        robot2.step()
    after = back.truth_pellets()
    assert [t["location"] for t in after] == [t["location"] for t in before]
    assert [t["location"] for t in after].count("gripper") == 1
    for t0, t1 in zip(before, after, strict=True):
        assert np.allclose(t0["position"], t1["position"], atol=2e-3), (t0, t1)
    assert np.allclose(robot2.state()["q"], q_before, atol=1e-3)
    assert robot2.gripper is not None and robot2.gripper.holding
    back.close()


@pytest.mark.parametrize(("text", "where"), [
    ("{", "not a readable world snapshot"),
    ('{"seed": 1, "sim_time": NaN, "pellets": [], "robot": {}}', "not a readable"),
    ('{"seed": 1, "sim_time": 1.0, "pellets": [], "robot": {"q": [0, 0, 0], "gripper": {}}}',
     "robot.q"),
    ('{"seed": "1", "sim_time": 1.0, "pellets": [], "robot": {}}', "seed"),
])
def test_a_bad_snapshot_is_an_error_naming_the_file(tmp_path: Path, text: str, where: str) -> None:
    path = tmp_path / "world.json"
    path.write_text(text)
    with pytest.raises(snapshot.SnapshotError, match=where) as err:
        snapshot.load(path)
    assert str(path) in str(err.value)


def test_a_snapshot_is_replaced_whole(tmp_path: Path) -> None:
    path = tmp_path / "world.json"
    snap = snapshot.WorldSnapshot.model_validate({
        "seed": 1, "sim_time": 2.0, "pellets": [],
        "robot": {"q": [0.0] * 7, "gripper": {"fingers": [0.01, 0.01], "command": "open",
                                               "force": 20.0, "open_width": 0.085}}})
    snapshot.save(path, snap)
    snapshot.save(path, snap.model_copy(update={"sim_time": 3.0}))
    assert json.loads(path.read_text())["sim_time"] == 3.0
    assert [p.name for p in tmp_path.iterdir()] == ["world.json"]  # no temporary left
    assert math.isfinite(snapshot.load(path).sim_time)
