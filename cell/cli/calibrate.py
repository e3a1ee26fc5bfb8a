"""`cell calibrate`: the controller's Calibrate subtree, ticked on its own until it ends.

There is one implementation of calibration: the cell controller and this command run
the same cancellable stages (trees/calibrate.py). The command owns only what the
controller owns for its tree: the session, a bounded tick loop that pauses while the
e-stop is engaged, and Ctrl-C, which stops the tree where it is.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import py_trees
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.client import wait_alive
from cell.bus.session import open_session
from cell.config import CellConfig
from cell.vision.calibration import Calibration, CalibrationError, calibration_path
from trees import board
from trees.bus_action import Context
from trees.calibrate import RESULT, Calibrate

logger = logging.getLogger(__name__)

RUN_LIMIT_S = 1800.0  # the whole run, a bound over the stages' own timeouts
EXIT_INTERRUPTED = 130


class _Estop:
    """Whether robot/state reports the e-stop engaged (the controller reads it the same way)."""

    def __init__(self, session: zenoh.Session, cfg: CellConfig) -> None:
        self.engaged = threading.Event()
        self._sub = session.declare_subscriber(
            keys.key(cfg.cell.id, keys.ROBOT_STATE), self._on_state
        )

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            mode = json.loads(sample.payload.to_bytes()).get("mode")
        except (ValueError, AttributeError):
            return
        if mode == "estop":
            self.engaged.set()
        else:
            self.engaged.clear()

    def close(self) -> None:
        """Undeclare the subscriber."""
        self._sub.undeclare()


def run_calibration(
    session: zenoh.Session,
    cfg: CellConfig,
    views: int = 30,
    path: Path | None = None,
    limit_s: float = RUN_LIMIT_S,
) -> Calibration:
    """Calibrate with the robot and save to `path` (default: the cell's calibration file).

    Raises CalibrationError when the subtree fails or the run passes `limit_s`; on
    KeyboardInterrupt the tree is stopped first (nothing more is sent) and it propagates.
    """
    tree = py_trees.trees.BehaviourTree(Calibrate("Calibrate", views, path, reuse=False))
    tree.setup(timeout=30.0, context=Context(session, cfg))
    bb = py_trees.blackboard.Client(name="cell-calibrate")
    board.register(bb, reads=(RESULT, board.ERROR))
    estop = _Estop(session, cfg)
    period = 1.0 / cfg.tree.tick_hz
    deadline = time.monotonic() + limit_s
    try:
        while tree.root.status not in (Status.SUCCESS, Status.FAILURE):
            if time.monotonic() > deadline:
                raise CalibrationError(f"calibration did not finish within {limit_s:.0f} s")
            if not estop.engaged.is_set():
                tree.tick()
            time.sleep(period)
    finally:
        estop.close()
        if tree.root.status == Status.RUNNING:
            tree.interrupt()
            tree.root.stop(Status.INVALID)  # a request in flight is dropped, none is sent
    if tree.root.status == Status.FAILURE:
        error = board.ERROR.get(bb, None)
        why = f"{error.stage}: {error.code}: {error.message}" if error else "unknown"
        raise CalibrationError(f"calibration failed at {why}")
    return RESULT.read(bb)


def main(cfg: CellConfig, out: str | None = None, views: int = 30) -> int:
    """Calibrate the cell's camera over the bus and save the result."""
    path = Path(out) if out else calibration_path(cfg)
    with open_session(cfg.bus, listen=False, role="control") as session:
        if not wait_alive(session, keys.alive(cfg.cell.id, "driver"), timeout=30):
            logger.error("no robot driver on the bus (cell/%s/alive/driver)", cfg.cell.id)
            return 1
        try:
            run_calibration(session, cfg, views, path)
        except CalibrationError as exc:
            logger.error("%s", exc)
            return 1
        except KeyboardInterrupt:
            logger.warning("calibration interrupted: nothing saved, no further move sent")
            return EXIT_INTERRUPTED
    return 0
