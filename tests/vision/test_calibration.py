"""Calibration files and the board-orientation fix, without processes."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from cell.config import CellConfig
from cell.stations import board
from cell.vision.calibration import (
    MIN_VIEWS,
    Calibration,
    CalibrationError,
    calibration_path,
    judge_view,
    orient_corners,
    plan_views,
    planar_residual_px,
)
from sim.render import intrinsics, look_at


def _calibration(**changes: object) -> Calibration:
    cal = Calibration(
        K=intrinsics(640, 480, 50.0, 2).reshape(-1).tolist(), dist=[0.0] * 5, width=640,
        height=480, T_flange_camera=np.eye(4).reshape(-1).tolist(), table_z=0.0, rms_px=0.1,
        views=30, hand_eye_residual_mm=0.1, date="2026-01-01T00:00:00+00:00",
    )
    return dataclasses.replace(cal, **changes)


def _projected(T_world_camera: np.ndarray, K: np.ndarray, points: np.ndarray) -> np.ndarray:
    T_cw = np.linalg.inv(T_world_camera)
    pc = points @ T_cw[:3, :3].T + T_cw[:3, 3]
    return (pc[:, :2] / pc[:, 2:3]) @ K[:2, :2].T + K[:2, 2]


def test_wrong_image_size_rejected_with_clear_message() -> None:
    cal = _calibration()
    cal.check_fits(640, 480)
    with pytest.raises(CalibrationError, match=r"640x480 frames, camera gives 1280x720.*calibrate"):
        cal.check_fits(1280, 720)


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    _calibration().save(path)
    assert Calibration.load(path) == _calibration()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("{not json", "not a monopick calibration"),
        ("[1, 2, 3]", "not a monopick calibration"),
        ('{"K": [1]}', "not a monopick calibration"),
    ],
)
def test_corrupt_file_raises(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        Calibration.load(path)


def test_bad_numbers_and_missing_file_raise(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no calibration"):
        Calibration.load(tmp_path / "absent.json")
    path = tmp_path / "short.json"
    _calibration(K=[1.0, 2.0, 3.0, 4.0, 5.0]).save(path)
    with pytest.raises(CalibrationError, match="K must be a list of 9"):
        Calibration.load(path)
    _calibration(version=99).save(path)
    with pytest.raises(CalibrationError, match="version 99"):
        Calibration.load(path)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"K": ["800"] * 9}, "K must hold finite numbers"),
        ({"K": [0.0] * 9}, "K is not a camera matrix"),
        ({"dist": [float("nan")]}, "dist must hold finite numbers"),
        ({"table_z": float("nan")}, "table_z must be a finite number"),
        ({"width": "640"}, "width must be a positive integer"),
        ({"T_flange_camera": [2.0] * 16}, "T_flange_camera does not hold a rotation"),
    ],
)
def test_each_bad_field_is_named(tmp_path: Path, changes: dict[str, object], match: str) -> None:
    path = tmp_path / "cal.json"
    data = dataclasses.asdict(_calibration())
    data.update(changes)
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=match):
        Calibration.load(path)


def test_orient_corners_flips_a_reversed_list() -> None:
    cfg = CellConfig()
    target = board(cfg)
    K = intrinsics(640, 480, 50.0, 2)
    centre = np.asarray(target.centre)
    T = look_at(centre + np.array([0.12, 0.05, 0.25]), centre)
    nominal = _projected(T, K, np.asarray(target.corners))
    cols, rows = target.pattern
    # OpenCV hands the corners over in the other handedness (board seen from its front)
    found = nominal.reshape(rows, cols, 2)[::-1].reshape(-1, 2)
    assert np.array_equal(orient_corners(found, target, T, K), found)
    flipped = orient_corners(found[::-1].copy(), target, T, K)
    assert np.allclose(flipped, found)
    assert planar_residual_px(found, target.pattern) < 1e-3
    dragged = found.copy()
    dragged[5] += 3.0
    assert planar_residual_px(dragged, target.pattern) > 1.0


def test_view_rules_use_only_whole_flat_boards() -> None:
    target = board(CellConfig())
    K = intrinsics(640, 480, 50.0, 2)
    centre = np.asarray(target.centre)
    T = look_at(centre + np.array([0.10, -0.08, 0.25]), centre)
    found = _projected(T, K, np.asarray(target.corners))
    assert judge_view(found, target.pattern) == "used"
    assert judge_view(None, target.pattern) == "unseen"
    dragged = found.copy()
    dragged[7] += 2.5  # a shadow edge pulled one corner off the flat board
    assert judge_view(dragged, target.pattern) == "rejected"


def test_view_collection_tries_four_candidates_per_view_and_needs_min_views() -> None:
    views = plan_views(CellConfig(), 3)
    assert len(views.candidates) == 12 and len(views.candidates[0]) == 7
    blank = np.zeros((48, 64), np.float32)
    while not views.done:
        if views.tried % 2:
            views.skip()
        else:
            assert views.add(blank, np.eye(4)) == "unseen"
    assert views.tried == 12  # no good view: every candidate was tried
    assert views.tally == {"unreachable": 6, "unseen": 6, "rejected": 0}
    with pytest.raises(CalibrationError, match=f"only 0 views.*need {MIN_VIEWS}"):
        views.solve()


def test_calibration_path_is_config_or_state_dir(tmp_path: Path) -> None:
    cfg = CellConfig()
    assert calibration_path(cfg).name == "calibration.json"
    cfg.perception.calibration_path = str(tmp_path / "cal.json")
    assert calibration_path(cfg) == tmp_path / "cal.json"
