"""The Calibrate subtree against the fake driver and camera: reuse, the view loop, halting.

The fake camera's frames are tiny and blank, so no view ever shows the board: a run
always ends with too few good views. What a good view is, and the solve, are tested in
tests/vision/test_calibration.py and end to end in tests/e2e/test_calibration.py.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import py_trees
import pytest
from py_trees.common import Status

from cell.bus import keys
from cell.cli import calibrate as command
from cell.config import WorkspaceBox
from cell.vision.calibration import Calibration, CalibrationError
from tests.trees.conftest import (
    Answer,
    Bus,
    FakeDriver,
    bb_get,
    flush,
    last_error,
    make_tree,
    tick_until,
    tick_until_done,
)
from trees.bus_action import Context
from trees.calibrate import RESULT, VIEWS, Calibrate


def saved(path: Path, width: int = 640, height: int = 480) -> Calibration:
    """A calibration file for frames of this size."""
    cal = Calibration(
        K=[500.0, 0.0, width / 2, 0.0, 500.0, height / 2, 0.0, 0.0, 1.0], dist=[0.0] * 5,
        width=width, height=height, T_flange_camera=[float(i % 5 == 0) for i in range(16)],
        table_z=0.0, rms_px=0.1, views=30, hand_eye_residual_mm=0.1,
        date="2026-01-01T00:00:00+00:00",
    )
    cal.save(path)
    return cal


def errors(events: list[dict[str, Any]]) -> list[str]:
    """The codes of the error events, in order."""
    return [e["code"] for e in events if e["kind"] == "error"]


def test_a_saved_calibration_that_fits_is_used_without_moving(
    tmp_path: Path, driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    cal = saved(tmp_path / "cal.json")
    ctx.cfg.perception.calibration_path = str(tmp_path / "cal.json")
    tree = make_tree(Calibrate(), ctx)
    tree.tick()
    assert tree.root.status == Status.SUCCESS  # at once: no request was needed
    assert bb_get(RESULT.path) == cal
    assert driver.moves == [] and driver.captures == 0
    assert events == []


def test_too_few_good_views_fails_calibration_failed(
    tmp_path: Path, driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    path = tmp_path / "cal.json"
    saved(path, 1280, 720)  # for another camera: not used
    ctx.cfg.perception.calibration_path = str(path)
    tree = make_tree(Calibrate(views=2), ctx)
    assert tick_until_done(tree, timeout=20.0) == Status.FAILURE
    assert last_error("code") == "calibration_failed"
    assert last_error("stage") == "SolveCalibration"
    assert "only 0 views" in last_error("message")
    views = bb_get(VIEWS.path)
    assert views.tried == 8  # views * 4 candidates, none good
    assert views.tally["unseen"] == driver.captures
    assert driver.captures + views.tally["unreachable"] == 8
    assert driver.moves[-1] == {"joints": list(ctx.cfg.robot.home)}  # home before the solve
    assert errors(events) == ["calibration_failed"]
    assert Calibration.load(path).width == 1280  # nothing saved over it


def test_a_refused_view_is_skipped_and_an_estop_cut_view_is_tried_again(
    tmp_path: Path, driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    ctx.cfg.robot.workspace = WorkspaceBox(min=[-1.0, -1.0, 0.0], max=[1.0, 1.0, 1.0])
    driver.script(
        keys.ROBOT_MOVE, Answer(error="estop"), Answer(error="unreachable", message="no IK")
    )
    tree = make_tree(Calibrate(views=1, path=tmp_path / "cal.json", reuse=False), ctx)
    assert tick_until_done(tree, timeout=20.0) == Status.FAILURE
    moves = driver.moves
    assert moves[0] == moves[1]  # the view the e-stop cut short, again
    assert moves[2] != moves[1]  # the refused one skipped
    assert len(moves) == 2 + 3 + 1  # the first view twice, three more, home
    assert driver.captures == 3
    assert bb_get(VIEWS.path).tally == {"unreachable": 1, "unseen": 3, "rejected": 0}
    assert errors(events) == ["estop", "calibration_failed"]  # a refused view is no error
    assert not (tmp_path / "cal.json").exists()


def test_a_halted_calibration_sends_no_more_requests(
    tmp_path: Path, bus: Bus, driver: FakeDriver, ctx: Context
) -> None:
    driver.script(keys.ROBOT_MOVE, Answer(silent=True))  # the first move is under way
    threads = set(threading.enumerate())
    tree = make_tree(Calibrate(path=tmp_path / "cal.json", reuse=False), ctx)
    tick_until(tree, lambda: len(driver.moves) == 1)
    # halt as the controller does: no more ticks (e-stop), interrupt() (Ctrl-C); the
    # command also stops the tree, which drops the request in flight
    tree.interrupt()
    tree.root.stop(Status.INVALID)
    assert driver.release() == 1  # the move ends
    flush(bus.control, ctx.cfg)  # and its reply has reached the controller
    assert len(driver.moves) == 1 and driver.captures == 0
    assert set(threading.enumerate()) == threads  # nothing runs on behind the tree


def test_the_command_ticks_the_same_subtree_and_stops_it_on_ctrl_c(
    tmp_path: Path, bus: Bus, driver: FakeDriver, ctx: Context, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(CalibrationError, match="SolveCalibration: calibration_failed"):
        command.run_calibration(bus.control, ctx.cfg, views=1, path=tmp_path / "cal.json")
    assert len(driver.moves) == 4 + 1 and driver.captures > 0

    driver.moves.clear()
    driver.script(keys.ROBOT_MOVE, Answer(silent=True))

    def ctrl_c_once_moving(period: float) -> None:
        if driver.moves:
            raise KeyboardInterrupt
        time.sleep(period)

    monkeypatch.setattr(command, "time", SimpleNamespace(monotonic=time.monotonic,
                                                          sleep=ctrl_c_once_moving))
    with pytest.raises(KeyboardInterrupt):
        command.run_calibration(bus.control, ctx.cfg, 1, tmp_path / "cal.json", limit_s=10.0)
    captures = driver.captures
    assert driver.release() == 1
    flush(bus.control, ctx.cfg)
    assert len(driver.moves) == 1 and driver.captures == captures


def test_setup_without_a_context_fails_loudly() -> None:
    tree = py_trees.trees.BehaviourTree(Calibrate())
    with pytest.raises(KeyError, match="context"):
        tree.setup(timeout=1.0)
