"""The README's detection picture: a seeded sim scene, detected, drawn by `cell.vision.overlay`.

A demo, so it lives with the benchmarks: it renders the simulator, which the vision
library never imports. `python -m cell.bench.overlay --seed 3` writes docs/img/detections.png.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from cell.config import load_config
from cell.vision.camera import CameraModel
from cell.vision.overlay import draw
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from sim.render import capture_pose, intrinsics
from sim.world import World


def main(argv: list[str] | None = None) -> None:
    """Render a seeded scene from the capture pose, detect, and save the overlay PNG."""
    parser = argparse.ArgumentParser(description="Save a frame with its detections drawn on it.")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--pellets", type=int, default=10)
    parser.add_argument("--out", default="docs/img/detections.png")
    args = parser.parse_args(argv)
    cfg = load_config()
    world = World(cfg)
    world.reset(args.seed, args.pellets)
    T = capture_pose(cfg)
    K = intrinsics(cfg.camera.width, cfg.camera.height, cfg.camera.fov_deg, cfg.camera.supersample)
    cam = CameraModel(K, np.zeros(5), T)
    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    rgb = world.render(T)
    result = detect_frame(rgb, cam, spec, cluster=cfg.perception.cluster)
    cv2.imwrite(args.out, draw(rgb, result.regions, result.pellets, cam, spec))
    world.close()


if __name__ == "__main__":
    main()
