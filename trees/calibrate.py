"""Calibrate: load a calibration that fits the camera, or run one with the robot."""

from __future__ import annotations

import logging
import threading
from typing import Any

import py_trees
from py_trees.common import Access, Status

from cell.vision.calibration import Calibration, CalibrationError

logger = logging.getLogger(__name__)


class Calibrate(py_trees.behaviour.Behaviour):
    """SUCCESS once a valid calibration file exists; runs `cell calibrate` in a thread if not."""

    def __init__(self, name: str = "Calibrate") -> None:
        super().__init__(name)
        self.ctx: Any = None
        self.bb = self.attach_blackboard_client(name=name)
        for key in ("/errors/code", "/errors/message", "/errors/stage", "/cell/calibration"):
            self.bb.register_key(key, access=Access.WRITE)
        self._thread: threading.Thread | None = None
        self._result: Calibration | Exception | None = None

    def setup(self, **kwargs: Any) -> None:
        """Receive the bus context; fail loudly without it."""
        self.ctx = kwargs.get("context")
        if self.ctx is None:
            raise KeyError(f"{self.name}: setup() needs context=Context(session, cfg)")

    def initialise(self) -> None:
        """Use the saved calibration if it fits, else start calibrating."""
        from cell.workers.perception import calibration_path

        self._result = None
        path = calibration_path(self.ctx.cfg)
        try:
            cal = Calibration.load(path)
            cal.check_fits(self.ctx.cfg.camera.width, self.ctx.cfg.camera.height)
            self._result = cal
            self.feedback_message = f"loaded {path} (rms {cal.rms_px:.3f} px)"
            return
        except CalibrationError as exc:
            logger.info("calibrating: %s", exc)
        self._thread = threading.Thread(target=self._run, args=(path,), daemon=True)
        self._thread.start()
        self.feedback_message = "calibrating with the checkerboard"

    def _run(self, path: Any) -> None:
        from cell.calibrate import run_calibration

        try:
            cal = run_calibration(self.ctx.session, self.ctx.cfg)
            cal.save(path)
            self._result = cal
        except Exception as exc:  # the thread reports; update() turns it into FAILURE
            self._result = exc

    def update(self) -> Status:
        """Poll the calibration."""
        if self._result is None:
            return Status.RUNNING
        if isinstance(self._result, Exception):
            self.bb.set("/errors/code", "calibration_failed")
            self.bb.set("/errors/message", str(self._result))
            self.bb.set("/errors/stage", self.name)
            self.feedback_message = f"calibration failed: {self._result}"
            return Status.FAILURE
        self.bb.set(
            "/cell/calibration", {"rms_px": self._result.rms_px, "views": self._result.views}
        )
        return Status.SUCCESS
