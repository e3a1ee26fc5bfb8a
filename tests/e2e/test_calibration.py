"""Calibration acceptance: the Calibrate subtree and `cell calibrate` on `cell sim`, by truth."""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.bus.client import request_json
from cell.cli.calibrate import run_calibration
from cell.config import load_config
from cell.vision.calibration import Calibration
from tests.e2e.conftest import ROOT, Cell, start_cell, stop_cell

pytestmark = pytest.mark.e2e
logger = logging.getLogger(__name__)


@pytest.fixture(scope="module")
def board_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    """`cell sim` with no pellets: the robot and the checkerboard only."""
    cell = start_cell(tmp_path_factory.mktemp("calib"), "sim", "sim.pellets=0", cell_id="calib")
    yield cell
    stop_cell(cell)


@pytest.fixture(scope="module")
def truth(board_cell: Cell) -> dict[str, Any]:
    """The sim's true camera intrinsics and mount."""
    return request_json(board_cell.session, board_cell.key("sim/truth"), {})


@pytest.fixture(scope="module")
def calibration(board_cell: Cell, tmp_path_factory: pytest.TempPathFactory) -> Calibration:
    """One calibration run over the bus (30 views), shared by the checks below."""
    cfg = load_config(sets=[f"cell.id={json.dumps(board_cell.cell_id)}"])
    out = tmp_path_factory.mktemp("calibration") / "calibration.json"
    cal = run_calibration(board_cell.session, cfg, views=30, path=out)
    assert Calibration.load(out) == cal  # the subtree saved what it solved
    return cal


def _figures(cal: Calibration, truth: dict[str, Any]) -> dict[str, float]:
    """Errors of a calibration against the sim's truth."""
    K = np.asarray(cal.K).reshape(3, 3)
    K_true = np.asarray(truth["camera"]["K"]).reshape(3, 3)
    T = np.asarray(cal.T_flange_camera).reshape(4, 4)
    T_true = np.asarray(truth["mount"]["T_flange_camera"]).reshape(4, 4)
    dR = T_true[:3, :3].T @ T[:3, :3]
    angle = math.degrees(math.acos(float(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return {
        "fx_pct": 100 * abs(K[0, 0] / K_true[0, 0] - 1),
        "fy_pct": 100 * abs(K[1, 1] / K_true[1, 1] - 1),
        "pp_px": float(np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2])),
        "rms_px": cal.rms_px,
        "hand_eye_mm": 1000 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
        "hand_eye_deg": angle,
        "table_z_mm": 1000 * abs(cal.table_z),
    }


def test_calibration_matches_truth(calibration: Calibration, truth: dict[str, Any]) -> None:
    fig = _figures(calibration, truth)
    logger.info("calibration vs truth: %s", {k: round(v, 4) for k, v in fig.items()})
    assert calibration.views == 30
    assert (calibration.width, calibration.height) == (640, 480)
    assert fig["fx_pct"] <= 0.5 and fig["fy_pct"] <= 0.5, fig
    assert fig["pp_px"] <= 2.0, fig
    assert fig["rms_px"] <= 0.5, fig
    assert fig["hand_eye_mm"] <= 2.0, fig
    assert fig["hand_eye_deg"] <= 0.5, fig
    assert fig["table_z_mm"] <= 1.0, fig


def test_calibrate_cli_writes_loadable_file(board_cell: Cell, tmp_path: Path) -> None:
    out = tmp_path / "calibration.json"
    args = [
        sys.executable, "-m", "cell.cli", "calibrate", "--out", str(out), "--views", "15",
        "--set", f"cell.id={json.dumps(board_cell.cell_id)}",
        "--set", f"bus.connect=[{json.dumps(board_cell.endpoint)}]",
        "--set", "bus.listen=[]",
    ]
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    cal = Calibration.load(out)
    assert cal.views == 15
    cal.check_fits(640, 480)
    assert cal.rms_px <= 0.5
