"""The sim's true camera as a calibration file (the perception worker's), from config alone."""

from __future__ import annotations

from pathlib import Path

from cell.config import load_config
from cell.vision.calibration import Calibration
from drivers.bullet.kuka_model import mount_transform
from sim.render import intrinsics


def config_calibration(path: Path, *sets: str) -> Path:
    """A calibration file of the sim's true camera from its config alone (no bus, no world).

    What `cell calibrate` would find with no error: for tests and benchmarks that need a
    calibrated cell without spending a calibration run on it.
    """
    cfg = load_config(None, sets)
    cam = cfg.camera
    K = intrinsics(cam.width, cam.height, cam.fov_deg, cam.supersample)
    Calibration(K=K.reshape(-1).tolist(), dist=[0.0] * 5, width=cam.width, height=cam.height,
                T_flange_camera=mount_transform(cfg).reshape(-1).tolist(), table_z=0.0,
                rms_px=0.0, views=0, hand_eye_residual_mm=0.0, date="sim config").save(path)
    return path
