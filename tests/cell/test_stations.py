"""Station geometry: derived from the config, and the sim's bodies built from it."""

from __future__ import annotations

from collections.abc import Iterator

import pybullet as p
import pytest

from cell.config import CellConfig, ConfigError, load_config
from cell.stations import Stations, hole_plate
from sim.world import World


def test_hole_top_is_the_plate_plus_a_pipe() -> None:
    cfg = load_config(sets=["layout.pipe_height=0.05"])
    plate = hole_plate(cfg)
    assert plate.top_z == pytest.approx(plate.thickness + 0.05)
    assert all(z == plate.top_z for _, _, z in plate.openings)
    assert plate.inner_diameter == pytest.approx(cfg.pellet.diameter + cfg.layout.hole_clearance)


def test_openings_row_by_row() -> None:
    cfg = load_config(sets=["layout.hole_count=6", "layout.hole_cols=4", "layout.hole_pitch=0.05",
                            "layout.holes=[0.1,-0.3]"])
    plate = hole_plate(cfg)
    assert (plate.count, plate.cols, plate.rows) == (6, 4, 2)
    xy = [(round(x, 6), round(y, 6)) for x, y, _ in plate.openings]
    assert xy == [(0.025, -0.325), (0.075, -0.325), (0.125, -0.325), (0.175, -0.325),
                  (0.025, -0.275), (0.075, -0.275)]
    few = hole_plate(load_config(sets=["layout.hole_count=2"]))  # fewer pipes than columns
    assert (few.cols, few.rows) == (2, 1)


def test_grid_slots_row_major_about_the_centre() -> None:
    cfg = load_config(sets=["placement.grid.rows=2", "placement.grid.cols=3",
                            "layout.grid=[-0.2,-0.3]", "layout.grid_pitch=0.05"])
    grid = Stations.from_config(cfg).grid
    slots = [(round(x, 6), round(y, 6)) for x, y in grid.slots]
    assert slots == [(-0.25, -0.325), (-0.2, -0.325), (-0.15, -0.325),
                     (-0.25, -0.275), (-0.2, -0.275), (-0.15, -0.275)]
    assert grid.slot_xy(4) == grid.slots[4]
    assert grid.slot_size == pytest.approx(cfg.pellet.diameter + grid.slot_clearance)
    assert grid.rib == pytest.approx(grid.pitch - grid.slot_size)


def test_layout_reaches_the_stations() -> None:
    cfg = CellConfig()
    st = Stations.from_config(cfg)
    assert st.pedestal.centre == tuple(cfg.layout.changeover)
    assert st.pedestal.top_z == cfg.layout.changeover_height
    assert st.bin.centre == tuple(cfg.layout.bin)
    assert st.tray.size == cfg.layout.pick_area_size
    assert st.holes.centre == tuple(cfg.layout.holes)


def test_hole_top_z_is_no_longer_a_setting() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(sets=["perception.hole_top_z=0.05"])
    assert info.value.field == "perception.hole_top_z"
    assert "layout.pipe_height" in str(info.value)


@pytest.fixture(scope="module")
def world() -> Iterator[World]:
    """The static cell of an 8-pipe plate, no pellets."""
    with World(load_config(sets=["layout.hole_count=8", "layout.hole_pitch=0.05"])) as w:
        w.reset(seed=0, pellets=0)
        yield w


def _aabb(world: World, name: str) -> tuple[list[float], list[float]]:
    lo, hi = p.getAABB(world.stations.bodies[name], physicsClientId=world.client)
    return list(lo), list(hi)


def test_sim_bodies_are_the_stations(world: World) -> None:
    st = Stations.from_config(world.cfg)
    tol = 1e-6
    lo, hi = _aabb(world, "bin")
    assert hi[2] == pytest.approx(st.bin.wall_height, abs=tol)
    half = st.bin.inner_size / 2 + st.bin.wall_thickness
    assert hi[0] - lo[0] == pytest.approx(2 * half, abs=tol)
    lo, hi = _aabb(world, "changeover")
    assert hi[2] == pytest.approx(st.pedestal.top_z, abs=tol)
    assert (lo[0] + hi[0]) / 2 == pytest.approx(st.pedestal.centre[0], abs=tol)
    assert _aabb(world, "tray")[1][2] == pytest.approx(st.tray.rim_height, abs=tol)
    assert _aabb(world, "grid_base")[1][2] == pytest.approx(st.grid.base, abs=tol)
    assert _aabb(world, "grid")[1][2] == pytest.approx(st.grid.base + st.grid.pocket_depth,
                                                        abs=tol)
    assert _aabb(world, "hole_plate")[1][2] == pytest.approx(st.holes.thickness, abs=tol)


def test_sim_pipes_stand_at_the_openings(world: World) -> None:
    plate = Stations.from_config(world.cfg).holes
    assert len(plate.openings) == 8
    for i, (x, y, top) in enumerate(plate.openings):
        lo, hi = _aabb(world, f"pipe_{i}")
        assert hi[2] == pytest.approx(top, abs=1e-6)
        assert lo[2] == pytest.approx(plate.thickness, abs=1e-6)
        assert ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2) == pytest.approx((x, y), abs=1e-6)
    layout = world.layout()["holes"]
    assert layout["holes"] == [list(o) for o in plate.openings]
