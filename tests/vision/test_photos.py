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


def _pose(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    """A pose 0.45 m from `centre`, up to 25 degrees off the vertical, its z axis looking at
    `centre` and turned about it at random (a camera orbiting a board)."""
    tilt = rng.uniform(0.05, 0.45)
    azimuth, roll = rng.uniform(-np.pi, np.pi, 2)
    eye = centre + 0.45 * np.array([np.sin(tilt) * np.cos(azimuth),
                                    np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    z = (centre - eye) / np.linalg.norm(centre - eye)
    x = np.cross(z, [np.cos(roll), np.sin(roll), 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, np.cross(z, x), z]
    T[:3, 3] = eye
    return T


def test_hand_eye_recovers_the_mount_by_each_method() -> None:
    """Synthetic eye-in-hand views of a board on the table: Tsai, Park and Daniilidis each
    give the camera's mount on the flange back within a millimetre and a tenth of a degree."""
    from cell.vision.photos import hand_eye

    rng = np.random.default_rng(3)
    T_fc = np.eye(4)
    T_fc[:3, :3] = cv2.Rodrigues(np.array([0.02, 0.03, 1.57]))[0]
    T_fc[:3, 3] = [-0.075, 0.0, 0.035]
    T_wb = np.eye(4)
    T_wb[:3, 3] = [0.1, -0.05, 0.0]
    flanges = [_pose(rng, T_wb[:3, 3]) for _ in range(15)]
    boards = []
    for T_wf in flanges:
        T_cb = np.linalg.inv(T_wf @ T_fc) @ T_wb
        T_cb[:3, 3] += rng.normal(0, 0.0002, 3)  # the board's pose as a camera sees it
        boards.append(T_cb)
    results = hand_eye(boards, flanges, pattern_points("chessboard", (9, 6), 0.025))
    assert [r.method for r in results] == ["tsai", "park", "daniilidis"]
    for r in results:
        T = np.asarray(r.T_flange_camera).reshape(4, 4)
        assert np.linalg.norm(T[:3, 3] - T_fc[:3, 3]) < 0.001, r
        turn = np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3] @ T_fc[:3, :3].T)[0]))
        assert turn < 0.1, r
        assert r.residual_mm < 1.0 and abs(r.table_z) < 0.001, r
    with pytest.raises(CalibrationError, match="got 2 poses for 3 views"):
        hand_eye(boards[:3], flanges[:2], pattern_points("chessboard", (9, 6), 0.025))


def _chessboard_photos(folder: Path, K: np.ndarray, T_fc: np.ndarray, T_wb: np.ndarray,
                       n: int) -> dict[str, list[float]]:
    """Photos of a 9x6 (inner corners) chessboard of 25 mm squares, drawn by the homography
    of each flange pose with a pinhole camera K mounted at T_fc; returns their poses."""
    square_px, squares = 40, (10, 7)
    board = np.zeros((squares[1] * square_px, squares[0] * square_px), np.uint8)
    for i in range(squares[1]):
        for j in range(squares[0]):
            if (i + j) % 2 == 0:
                board[i * square_px:(i + 1) * square_px, j * square_px:(j + 1) * square_px] = 255
    board = cv2.copyMakeBorder(board, square_px, square_px, square_px, square_px,
                               cv2.BORDER_CONSTANT, value=255)
    # texture pixel (u, v) -> board point in metres, its origin at the first inner corner
    m_per_px = 0.025 / square_px
    S = np.array([[m_per_px, 0, -2 * square_px * m_per_px],
                  [0, m_per_px, -2 * square_px * m_per_px], [0, 0, 1]])
    rng = np.random.default_rng(7)
    poses = {}
    for k in range(n):
        T_wc = _pose(rng, T_wb[:3, 3] + [0.1125, 0.0625, 0])  # the camera over the board
        T_wf = T_wc @ np.linalg.inv(T_fc)
        T_cb = np.linalg.inv(T_wc) @ T_wb
        H = K @ np.c_[T_cb[:3, 0], T_cb[:3, 1], T_cb[:3, 3]] @ S
        photo = cv2.warpPerspective(board, H, (640, 480), flags=cv2.INTER_AREA,
                                    borderValue=200)
        name = f"view{k:02d}.png"
        cv2.imwrite(str(folder / name), cv2.GaussianBlur(photo, (3, 3), 0.6))
        poses[name] = T_wf.ravel().tolist()
    return poses


def test_photos_with_robot_poses_give_the_workers_calibration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Chessboard photos drawn with a known camera and mount: `--robot-poses` recovers both
    and writes the calibration file the perception worker loads; a pose file that does not
    match the photos is a one-line error and writes nothing."""
    import json

    from cell.cli import main
    from cell.vision.calibration import Calibration

    K = np.array([[560.0, 0, 322.0], [0, 560.0, 238.0], [0, 0, 1]])
    T_fc = np.eye(4)
    T_fc[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.03, 1.5708]))[0]
    T_fc[:3, 3] = [-0.075, 0.0, 0.035]
    T_wb = np.eye(4)
    T_wb[:3, 3] = [0.0, 0.0, 0.002]
    photos = tmp_path / "photos"
    photos.mkdir()
    poses = _chessboard_photos(photos, K, T_fc, T_wb, 14)
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    out = tmp_path / "calibration.json"
    args = ["calibrate", "--images", str(photos), "--pattern", "chessboard", "--grid", "9x6",
            "--spacing", "0.025", "--robot-poses", str(tmp_path / "poses.json"), "--out",
            str(out)]
    assert main(args) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert all(f"hand-eye {m}" in text for m in ("tsai", "park", "daniilidis"))
    cal = Calibration.load(out)
    assert np.allclose(np.asarray(cal.K).reshape(3, 3), K, atol=2.0), cal.K
    T = np.asarray(cal.T_flange_camera).reshape(4, 4)
    assert np.linalg.norm(T[:3, 3] - T_fc[:3, 3]) < 0.002, T
    assert abs(cal.table_z - 0.002) < 0.001 and cal.hand_eye_residual_mm < 2.0, cal
    del poses["view03.png"]
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    out.unlink()
    assert main(args) == 2 and not out.exists()
    assert "13 poses for 14 photos" in capsys.readouterr().err
