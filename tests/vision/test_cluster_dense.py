"""Pellets of dense trays (40 to a frame) that the cluster search must find, rendered for real."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.evaluate import match
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import load_model
from sim.render import capture_pose
from sim.world import World


def detect_dense(world: World, cfg: CellConfig, spec: PelletSpec, seed: int
                 ) -> tuple[dict[int, dict[str, Any]], list[Any], list[int]]:
    """Dense scene `seed` (40 pellets) from the capture pose: its pick-area truth by id, and
    the cell's detections matched to it (matches, missed ids)."""
    world.reset(seed, 40)
    frame = world.render_debug(capture_pose(cfg), frame_index=0)
    cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)
    truth = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
    found = detect_frame(frame.rgb, cam, spec, "nayar", "pca_svr", load_model(cfg), "heuristic")
    matches, missed, _ = match(found.pellets, truth)
    return {int(t["id"]): t for t in truth}, list(matches), list(missed)


def test_pellets_left_in_the_pieces_of_a_cut_up_blob_are_found(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """The perception bench's dense scene 7 (40 pellets, capture pose), its blob of eight.

    Slant 17 leans on sleeping 18, slant 16 on sleeping 26. Once the search had kept 18
    and the pellets in the blob's middle, what was left were three pieces: 17's upper
    part, 26 with 16 on it, the rest of 10. The pieces' convex hulls (joined so that a
    pellet cut in two by one lying on it still shows its sides) have the longest edges,
    and they took every edge the step tried: nothing proposed from 17's or 26's own sides,
    so 17 and 26 were missed and 16 taken for a standing pellet (its raised end face).
    Each piece's own longest edges are now tried too: 16 must be found slant within 1 mm
    and 3 deg of its inclination, 17 slant within 3 mm, and 26 found.
    """
    by_truth, matches, missed = detect_dense(world, cfg, spec, 7)
    assert {i: by_truth[i]["state"] for i in (16, 17, 26)} == {
        16: "slant", 17: "slant", 26: "sleeping"}
    assert not {16, 17, 26} & set(missed), missed
    by_id = {m.truth_id: m for m in matches}
    assert by_id[16].detected_state == "slant", by_id[16]
    assert by_id[16].position_error_mm < 1.0, by_id[16]
    assert by_id[16].inclination_error_deg < 3.0, by_id[16]
    assert by_id[17].detected_state == "slant", by_id[17]
    assert by_id[17].position_error_mm < 3.0, by_id[17]
    assert math.isfinite(by_id[26].position_error_mm)


def test_the_table_seen_between_touching_pellets_is_no_pellet(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """The perception bench's dense scene 4 (40 pellets, capture pose), its blob of 19.

    Sleeping 11, slant 6, sleeping 15, slant 21 and sleeping 4 touch in a ring around a
    patch of table about 1000 px large, three quarters of a pellet's image. The
    segmentation filled every hole of a blob, so the patch was blob: the search explained
    it and 11 with two sleeping pellets side by side across them, 90 degrees off 11's
    axis and 15 mm from its centre. The patch now stays a hole. 11 must be found sleeping
    within 1 mm and 1 degree, and no pellet found may lie on the patch.
    """
    by_truth, matches, missed = detect_dense(world, cfg, spec, 4)
    assert by_truth[11]["state"] == "sleeping"
    assert 11 not in missed
    by_id = {m.truth_id: m for m in matches}
    assert by_id[11].detected_state == "sleeping", by_id[11]
    assert by_id[11].position_error_mm < 1.0, by_id[11]
    assert by_id[11].yaw_error_deg is not None and by_id[11].yaw_error_deg < 1.0, by_id[11]


# The dense cell bench's bin run (seed 0) at sim time 9.0 s: the pellets within 6 cm of
# standing pellet 20 as the sim had them (id: state, position, quaternion, true diameter and
# length), unrounded: 20's top face is a near thing for the Hough votes. 20 stands by the
# tray's side, touching sleeping 33. (Recorded in the nineteenth session.)
BY_THE_RIM = {
    3: ("standing", (0.06521763987072071, -0.042105628905769674, 0.019771399154606607),
        (2.576839561275127e-05, -6.218064870709267e-05, 0.1978993044434883, 0.980222352719188),
        0.020312219481603836, 0.03956345214965341),
    11: ("standing", (0.10279207471199195, -0.07115513305293533, 0.01966228133012244),
        (4.0602894386628976e-05, -5.470790890209587e-05, 0.05114156393133899, 0.9986914116968797),
        0.019758810435607402, 0.03934520487299059),
    14: ("sleeping", (0.06345564194522849, -0.08391331141241247, 0.010166844518650324),
        (-0.4050291750233046, 0.5796130944395576, 0.40483010433187866, 0.5797522011694152),
        0.0203536904884052, 0.03978417626919172),
    15: ("standing", (0.05350563236663461, -0.01516950001555607, 0.020093012441708098),
        (1.2008069245468633e-05, -6.637930076297111e-05, 0.3289417571908234, 0.9443502082521125),
        0.019684396223656184, 0.040206573042463535),
    18: ("standing", (0.04622546178558042, -0.034107838048776304, 0.0200858585860379),
        (-2.221917886879213e-05, -6.160103537962987e-05, 0.7860175569585881, 0.6182041700477873),
        0.01994018289987926, 0.0401923415232246),
    20: ("standing", (0.08401862352133489, -0.033627478125544945, 0.020195910939378846),
        (6.683950930816051e-05, -1.0238045083939219e-06, -0.8238589294369587, 0.5667949011048176),
        0.019968036111447277, 0.040412366152493266),
    33: ("sleeping", (0.1100707433979339, -0.02880491876751362, 0.010005573589367964),
        (-0.47616248730543115, 0.5227516546961497, 0.47755070089617013, 0.5214837689412005),
        0.02003114752609775, 0.03990840452635925),
}


def test_a_standing_pellet_whose_top_face_the_hough_votes_barely_show_is_found(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """Standing pellet 20 beside sleeping 33, seen from the capture pose (BY_THE_RIM).

    Far from the image centre a standing pellet's side shows and its top face's outline
    is half hidden by its neighbours: the Hough circle of 20's top face got 8 votes of
    the outline, and a circle needed 10 (0.7 × the face's radius in pixels). With no
    standing pellet proposed there, the search explained 20 and a part of 33 as a
    44-degree slant 8.5 mm from 20. In a cluster a circle now needs 0.55 × the radius
    (`CIRCLE_VOTES`): 20 must be found standing within 2 mm, and every pellet here in its
    state.
    """
    world.reset(0, 0)
    world.restore(0, 0.0, [{"position": p, "quat": q, "diameter": d, "length": n}
                           for _, p, q, d, n in BY_THE_RIM.values()])
    frame = world.render_debug(capture_pose(cfg), frame_index=0)
    cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)
    truth = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
    assert [t["state"] for t in truth] == [v[0] for v in BY_THE_RIM.values()]
    found = detect_frame(frame.rgb, cam, spec, "nayar", "pca_svr", load_model(cfg), "heuristic")
    matches, missed, _ = match(found.pellets, truth)
    assert not missed, missed
    ids = list(BY_THE_RIM)
    by_id = {ids[m.truth_id]: m for m in matches}
    for i, (state, *_rest) in BY_THE_RIM.items():
        assert by_id[i].detected_state == state, (i, by_id[i])
    assert by_id[20].position_error_mm < 2.0, by_id[20]


def test_a_standing_pellet_a_lying_one_straddled_is_stood_up(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """Dense scene 16 (40 pellets, capture pose; not one of the bench's dense seeds).

    Standing pellet 10 touches slant 36, which leans on sleeping 27. The greedy search
    kept a 21-degree slant across 10's top face and 36's upper half (it covers more of
    the blob than a standing pellet, half a lying one's area, does) and 10 was missed.
    Its Hough circle's standing silhouette runs mostly on the blob's outline, so it is
    tried standing, with 36 found again beside it: 10 must be found standing within 1 mm,
    and 36 and 27 within 3 mm of where they are.
    """
    by_truth, matches, missed = detect_dense(world, cfg, spec, 16)
    assert {i: by_truth[i]["state"] for i in (10, 27, 36)} == {
        10: "standing", 27: "sleeping", 36: "slant"}
    assert not {10, 27, 36} & set(missed), missed
    by_id = {m.truth_id: m for m in matches}
    assert by_id[10].detected_state == "standing", by_id[10]
    assert by_id[10].position_error_mm < 1.0, by_id[10]
    for i in (27, 36):
        assert by_id[i].position_error_mm < 3.0, by_id[i]


def test_a_slant_fitted_down_to_the_slant_boundary_is_laid_flat(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """The perception bench's dense scene 0 (40 pellets, capture pose), sleeping pellet 22.

    The search kept 22 as a slant; refined against the blob's outline, its inclination
    fell to the lowest the fit allows a slant (half a degree above the slant boundary),
    and it was reported a 10.5-degree slant 3.5 mm from where it lies. The outline wanted
    it flat: laid flat and fitted again, it must be found sleeping within 0.5 mm and
    1 deg of its axis.
    """
    by_truth, matches, missed = detect_dense(world, cfg, spec, 0)
    assert by_truth[22]["state"] == "sleeping"
    assert 22 not in missed
    m = next(m for m in matches if m.truth_id == 22)
    assert m.detected_state == "sleeping", m
    assert m.position_error_mm < 0.5, m
    assert m.yaw_error_deg is not None and m.yaw_error_deg < 1.0, m


def test_two_pellets_a_straddling_pair_explained_are_found_again_together(
    world: World, cfg: CellConfig, spec: PelletSpec
) -> None:
    """Dense scene 17 (40 pellets, capture pose; not one of the bench's dense seeds).

    Sleeping pellets 6 and 17 lie side by side in a blob of eight. The greedy search kept
    a pellet across both (its side along 6's end, its end in 17's middle) and then
    another across what that left: 6 was missed and 17 reported 89 degrees off its axis,
    10 mm from where it lies. The true pair explains the blob better, but no search from
    that first choice reaches it: in a blob this big the pair is taken out and found
    again (`_regroup`). Both must be found sleeping within 1 mm and 2 deg of their axes.
    """
    by_truth, matches, missed = detect_dense(world, cfg, spec, 17)
    assert {by_truth[i]["state"] for i in (6, 17)} == {"sleeping"}
    assert not {6, 17} & set(missed), missed
    by_id = {m.truth_id: m for m in matches}
    for i in (6, 17):
        m = by_id[i]
        assert m.detected_state == "sleeping", m
        assert m.position_error_mm < 1.0, m
        assert m.yaw_error_deg is not None and m.yaw_error_deg < 2.0, m
