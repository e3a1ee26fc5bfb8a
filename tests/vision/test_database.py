"""The database approach of [10]: contour lookup on projected pellets, and its benchmark."""

from __future__ import annotations

import json
import math
from typing import Any

import cv2
import numpy as np
import pytest

from cell.bench.database import METHODS, format_database_report, run_database_bench
from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.database import ViewDatabase, build_database, resample_closed
from cell.vision.geometry import axis_error, axis_vector, silhouette
from cell.vision.pose import PelletSpec
from sim.render import intrinsics, look_at

SPEC = PelletSpec(0.020, 0.040)
YAW_STEP_DEG = 2.0


def _camera(tilt: float = 0.0) -> CameraModel:
    """A 640×480 camera 0.4 m above the table, looking down (optionally from the side)."""
    return CameraModel(intrinsics(640, 480, 50.0), np.zeros(5),
                       look_at([tilt, 0.0, 0.40], [0.0, 0.0, 0.0]))


@pytest.fixture(scope="module", params=[0.0, 0.15], ids=["down", "oblique"])
def db(request: pytest.FixtureRequest) -> ViewDatabase:
    """A small database: 60 mm of table every 20 mm, sleeping every 2°, and standing."""
    return build_database(_camera(request.param), SPEC, 0.06, position_step=0.02,
                          yaw_step_deg=YAW_STEP_DEG)


def _contour(cam: CameraModel, centre: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The traced outer contour (N, 2) of a filled projected pellet silhouette."""
    poly = silhouette(cam, centre, axis, SPEC.diameter, SPEC.length)
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 255)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return max(contours, key=cv2.contourArea).reshape(-1, 2)


@pytest.mark.parametrize("yaw_deg", [0.7, 23.0, 61.3, 90.0, 118.9, 152.5, 179.4])
def test_recovers_yaw_of_projected_sleeping_pellet(db: ViewDatabase, yaw_deg: float) -> None:
    centre = np.array([0.013, -0.007, SPEC.diameter / 2])  # between grid positions
    yaw = math.radians(yaw_deg)
    m = db.match(_contour(db.cam, centre, axis_vector(yaw, 0.0)))
    assert m.state == "sleeping"
    assert m.yaw is not None and 0.0 <= m.yaw < math.pi
    assert math.degrees(axis_error(m.yaw, yaw)) <= YAW_STEP_DEG
    assert np.linalg.norm(m.position - centre) < 0.001
    assert m.compared == 4 * db.contours.shape[1]


def test_standing_pellet_is_standing(db: ViewDatabase) -> None:
    centre = np.array([-0.018, 0.021, SPEC.length / 2])
    m = db.match(_contour(db.cam, centre, np.array([0.0, 0.0, 1.0])))
    assert m.state == "standing" and m.yaw is None
    assert np.linalg.norm(m.position[:2] - centre[:2]) < 0.001


def test_full_scan_scores_every_entry_and_agrees(db: ViewDatabase) -> None:
    centre = np.array([0.004, 0.011, SPEC.diameter / 2])
    yaw = math.radians(47.0)
    contour = _contour(db.cam, centre, axis_vector(yaw, 0.0))
    near, full = db.match(contour, 4), db.match(contour, None)
    assert full.compared == db.entries > near.compared
    assert full.yaw is not None and math.degrees(axis_error(full.yaw, yaw)) <= YAW_STEP_DEG
    assert full.score_px <= near.score_px + 1e-6  # the full scan sees every near candidate


def test_memory_is_the_stored_arrays_and_grows_with_the_views() -> None:
    cam = _camera()
    coarse = build_database(cam, SPEC, 0.04, position_step=0.02, yaw_step_deg=4.0)
    fine = build_database(cam, SPEC, 0.04, position_step=0.02, yaw_step_deg=1.0)
    assert coarse.contours.shape == (9, 45 + 1, 32, 2)
    assert fine.entries == 9 * (180 + 1)
    parts = (fine.positions, fine.yaws, fine.states, fine.contours, fine.centroids)
    assert fine.nbytes == sum(a.nbytes for a in parts)
    assert 3.5 < fine.nbytes / coarse.nbytes < 4.1
    assert fine.build_cpu_s > 0 and fine.build_wall_s > 0


def test_resample_closed_spaces_points_evenly() -> None:
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    pts = resample_closed(square, 8)
    assert pts.shape == (8, 2)
    gaps = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
    assert np.allclose(gaps, 2.0)


@pytest.fixture(scope="module")
def benches() -> list[dict[str, Any]]:
    """Two one-scene benches with different seeds and a coarse database."""
    cfg = CellConfig()
    return [run_database_bench(cfg, scenes=1, seed=s, pellets=8, position_step=0.02)
            for s in (0, 1)]


def test_bench_reports_every_method_from_the_run(benches: list[dict[str, Any]]) -> None:
    for result in benches:
        json.dumps(result)
        assert result["targets"] > 0
        assert set(result["methods"]) == set(METHODS)
        db = result["database"]
        assert db["entries"] == db["positions"] * db["views_per_position"]
        assert db["bytes"] > 10 * result["methods"]["pca_svr"]["model_bytes"]
        assert db["build_cpu_s"] > 0
        for name, m in result["methods"].items():
            assert m["matched"] > 0, name
            assert m["axis_deg"]["n"] > 0 and 0 <= m["axis_deg"]["mean"] < 5, name
            assert 0 <= m["position_mm"]["mean"] < 5, name
            assert m["cpu_ms_per_frame"]["mean"] > 0, name
        assert result["methods"]["svd"]["model_bytes"] == 0
        assert result["methods"]["database"]["model_bytes"] == db["bytes"]
        full, near = result["methods"]["database_full"], result["methods"]["database"]
        assert full["compared_per_region"] == db["entries"]
        assert full["cpu_ms_per_region"] > near["cpu_ms_per_region"]
        table = format_database_report(result)
        assert table.count("\n| ") == 1 + len(METHODS)  # header + one row per method
    a, b = (r["methods"]["database"] for r in benches)
    assert a["axis_deg"]["mean"] != b["axis_deg"]["mean"]
    assert a["position_mm"]["mean"] != b["position_mm"]["mean"]
