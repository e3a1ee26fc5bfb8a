"""The dense bench preset: seeded, settled single-layer trays of 30-40 pellets, many touching."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pybullet as p
import pytest

from cell.bench import DENSE_TRAY, PRESETS, plan_scenes
from cell.config import load_config
from sim.world import World

ON_TABLE = 0.002  # m: a pellet's lowest point this near the table rests on it (one layer)


def test_the_dense_preset_draws_30_to_40_pellets_per_seed_into_the_bin() -> None:
    preset = PRESETS["dense"]
    scenes = plan_scenes(preset, seed=0)
    assert len(scenes) == 4 and {s.mode for s in scenes} == {"bin"}
    assert [s.seed for s in scenes] == [0, 1, 2, 3]
    counts = [preset.pellets_of("bin", seed) for seed in range(40)]
    assert min(counts) >= 30 and max(counts) <= 40 and len(set(counts)) > 5
    assert [s.pellets for s in scenes] == counts[:4]  # the same seed, the same count
    assert all(set(DENSE_TRAY) <= set(s.sets) for s in scenes)
    assert plan_scenes(PRESETS["quick"], seed=0)[0].pellets == 12  # others keep theirs


@pytest.mark.parametrize("index", [0, 1])
def test_a_dense_scene_settles_in_one_layer_with_every_state_and_many_touching(
    index: int
) -> None:
    scene = plan_scenes(PRESETS["dense"], seed=0)[index]
    cfg = load_config(None, list(scene.sets))
    with World(cfg) as world:
        world.reset(scene.seed, scene.pellets)
        truth = world.truth_pellets()
        first = np.array([t["position"] for t in truth])
        assert len(truth) == scene.pellets
        assert {t["location"] for t in truth} == {"pick_area"}
        states = Counter(t["state"] for t in truth)
        assert set(states) == {"standing", "sleeping", "slant"}, states
        touching = sum(bool(t["touching"]) for t in truth)
        assert touching >= 0.4 * len(truth), f"{touching} of {len(truth)} touch another"
        for info in world.pellets:
            lowest = p.getAABB(info.body, physicsClientId=world.client)[0][2]
            assert lowest < ON_TABLE, f"pellet {world.pellet_id(info.body)} rests on others"
            lin, _ = p.getBaseVelocity(info.body, physicsClientId=world.client)
            assert np.linalg.norm(lin) < 1e-2  # settled
        world.reset(scene.seed, scene.pellets)  # the seed gives the same tray
        again = np.array([t["position"] for t in world.truth_pellets()])
        assert np.abs(again - first).max() < 1e-6
