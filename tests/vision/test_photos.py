"""Calibration from real photos (`../shared/data/calib-acircles-4x11`, copied here)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cell.vision.calibration import CalibrationError
from cell.vision.photos import (
    PhotoCalibration,
    calibrate_photos,
    find_pattern,
    image_files,
    pattern_points,
    straightness_px,
)

PHOTOS = Path(__file__).parent / "data" / "calib-acircles-4x11"
GRID = (4, 11)
SPACING = 0.02


@pytest.fixture(scope="module")
def real() -> PhotoCalibration:
    return calibrate_photos(image_files(PHOTOS), "acircles", GRID, SPACING)


def test_the_real_lens_is_calibrated_from_its_photos(real: PhotoCalibration) -> None:
    cal = real
    assert cal.used >= 24 and len(cal.views) == 25
    assert cal.rms_px < 0.2
    K = np.asarray(cal.K).reshape(3, 3)
    assert abs(K[0, 0] / K[1, 1] - 1) < 0.01
    w, h = cal.width, cal.height
    assert (w, h) == (640, 512)
    assert np.hypot(K[0, 2] - w / 2, K[1, 2] - h / 2) < 20
    assert all(v.error_px is not None and v.error_px < 0.5
               for v in cal.views if v.found)
    assert all(s > 0 for s in cal.std_fx_fy_cx_cy)
    assert 0 < cal.coverage <= 1


def test_undistorting_the_photos_straightens_the_grid_lines(real: PhotoCalibration) -> None:
    K = np.asarray(real.K).reshape(3, 3)
    dist = np.asarray(real.dist)
    before, after = [], []
    for path in image_files(PHOTOS):
        pts = find_pattern(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), "acircles", GRID)
        if pts is None:
            continue
        straight = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
        before.append(straightness_px(pts, "acircles", GRID))
        after.append(straightness_px(straight, "acircles", GRID))
    # the lens bends the lines by a few hundredths of a pixel over the pattern, about as
    # much as the circle centres' own noise: undistorted, what is left is that noise
    # measured: 0.0222 -> 0.0189 px (19 of the 25 views straighter)
    assert np.mean(after) < 0.9 * np.mean(before), (np.mean(before), np.mean(after))


def test_the_asymmetric_grid_points_follow_opencvs_convention() -> None:
    pts = pattern_points("acircles", (4, 11), 0.02)
    assert pts.shape == (44, 3)
    assert pts[1].tolist() == pytest.approx([0.04, 0.0, 0.0])  # row 0, column 1
    assert pts[4].tolist() == pytest.approx([0.02, 0.02, 0.0])  # row 1 is shifted by one


def test_bad_folders_and_patterns_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no photos"):
        image_files(tmp_path)
    with pytest.raises(CalibrationError, match="not a folder"):
        image_files(tmp_path / "none")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((100, 120), 128, np.uint8))
    with pytest.raises(CalibrationError, match=r"found in 0 of 1 photos"):
        calibrate_photos([blank], "chessboard", (9, 6), 0.025)
    with pytest.raises(CalibrationError, match="--pattern"):
        calibrate_photos([blank], "dots", (9, 6), 0.025)


def test_cell_calibrate_from_photos_writes_the_intrinsics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cell.cli import main

    out = tmp_path / "intrinsics.json"
    args = ["calibrate", "--images", str(PHOTOS), "--pattern", "acircles", "--grid", "4x11",
            "--spacing", "0.02", "--out", str(out)]
    assert main(args) == 0
    import json

    written = json.loads(out.read_text())
    assert (written["width"], written["height"]) == (640, 512) and written["rms_px"] < 0.2
    assert "25 of 25 views" in capsys.readouterr().out
    bad = ["calibrate", "--images", str(tmp_path), "--out", str(tmp_path / "never.json")]
    assert main(bad) == 2 and not (tmp_path / "never.json").exists()
    assert "no photos" in capsys.readouterr().err
