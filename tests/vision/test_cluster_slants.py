"""Slant pellets beside straddling hypotheses in small clusters, rendered and seen for real."""

from __future__ import annotations

import functools
import math

import numpy as np

from cell.config import CellConfig
from cell.geometry import view_tcp
from cell.vision.camera import CameraModel
from cell.vision.evaluate import match
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import load_model
from sim.render import capture_pose
from sim.world import World


def test_a_slant_beside_a_straddler_is_found_after_a_second_search(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """The perception bench's scene 10 (10 pellets, capture pose), its one cluster of three.

    Sleeping pellet 8 lies under slant 9 (rising over it from one side) and slant 7 (from
    the other, against the tray wall), so only its two ends show. The first search took
    9, then a flat pellet straddling 7 and 8's middle: it covers as many blob pixels as
    7 does (7's best slant fell short of lying flat by a few pixels), and what it left,
    8's two ends and 7's raised end, no pellet explained. Two thirds of a pellet left
    unexplained now send the search again from its closest calls: 7 as a slant, then 8,
    which explains the blob. Each of the three must be found in its state within 1 mm,
    and 7's axis within 1.5 degrees (the straddler was 14 degrees off, 12 mm away).
    """
    world.reset(10, 10)
    frame = world.render_debug(capture_pose(cfg), frame_index=0)
    cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)
    truth = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
    cluster = {7: "slant", 8: "sleeping", 9: "slant"}
    assert {int(t["id"]): t["state"] for t in truth if int(t["id"]) in cluster} == cluster
    found = detect_frame(frame.rgb, cam, spec, "nayar", "pca_svr", load_model(cfg), "heuristic")
    matches, missed, _ = match(found.pellets, truth)
    assert not set(missed) & set(cluster), missed
    by_id = {m.truth_id: m for m in matches}
    for i, state in cluster.items():
        m = by_id[i]
        assert m.detected_state == state, m
        assert m.position_error_mm < 1.0, m
    assert by_id[7].yaw_error_deg is not None and by_id[7].yaw_error_deg < 1.5, by_id[7]
    assert by_id[7].inclination_error_deg < 10.0, by_id[7]


# The quick cell bench's bin run (seed 0) after its stir, at sim time 42.8 s: the pick
# area's pellets as the sim had them (id: state, position, quaternion, true diameter and
# length). 9 and 10 lean on each other and on 7; 9 also rests on 0. (Recorded by h13.)
STIRRED = {
    0: ("sleeping", (0.018962, 8.5e-05, 0.010128), (-0.567488, 0.421675, 0.41314, 0.573988),
        0.020286, 0.039254),
    7: ("sleeping", (-0.02336, -0.020775, 0.010189), (0.68743, -0.165648, -0.55089, -0.443308),
        0.020398, 0.040769),
    9: ("slant", (0.001664, -0.003749, 0.020782), (-0.336112, 0.238672, 0.117573, 0.90346),
        0.020151, 0.039822),
    10: ("slant", (-0.018365, -6e-06, 0.021367), (0.260141, 0.222693, -0.753979, 0.56058),
         0.019708, 0.040354),
}


def test_slants_leaning_on_each_other_in_a_stirred_cluster_are_seen_slant(
    cfg: CellConfig, spec: PelletSpec
) -> None:
    """The frame of the bench's one failed pick (1 of 114), seen from the pick view.

    The cell saw the four as three sleeping pellets: the search took first a slant that
    straddled 7 and 10, laid flat, and then one straddling 7 and 9, and what they left
    (two thirds of a pellet's area, of 9 and 10) no pellet explained. The planner gripped a
    "sleeping" pellet at 1 cm where slant 9 stood 2 cm up, and the fingers closed on
    nothing. Searched again from the closest calls twice over (10 kept first, then 9),
    the four explain the blob: each must now be found in its state (within 5 mm), each
    slant within 5 deg of its inclination.
    """
    from drivers.bullet.kuka_model import load_kuka
    from drivers.bullet.sim_kuka import SimKuka
    from sim.render import intrinsics

    with World(cfg, functools.partial(load_kuka, cfg=cfg)) as world:
        world.reset(0, 0)
        world.restore(0, 0.0, [{"position": p, "quat": q, "diameter": d, "length": n}
                               for _, p, q, d, n in STIRRED.values()])
        robot = SimKuka(world, cfg)
        with robot:
            robot.begin_move_pose(view_tcp(cfg, 0.0, 0.0))
            assert robot.run_until_idle(30.0)
            for _ in range(30):
                world.step()
            truth = {t["id"]: t for t in world.truth_pellets()}
            T = robot.camera_pose_true()
            rgb = world.render(T, frame_index=3)
    assert [t["state"] for t in truth.values()] == [s for s, *_ in STIRRED.values()]
    K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg)
    cam = CameraModel(K, np.zeros(5), T)
    found = detect_frame(rgb, cam, spec, "nayar", "pca_svr", load_model(cfg), "heuristic")
    dets = [d for d in found.pellets if math.hypot(*d.position[:2]) < 0.06]
    assert len(dets) == len(truth), [(d.state, d.position) for d in dets]
    for t in truth.values():
        near = min(dets, key=lambda d: math.dist(d.position[:2], t["position"][:2]))
        assert math.dist(near.position[:2], t["position"][:2]) < 0.005, (t["id"], near)
        assert near.state == t["state"], (t["id"], near)
        if t["state"] == "slant":
            assert abs(near.inclination - t["inclination"]) < math.radians(5.0), (t["id"], near)


def test_a_slant_whose_edge_is_a_few_degrees_off_is_not_laid_flat(
    cfg: CellConfig, spec: PelletSpec
) -> None:
    """The quick cell bench's bin run (seed 0, 12 pellets), its first look from the pick view.

    Slant 4 (35 deg) leans on sleeping 8 at the pick area's edge; the cell saw it sleeping.
    The search found it a slant, registered to the edge its support breaks up, 3 deg off;
    made consistent, the slant resting on 8 explained 12 px less than lying flat from the
    same end with its margin, so it was laid flat 12 deg off its axis, 9 mm from where it
    is. Refined against the outline, the two are no close call: the slant explains the
    blob and lying flat does not. Every slant must be found slant, 4 within 1 deg of its
    axis and 3 deg of its inclination.
    """
    from drivers.bullet.kuka_model import load_kuka
    from drivers.bullet.sim_kuka import SimKuka
    from sim.render import intrinsics

    with World(cfg, functools.partial(load_kuka, cfg=cfg)) as world:
        world.reset(0, 12)
        robot = SimKuka(world, cfg)
        with robot:
            robot.begin_move_pose(view_tcp(cfg, 0.0, 0.0))
            assert robot.run_until_idle(30.0)
            truth = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
            T = robot.camera_pose_true()
            rgb = world.render(T, frame_index=0)
    assert {int(t["id"]): t["state"] for t in truth if t["id"] in (4, 8)} == {
        4: "slant", 8: "sleeping"}
    K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg)
    cam = CameraModel(K, np.zeros(5), T)
    found = detect_frame(rgb, cam, spec, "nayar", "pca_svr", load_model(cfg), "heuristic")
    dets = [d for d in found.pellets if max(abs(d.position[0]), abs(d.position[1])) < 0.13]
    matches, missed, _ = match(dets, truth)  # in the pick area (0.26 m square)
    assert not missed, missed
    by_id = {m.truth_id: m for m in matches}
    assert all(m.detected_state == m.true_state for m in matches if m.true_state == "slant")
    assert by_id[8].detected_state == "sleeping", by_id[8]
    four = by_id[4]
    assert four.yaw_error_deg is not None and four.yaw_error_deg < 1.0, four
    assert four.inclination_error_deg < 3.0, four
    assert four.position_error_mm < 1.0, four
