"""Calibrate: the saved calibration if it fits the camera, else views of the board and a solve.

Calibration is the tree's first stage and its longest without a pellet: up to a hundred
moves and captures. It is built from the same cancellable bus stages as the pick cycle (a
move, a capture and a pure check per view) because a blocking procedure cannot be halted:
on the e-stop the controller stops ticking and the move it cut short is tried again after
release; on Ctrl-C nothing is left running that could send another request. What a view
must show and how the views become a calibration are pure (`cell.vision.calibration`);
`cell calibrate` ticks this same subtree on its own.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import py_trees
from py_trees.blackboard import Client
from py_trees.common import Status

from cell.vision.calibration import (
    Calibration,
    CalibrationError,
    ViewCollection,
    calibration_path,
    plan_views,
)
from cell.vision.segmentation import to_gray
from trees import board
from trees.board import Key
from trees.bus_action import Context, Failure
from trees.common import Compute, view
from trees.motion import Moves, Target
from trees.perceive import Capture

logger = logging.getLogger(__name__)

VIEWS: Key[ViewCollection] = Key("/calibration/views")  # this run's candidates and good views
RESULT: Key[Calibration] = Key("/calibration/result")  # the calibration in use, loaded or solved

# failures of a view's move that are not the view's fault: the bus or the tree is broken
FATAL = frozenset({"no_reply", "timeout", "reply_error", "no_target"})
AGAIN = frozenset({"estop"})  # cut short by the e-stop: the same view again after release


def _refused(code: str) -> bool:
    """The driver answered that it cannot make this move (the view is out of reach)."""
    return code not in FATAL and code not in AGAIN


class LoadCalibration(py_trees.behaviour.Behaviour):
    """SUCCESS at once with a saved calibration that fits the camera; FAILURE if there is none."""

    def __init__(self, name: str, path: Path | None = None) -> None:
        super().__init__(name)
        self.path = path
        self.ctx: Context | None = None
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, writes=(RESULT,))

    def setup(self, **kwargs: Any) -> None:
        """Receive the bus context; fail loudly without it."""
        self.ctx = _context(self.name, kwargs)

    def update(self) -> Status:
        """Load and check the file (a branch choice: no calibration is not an error)."""
        assert self.ctx is not None, f"{self.name}: setup() was not called"
        cfg = self.ctx.cfg
        path = self.path or calibration_path(cfg)
        try:
            cal = Calibration.load(path)
            cal.check_fits(cfg.camera.width, cfg.camera.height)
        except CalibrationError as exc:
            self.feedback_message = f"calibrating: {exc}"
            logger.info("calibrating: %s", exc)
            return Status.FAILURE
        RESULT.write(self.bb, cal)
        self.feedback_message = f"loaded {path} (rms {cal.rms_px:.3f} px)"
        return Status.SUCCESS


class ViewMove(Moves):
    """The move to the candidate view; a move the arm refuses skips the view, it is no error."""

    def __init__(self, name: str) -> None:
        super().__init__(name, _view_target, reads=(VIEWS,))

    def reports(self, failure: Failure) -> bool:
        """A refusal is no error to report: the loop counts it and takes the next view."""
        return not _refused(failure.code)


def _view_target(bb: Client) -> list[Target]:
    return [view(VIEWS.read(bb).current())]


class CollectViews(py_trees.decorators.Decorator):
    """Runs a view's stages (move, capture, check) per candidate until enough views are good.

    `views * 4` candidates are tried in order and the loop ends with `views` good ones or
    none left (the solve judges whether that is enough). A refused move skips its candidate;
    one the e-stop cut short is tried again; any other failure (the bus) fails the loop.
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, views: int,
                 move: str) -> None:
        super().__init__(name=name, child=child)
        self.views = views
        self.move = move
        self.ctx: Context | None = None
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, writes=(VIEWS, board.ERROR))

    def setup(self, **kwargs: Any) -> None:
        """Receive the bus context; fail loudly without it."""
        self.ctx = _context(self.name, kwargs)

    def initialise(self) -> None:
        """A fresh run: the candidate views from the config."""
        assert self.ctx is not None, f"{self.name}: setup() was not called"
        VIEWS.write(self.bb, plan_views(self.ctx.cfg, self.views))

    def update(self) -> Status:
        """After each candidate: the next one, done, or failed."""
        views = VIEWS.read(self.bb)
        status = self.decorated.status
        if status == Status.FAILURE:
            error = board.ERROR.get(self.bb, None)
            if error is None or error.stage != self.move or error.code in FATAL:
                return Status.FAILURE
            board.ERROR.write(self.bb, None)  # handled here: the cycle must not see it
            if _refused(error.code):
                views.skip()
        elif status == Status.RUNNING:
            self.feedback_message = (
                f"view {views.tried + 1}/{len(views.candidates)}: "
                f"{len(views.corners)}/{views.views} good"
            )
            return Status.RUNNING
        if not views.done:
            return Status.RUNNING
        self.feedback_message = views.summary()
        logger.info("calibration views: %s", views.summary())
        return Status.SUCCESS


def _check_view(bb: Client) -> str | None:
    """Judge the captured frame of the current candidate (the views keep what is good)."""
    header = board.HEADER.read(bb)
    frame = board.FRAME.read(bb)
    width, height = int(header["width"]), int(header["height"])
    if len(frame) != width * height * 3:
        return f"bad_frame: {len(frame)} bytes for a {width}x{height} rgb8 frame"
    rgb = np.frombuffer(frame, np.uint8).reshape(height, width, 3)
    T_world_flange = np.asarray(header["T_world_flange"], float).reshape(4, 4)
    VIEWS.read(bb).add(to_gray(rgb), T_world_flange)
    return None


class Calibrate(py_trees.composites.Selector):
    """The saved calibration if it fits, else: each candidate view, home, Zhang + hand-eye, save.

    `path` overrides `perception.calibration_path`; `reuse=False` always calibrates (the
    `cell calibrate` command). The config comes with the context at setup.
    """

    def __init__(self, name: str = "Calibrate", views: int = 30, path: Path | None = None,
                 reuse: bool = True) -> None:
        if views < 1:
            raise ValueError(f"{name}: views must be at least 1, got {views}")
        self.path = path
        self.ctx: Context | None = None
        per_view = py_trees.composites.Sequence(
            "View",
            memory=True,
            children=[
                ViewMove("ToView"),
                Capture("CaptureBoard", view="checkerboard"),
                Compute("CheckView", _check_view, reads=(board.FRAME, board.HEADER),
                        writes=(VIEWS,)),
            ],
        )
        run = py_trees.composites.Sequence(
            "RunCalibration",
            memory=True,
            children=[
                CollectViews("CollectViews", per_view, views, move="ToView"),
                Moves("CalibrationHome", self._home),
                Compute("SolveCalibration", self._solve, reads=(VIEWS,), writes=(RESULT,)),
            ],
        )
        children = [LoadCalibration("LoadCalibration", path), run] if reuse else [run]
        super().__init__(name, memory=True, children=children)

    def setup(self, **kwargs: Any) -> None:
        """Receive the bus context; fail loudly without it."""
        self.ctx = _context(self.name, kwargs)

    def _home(self, bb: Client) -> list[Target]:
        assert self.ctx is not None, f"{self.name}: setup() was not called"
        return [{"joints": list(self.ctx.cfg.robot.home)}]

    def _solve(self, bb: Client) -> str | None:
        """Solve over the good views and save; `calibration_failed` with too few of them."""
        assert self.ctx is not None, f"{self.name}: setup() was not called"
        try:
            cal = VIEWS.read(bb).solve()
        except CalibrationError as exc:
            return f"calibration_failed: {exc}"
        path = self.path or calibration_path(self.ctx.cfg)
        cal.save(path)
        RESULT.write(bb, cal)
        logger.info(
            "saved %s: %d views, rms %.3f px, fx %.1f fy %.1f, hand-eye residual %.2f mm",
            path, cal.views, cal.rms_px, cal.K[0], cal.K[4], cal.hand_eye_residual_mm,
        )
        return None


def _context(name: str, kwargs: dict[str, Any]) -> Context:
    ctx = kwargs.get("context")
    if not isinstance(ctx, Context):
        raise KeyError(f"{name}: setup() needs context=Context(session, cfg)")
    return ctx
