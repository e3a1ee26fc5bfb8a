"""Hole detection on a rendered hole plate, seen straight down from the capture height."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
import pytest

from cell.config import CellConfig, load_config
from cell.geometry import camera_down
from cell.stations import grid_tray, hole_plate
from cell.vision.camera import CameraModel
from cell.vision.holes import detect_holes, seat_check
from cell.workers.perception import seat_place
from sim.render import look_at
from sim.world import World
from trees.placement.hole import REFINE_DROP


@pytest.fixture(scope="module")
def one_row() -> Iterator[tuple[World, CellConfig]]:
    """A plate of one row of 4 pipes, 6 cm apart: every bore seen nearly straight down.

    On the default plate (3 rows of 4) the wide view finds the outer bores 2-7 mm off
    (mean 0.9-1.5 mm, seeds 0-2): the cell inserts by the close look at each pipe.
    """
    cfg = load_config(sets=["layout.hole_count=4", "layout.hole_pitch=0.06"])
    with World(cfg) as w:
        yield w, cfg


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_holes_found_within_a_millimetre(one_row: tuple[World, CellConfig], seed: int) -> None:
    world, cfg = one_row
    world.reset(seed, 0)  # the seed sets the light
    holes = world.layout()["holes"]
    centres = np.asarray(holes["holes"])
    top_z = float(centres[0, 2])
    cx, cy = holes["center"][:2]
    T = look_at([cx, cy, top_z + cfg.camera.capture_height], [cx, cy, top_z])
    frame = world.render_debug(T)
    found = detect_holes(frame.rgb, CameraModel(frame.K, np.zeros(5), T), top_z,
                         float(holes["inner_diameter"]))
    errors = [1000 * min(math.hypot(h.position[0] - x, h.position[1] - y) for h in found)
              for x, y, _ in centres]
    # every pipe found (within a quarter of its bore), centres within 1 mm on average
    assert max(errors) < 1000 * holes["inner_diameter"] / 4, errors
    assert float(np.mean(errors)) < 1.0, errors
    assert all(abs(h.position[2] - top_z) < 1e-9 for h in found)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_close_look_finds_the_bore_to_half_a_millimetre(
    one_row: tuple[World, CellConfig], seed: int
) -> None:
    """Straight down over each pipe from the close look's height, as the hole placement
    looks before an insertion: the bore's edge circle is within 0.5 mm of the pipe (the
    clearance of a pellet 4 % wide is 0.6 mm a side). Hough's own centres, on a half-pixel
    grid, were 0.23-0.70 mm off here (0.47 mm a pixel)."""
    world, cfg = one_row
    world.reset(seed, 0)
    holes = world.layout()["holes"]
    top_z = float(holes["holes"][0][2])
    height = cfg.camera.capture_height - REFINE_DROP
    errors = []
    for x, y, _ in holes["holes"]:
        T = camera_down(cfg, x, y, height)
        frame = world.render_debug(T)
        found = detect_holes(frame.rgb, CameraModel(frame.K, np.zeros(5), T), top_z,
                             float(holes["inner_diameter"]))
        errors.append(1000 * min(math.hypot(h.position[0] - x, h.position[1] - y)
                                 for h in found))
    assert max(errors) < 0.5, errors


# (seed, pipe): close looks where the arm's shadow lies across the pipe under the camera
SHADED = [(7, (0.155, -0.285)), (7, (0.155, -0.335)), (8, (0.155, -0.335)), (8, (0.055, -0.335))]


@pytest.mark.parametrize(("seed", "pipe"), SHADED)
def test_a_close_look_finds_a_pipe_in_the_arms_shadow(seed: int, pipe: tuple[float, float]) -> None:
    """The bench's plate (8 pipes), the arm at the close look the hole placement takes:
    under these lights its shadow falls across the pipe below the camera, and the rim
    test for a light rim all round (60 grey levels over the bore) missed it; the
    insertion then aimed at the wide view's guess, 6.7 mm off."""
    import functools

    from cell.geometry import view_tcp
    from drivers.bullet.kuka_model import load_kuka
    from drivers.bullet.sim_kuka import SimKuka
    from sim.render import intrinsics

    cfg = load_config(sets=["layout.hole_count=8", "layout.hole_pitch=0.05"])
    plate = hole_plate(cfg)
    with World(cfg, functools.partial(load_kuka, cfg=cfg)) as world:
        world.reset(seed, 0)
        robot = SimKuka(world, cfg)
        with robot:
            robot.begin_move_pose(view_tcp(cfg, *pipe, cfg.camera.capture_height - REFINE_DROP))
            assert robot.run_until_idle(20.0)
            T = robot.camera_pose_true()
            rgb = world.render(T)
        K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg)
        found = detect_holes(rgb, CameraModel(K, np.zeros(5), T), plate.top_z,
                             plate.inner_diameter)
    error = min(math.hypot(h.position[0] - pipe[0], h.position[1] - pipe[1]) for h in found)
    assert error < 0.0005, [h.position for h in found]


def _jammed_quat_and_centre(pipe: list[float], incl_deg: float, azimuth: float,
                            length: float) -> tuple[list[float], list[float]]:
    """A pellet leaning out over a pipe's rim at `incl_deg` from the plate, toward `azimuth`."""
    from scipy.spatial.transform import Rotation

    tilt = math.radians(90 - incl_deg)
    ax = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    quat = Rotation.from_rotvec(tilt * np.array([-ax[1], ax[0], 0.0])).as_quat()
    centre = (np.asarray(pipe) + ax * math.sin(tilt) * length * 0.3
              + [0, 0, math.cos(tilt) * length * 0.2 + 0.004])
    return quat.tolist(), centre.tolist()


@pytest.mark.parametrize("seed", [0, 5, 8])
def test_the_seat_check_tells_a_seated_pellet_from_one_toppled_over_the_rim(seed: int) -> None:
    """The same close view before and after: seated stays seated whatever the light (its
    shadow is no pellet), a pellet 4 % larger too, leaning on the bore's wall (a bench
    run's, at sim.size_spread = 0.04, was reported not seated: 28 mm² of black round it);
    a pellet that tipped over the rim (45 and 60 degrees, as the jammed insertions of the
    soak lay) is not seated, nor an empty pipe (a soak's pellet stayed in the open fingers
    and fell 8 cm away, out of the check's sight)."""
    cfg = load_config()
    plate = hole_plate(cfg)
    x, y, top = plate.openings[5]
    L = cfg.pellet.length
    T = np.asarray(camera_down(cfg, x, y, cfg.camera.capture_height - REFINE_DROP))
    verdicts = {}
    with World(cfg) as world:
        for case in ("seated", "seated, 4 % larger", 45, 60, "empty"):  # empty: the pellet
            world.reset(seed, 0)                                         # stayed in the fingers
            frame = world.render_debug(T)
            if case == "seated":
                world.add_pellet([x, y, plate.thickness + L / 2 + 0.0005], [0, 0, 0, 1])
            elif case == "seated, 4 % larger":
                k, slack = 1.04, plate.inner_diameter / 2 - 1.04 * cfg.pellet.diameter / 2
                away = 1.1 * seed  # it stands against the wall that way
                world.add_pellet([x + slack * math.cos(away), y + slack * math.sin(away),
                                  plate.thickness + k * L / 2 + 0.0005], [0, 0, 0, 1],
                                 length=k * L, diameter=k * cfg.pellet.diameter)
            elif case != "empty":
                quat, centre = _jammed_quat_and_centre([x, y, top], float(case), 1.1 * seed, L)
                world.add_pellet(centre, quat)
            world.settle(3.0)
            for pellet in world.pellets:
                z = world.pellet_pose(pellet.body)[0][2]
                seated = str(case).startswith("seated")
                assert (z < plate.thickness + 1.04 * L / 2 + 0.002) == seated, (case, z)
            after = world.render(T, frame_index=1)  # its own sensor noise, as in a run
            verdicts[case] = seat_check(frame.rgb, after, CameraModel(frame.K, np.zeros(5), T),
                                        seat_place(cfg, "hole", (x, y)))
    assert verdicts["seated"].seated and verdicts["seated, 4 % larger"].seated, verdicts
    assert not verdicts[45].seated and not verdicts[60].seated, verdicts
    assert not verdicts["empty"].seated and verdicts["empty"].dark_mm2 == 0, verdicts


def test_a_seated_pellet_is_seated_where_the_arms_shadow_moved_since_the_look_before() -> None:
    """A bench run's frames (hole seed 7, sim.size_spread = 0.04), cropped round the pipe:
    the arm's shadow fell on half the plate since the look before. The dark plate keeps
    30 % of its light there, within a pixel's sensor noise of the 27 % limit, and 29 mm² of
    lone points scattered over it read as a pellet lying beside: the seated pellet was
    reported `not_seated`. Compared by local means, nothing there turned black."""
    data = Path(__file__).parent / "data" / "seat-shadow"
    meta = json.loads((data / "camera.json").read_text())
    before, after = (cv2.cvtColor(cv2.imread(str(data / f"{name}.png")), cv2.COLOR_BGR2RGB)
                     for name in ("before", "after"))
    cam = CameraModel(np.asarray(meta["K"]), np.asarray(meta["dist"]),
                      np.asarray(meta["T_world_camera"]))
    seat = seat_check(before, after, cam, seat_place(load_config(), "hole", tuple(meta["at"])),
                      meta["filled"])
    assert seat.seated and seat.dark_mm2 <= 5.0, seat


@pytest.mark.parametrize("seed", [0, 5, 8])
def test_the_seat_check_tells_a_pellet_in_its_pocket_from_one_tipped_out(seed: int) -> None:
    """The grid tray from above, before and after: a pellet standing in its pocket (beside
    one placed before; both seen from aside, near the tray's corner) is seated; one lying
    across the ribs next to its pocket is not, nor an empty pocket."""
    cfg = load_config()
    tray = grid_tray(cfg)
    x, y = tray.slot_xy(1)  # near a corner: the view over the tray sees it from aside
    L, floor = cfg.pellet.length, tray.base + tray.pocket_depth
    T = np.asarray(camera_down(cfg, *tray.centre, cfg.camera.capture_height))
    verdicts = {}
    with World(cfg) as world:
        for case in ("seated", "tipped", "empty"):
            world.reset(seed, 0)
            world.add_pellet([*tray.slot_xy(0), tray.base + L / 2 + 0.0005], [0, 0, 0, 1])
            world.settle(2.0)
            frame = world.render_debug(T)
            if case == "seated":  # against the pocket's wall, as a soak's stood 4.5 mm off
                off = tray.slot_size / 2 - cfg.pellet.diameter / 2 - 0.0002
                world.add_pellet([x - off, y + off, tray.base + L / 2 + 0.0005], [0, 0, 0, 1])
            elif case == "tipped":  # lying across the ribs on the far side of its pocket
                quat = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]
                world.add_pellet([x + 0.02, y, floor + cfg.pellet.diameter / 2 + 0.001], quat)
            world.settle(3.0)
            after = world.render(T, frame_index=1)  # its own sensor noise, as in a run
            seat = seat_check(frame.rgb, after, CameraModel(frame.K, np.zeros(5), T),
                              seat_place(cfg, "grid", (x, y)), [tray.slot_xy(0)])
            verdicts[case] = seat
    assert verdicts["seated"].seated and not verdicts["tipped"].seated, verdicts
    assert not verdicts["empty"].seated and verdicts["empty"].dark_mm2 == 0, verdicts


@pytest.mark.parametrize("seed", [0, 5, 8])
def test_a_pellet_lying_next_door_knocked_further_is_no_failed_seat(seed: int) -> None:
    """A soak's pellet lay tipped across the pocket next door (a not_seated before) and
    fell flat, 1.2 cm over, when the fingers came down beside it: the black it turned is
    the light it uncovered, and the pellet let go stands in its pocket. One let go that
    lies beside the pocket as well is still not seated."""
    cfg = load_config()
    tray = grid_tray(cfg)
    x, y = tray.slot_xy(8)
    nx, ny = tray.slot_xy(4)  # next door, one row over
    L, floor = cfg.pellet.length, tray.base + tray.pocket_depth
    T = np.asarray(camera_down(cfg, *tray.centre, cfg.camera.capture_height))
    lying = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]
    verdicts = {}
    with World(cfg) as world:
        for case in ("seated", "beside too"):
            world.reset(seed, 0)
            world.add_pellet([nx, ny + 0.004, floor + cfg.pellet.diameter / 2 + 0.001], lying)
            world.settle(2.0)
            frame = world.render_debug(T)
            moved = world.pellets[0].body
            pos, quat = world.pellet_pose(moved)
            p.resetBasePositionAndOrientation(moved, [pos[0] - 0.008, pos[1] - 0.009, pos[2]],
                                              quat, physicsClientId=world.client)
            world.add_pellet([x, y, tray.base + L / 2 + 0.0005], [0, 0, 0, 1])
            if case == "beside too":
                world.add_pellet([x - 0.03, y, floor + cfg.pellet.diameter / 2 + 0.001],
                                 [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
            world.settle(2.0)
            after = world.render(T, frame_index=1)
            verdicts[case] = seat_check(frame.rgb, after, CameraModel(frame.K, np.zeros(5), T),
                                        seat_place(cfg, "grid", (x, y)), [(nx, ny)])
    assert verdicts["seated"].dark_mm2 > 25 and verdicts["seated"].cleared_mm2 > 25, verdicts
    assert verdicts["seated"].seated, verdicts
    assert not verdicts["beside too"].seated, verdicts
