"""`cell train`: render isolated-pellet crops in the sim and fit the PCA+SVR orientation model.

Training data is made offline from the simulator's ground truth (the labels are the true
axis angles in the image), like the paper's set of 1.5K pellet images. The same seed
gives the same crops and the same model.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.geometry import yaw_to_image_angle
from cell.vision.learned import crop_features, fit
from cell.vision.pipeline import segment_frame
from cell.vision.pose import PelletSpec, blob_axis

logger = logging.getLogger(__name__)

PER_FRAME = 8


def _grid_positions(rng: np.random.Generator, half: float, count: int) -> list[np.ndarray]:
    cells = [(i, j) for i in range(3) for j in range(3)]
    rng.shuffle(cells)
    step = 2 * half / 3
    return [
        np.array(
            [
                -half + step * (i + 0.5) + rng.uniform(-0.2, 0.2) * step,
                -half + step * (j + 0.5) + rng.uniform(-0.2, 0.2) * step,
            ]
        )
        for i, j in cells[:count]
    ]


def make_dataset(cfg: CellConfig, crops: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Crops (N, CROP²) and image axis angles (N,) of isolated sleeping pellets."""
    from sim.render import capture_pose, intrinsics
    from sim.world import World

    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    world = World(cfg)
    rng = np.random.default_rng(seed)
    K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg, cfg.camera.supersample)
    T0 = capture_pose(cfg)
    feats: list[np.ndarray] = []
    angles: list[float] = []
    frame = 0
    try:
        while len(feats) < crops:
            world.reset(seed=seed * 100_000 + frame, pellets=0)
            bodies = []
            half = cfg.layout.pick_area_size / 2 - 0.03
            for xy in _grid_positions(rng, half, PER_FRAME):
                s = 1 + rng.uniform(-cfg.sim.size_spread, cfg.sim.size_spread)
                yaw = rng.uniform(0, math.pi)
                quat = _lying_quat(yaw)
                d, L = spec.diameter * s, spec.length * s
                bodies.append(world.add_pellet([xy[0], xy[1], d / 2 + 0.001], quat, d, L))
            world.settle(0.5)
            T = T0.copy()
            T[:3, 3] += np.r_[rng.uniform(-0.02, 0.02, 2), rng.uniform(-0.02, 0.02)]
            cam = CameraModel(K, np.zeros(5), T)
            rgb = world.render(T, frame_index=frame)
            result = segment_frame(rgb, cam, spec)
            f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
            truth = [world.pellet_pose(b) for b in bodies]
            for region in result.regions:
                if region.cluster:
                    continue
                centroid = blob_axis(region.mask)[0]
                c_img = centroid + region.bbox[:2]
                ground = cam.pixel_to_plane(c_img[None], spec.diameter / 2)[0]
                k = int(np.argmin([np.linalg.norm(p[:2] - ground[:2]) for p, _ in truth]))
                pos, true_quat = truth[k]
                if np.linalg.norm(pos[:2] - ground[:2]) > 0.01:
                    continue
                axis = _axis(true_quat)
                feats.append(crop_features(region.mask, centroid, spec.length * f_px))
                angles.append(yaw_to_image_angle(cam, pos, math.atan2(axis[1], axis[0])))
            frame += 1
    finally:
        world.close()
    return np.array(feats[:crops]), np.array(angles[:crops])


def _lying_quat(yaw: float) -> list[float]:
    import pybullet as p

    return list(p.getQuaternionFromEuler([0.0, math.pi / 2, yaw]))


def _axis(quat: np.ndarray) -> np.ndarray:
    x, y, z, w = quat
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def train(cfg: CellConfig, out: Path, crops: int = 1500, seed: int = 0) -> dict[str, float]:
    """Make the data set, fit, report the held-out error and save the model."""
    X, theta = make_dataset(cfg, int(crops * 1.2), seed)
    n_train = int(len(X) / 1.2)
    model = fit(X[:n_train], theta[:n_train], seed=seed)
    pred = model.predict(X[n_train:])
    err = np.abs(pred - theta[n_train:]) % math.pi
    err = np.degrees(np.minimum(err, math.pi - err))
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    report = {
        "crops": float(n_train),
        "held_out": float(len(err)),
        "held_out_mean_deg": float(err.mean()),
        "held_out_p95_deg": float(np.percentile(err, 95)),
    }
    logger.info("orientation model -> %s: %s", out, report)
    return report


def main(cfg: CellConfig, out: str | None, crops: int, seed: int) -> int:
    """Entry point of `cell train`."""
    from cell.workers.perception import PACKAGED_MODEL

    report = train(cfg, Path(out) if out else PACKAGED_MODEL, crops, seed)
    print(", ".join(f"{k} {v:.3f}" for k, v in report.items()))
    return 0
