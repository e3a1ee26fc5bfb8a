"""Rendering: intrinsics, determinism, every pellet visible with a hard cast shadow beside it."""

from __future__ import annotations

import math
from collections.abc import Iterator

import cv2
import numpy as np
import pybullet as p
import pytest

from cell.config import CellConfig
from sim.render import Frame, capture_pose, intrinsics, look_at, sample_lighting
from sim.world import World


@pytest.fixture(scope="module")
def scene(cfg: CellConfig) -> Iterator[tuple[World, Frame]]:
    """A default seeded scene and its capture-pose debug frame."""
    with World(cfg) as world:
        world.reset(seed=3)
        cam = cfg.camera
        frame = world.render_debug(capture_pose(cfg), cam.width, cam.height, cam.fov_deg,
                                   cam.near, cam.far)
        yield world, frame


def test_every_pellet_visible_with_hard_shadow(scene: tuple[World, Frame]) -> None:
    world, frame = scene
    grey = frame.rgb.astype(np.float32).mean(axis=2)
    pellets = {i.body for i in world.pellets}
    background = ~np.isin(frame.seg, list(pellets))
    lit_table = background & ~frame.shadow & (frame.seg == world.stations.table)
    groups = {i: g for g in world.truth_clusters() for i in g}
    for k, info in enumerate(world.pellets):
        mask = (frame.seg == info.body).astype(np.uint8)
        assert mask.sum() > 80, f"pellet {info.body} hardly visible"
        # a pellet in a cluster may throw its shadow over a neighbour: look beside the cluster
        group = [world.pellets[j].body for j in groups.get(k, [k])]
        near = cv2.dilate(np.isin(frame.seg, group).astype(np.uint8),
                          np.ones((7, 7), np.uint8)).astype(bool)
        beside = near & frame.shadow & background
        assert beside.sum() >= 20, f"no cast shadow beside pellet {info.body}"
        around = cv2.dilate(mask, np.ones((81, 81), np.uint8)).astype(bool) & lit_table
        lit = float(np.median(grey[around]))
        shadow = float(np.median(grey[beside]))
        body = float(np.median(grey[mask.astype(bool)]))
        assert shadow < 0.7 * lit, f"shadow of pellet {info.body} not dark: {shadow} vs {lit}"
        assert body < shadow, f"pellet {info.body} not darker than its shadow"
    assert float(np.median(grey[lit_table])) > 120  # a light table, black pellets


def test_intrinsics_match_renderer(cfg: CellConfig, empty_world: World) -> None:
    c = empty_world.client
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.004, rgbaColor=[1, 0, 0, 1],
                              physicsClientId=c)
    points = [[0.09, -0.07, 0.01], [-0.12, 0.05, 0.03], [0.02, 0.1, 0.0]]
    bodies = [p.createMultiBody(0, -1, vis, basePosition=q, physicsClientId=c) for q in points]
    T = look_at([0.05, -0.1, 0.45], [0.0, 0.02, 0.0])
    w, h, fov = 640, 480, 50.0
    frame = empty_world.render_debug(T, w, h, fov, 0.02, 3.0)
    K = intrinsics(w, h, fov, cfg.camera.supersample)
    assert np.allclose(frame.K, K)
    Tcw = np.linalg.inv(T)
    for body, q in zip(bodies, points, strict=True):
        pc = Tcw @ np.array([*q, 1.0])
        uv = (K @ (pc[:3] / pc[2]))[:2]
        vs, us = np.nonzero(frame.seg == body)
        assert len(us) > 20
        assert np.hypot(us.mean() - uv[0], vs.mean() - uv[1]) <= 1.0
        assert abs(frame.depth[int(round(uv[1])), int(round(uv[0]))] - (pc[2] - 0.004)) < 0.002


def test_frames_deterministic_per_seed_and_index(scene: tuple[World, Frame]) -> None:
    world, frame = scene
    T = capture_pose(world.cfg)
    again = world.render(T, frame_index=0)
    assert np.array_equal(again, frame.rgb)
    other = world.render(T, frame_index=1)
    diff = np.abs(other.astype(int) - again.astype(int))
    assert 0 < diff.mean() < 5  # only the sensor noise changes


def test_lighting_randomised_within_ranges(cfg: CellConfig) -> None:
    light = cfg.sim.lighting
    drawn = [sample_lighting(light, s) for s in range(10)]
    assert len({round(d.azimuth, 6) for d in drawn}) == 10
    for d in drawn:
        lo, hi = light.light_elevation_deg
        assert lo <= math.degrees(d.elevation) <= hi
        assert light.shadow_strength[0] <= d.shadow_strength <= light.shadow_strength[1]
        assert light.ambient[0] <= d.ambient <= light.ambient[1]


def test_shadows_off_and_uneven_light(scene: tuple[World, Frame]) -> None:
    world, frame = scene
    plain = world.render_debug(capture_pose(world.cfg), shadows=False)
    assert not plain.shadow.any()
    grey = plain.rgb.astype(np.float32).mean(axis=2)
    table = plain.seg == world.stations.table
    lo, hi = np.percentile(grey[table], [2, 98])
    assert hi - lo > 0.1 * hi  # the light is not even across the view
