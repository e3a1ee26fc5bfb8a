"""`cell calibrate`: the controller's Calibrate subtree, ticked on its own until it ends.

There is one implementation of calibration: the cell controller and this command run
the same cancellable stages (trees/calibrate.py). The command owns only what the
controller owns for its tree: the session, a bounded tick loop that pauses while the
e-stop is engaged, and Ctrl-C, which stops the tree where it is.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np
import py_trees
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.client import wait_alive
from cell.bus.session import open_session
from cell.config import CellConfig
from cell.vision.calibration import Calibration, CalibrationError, calibration_path, is_rigid
from trees import board
from trees.bus_action import Context
from trees.calibrate import RESULT, Calibrate

logger = logging.getLogger(__name__)

RUN_LIMIT_S = 1800.0  # the whole run, a bound over the stages' own timeouts
EXIT_INTERRUPTED = 130
EXIT_BAD_INPUT = 2  # a photo folder or pattern that cannot be used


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


def _grid(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if not sep or not cols.isdigit() or not rows.isdigit():
        raise CalibrationError(f"--grid {text!r}: expected COLSxROWS, e.g. 9x6")
    return int(cols), int(rows)


def _robot_poses(path: str, photos: list[str]) -> dict[str, np.ndarray]:
    """`--robot-poses FILE`: {"photo file name": [16 numbers, T_world_flange row-major]}, one
    per photo of the folder."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"--robot-poses {path}: {exc}") from exc
    if not isinstance(data, dict) or sorted(data) != sorted(photos):
        n = len(data) if isinstance(data, dict) else 0
        raise CalibrationError(f"--robot-poses {path}: {n} poses for {len(photos)} photos: "
                               "give one T_world_flange per photo, by its file name")
    poses = {}
    for name, values in data.items():
        T = np.asarray(values, dtype=float) if isinstance(values, list) else np.zeros(0)
        if T.size != 16 or not np.isfinite(T).all() or not is_rigid(T.reshape(4, 4)):
            raise CalibrationError(f"--robot-poses {path}: {name}: expected 16 numbers of a "
                                   "rigid transform")
        poses[name] = T.reshape(4, 4)
    return poses


def from_photos(images: str, pattern: str, grid: str, spacing: float, out: str | None,
                robot_poses: str | None = None, cfg: CellConfig | None = None) -> int:
    """`cell calibrate --images DIR`: Zhang's calibration from photos; prints the report and
    writes the intrinsics (K, distortion, image size and every figure) as JSON. With
    `--robot-poses`, the hand-eye mount too (three methods side by side), and the best one
    as the calibration file the perception worker loads."""
    from cell.vision.calibration import default_state_dir
    from cell.vision.photos import calibrate_photos, hand_eye, image_files, pattern_points

    try:
        files = image_files(Path(images))
        poses = _robot_poses(robot_poses, [f.name for f in files]) if robot_poses else None
        cal = calibrate_photos(files, pattern, _grid(grid), spacing)
        mounts = None
        if poses is not None:
            used = [v.file for v in cal.views if v.found]
            mounts = hand_eye([np.asarray(cal.board_in_camera[f]).reshape(4, 4) for f in used],
                              [poses[f] for f in used],
                              pattern_points(pattern, _grid(grid), spacing))
    except CalibrationError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for v in cal.views:
        error = f"{v.error_px:.3f} px" if v.error_px is not None else "-"
        print(f"{v.file:24} {'found' if v.found else 'NOT FOUND, left out':20} "
              f"error {error:10} sharpness {v.sharpness if v.sharpness is not None else '-'}")
    fx, fy, cx, cy = (cal.K[i] for i in (0, 4, 2, 5))
    sx, sy, scx, scy = cal.std_fx_fy_cx_cy
    print(f"{cal.used} of {len(cal.views)} views, RMS {cal.rms_px:.4f} px, "
          f"{cal.width}x{cal.height}, {cal.cpu_s:.2f} s CPU")
    print(f"fx {fx:.2f} ± {sx:.2f}  fy {fy:.2f} ± {sy:.2f}  cx {cx:.2f} ± {scx:.2f}  "
          f"cy {cy:.2f} ± {scy:.2f}")
    print("distortion k1 k2 p1 p2 k3: " + " ".join(
        f"{d:.5f} ± {s:.5f}" for d, s in zip(cal.dist, cal.std_dist, strict=False)))
    print(f"coverage: the pattern was in {100 * cal.coverage:.0f} % of the image")
    if not all(cal.corners_covered):
        print("warning: no view put the pattern in the image's "
              + ", ".join(n for n, c in zip(("top left", "top right", "bottom left",
                                             "bottom right"), cal.corners_covered,
                                            strict=True) if not c)
              + " corner: the distortion there is extrapolated; add views there")
    if mounts is not None:
        for m in mounts:
            xyz = np.asarray(m.T_flange_camera).reshape(4, 4)[:3, 3] * 1000
            print(f"hand-eye {m.method:11} residual {m.residual_mm:.2f} mm  camera at "
                  f"[{xyz[0]:.1f}, {xyz[1]:.1f}, {xyz[2]:.1f}] mm on the flange, "
                  f"table z {m.table_z * 1000:.1f} mm")
        best = min(mounts, key=lambda m: m.residual_mm)
        full = Calibration(K=cal.K, dist=cal.dist, width=cal.width, height=cal.height,
                           T_flange_camera=best.T_flange_camera, table_z=best.table_z,
                           rms_px=cal.rms_px, views=cal.used,
                           hand_eye_residual_mm=best.residual_mm,
                           date=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"))
        path = Path(out) if out else calibration_path(cfg) if cfg else Path("calibration.json")
        full.save(path)
        print(f"wrote {path} (hand-eye by {best.method}): the perception worker's calibration")
        return 0
    path = Path(out) if out else default_state_dir() / "intrinsics.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cal.to_json(), indent=2))
    print(f"wrote {path}")
    return 0
