"""A slant pellet beside a straddling hypothesis in a small cluster, rendered and seen."""

from __future__ import annotations

import numpy as np

from cell.config import CellConfig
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
