"""Segmentation and pose time of the default pipeline on the same seeded 10-pellet frames.

Run it from two checkouts one after the other, several times in turn, to compare their
latency on one machine in one sitting (the perception bench's figure moves with the load):

    PYTHONPATH=$PWD .venv/bin/python tests/vision/frame_latency.py [--scenes 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from cell.bench.perception import _fresh, single_threaded
from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.pipeline import pose_regions, segment_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import load_model
from sim.render import capture_pose
from sim.world import World


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cfg = CellConfig()
    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    model, T = load_model(cfg), capture_pose(cfg)
    seg_ms, pose_ms = [], []
    with single_threaded(), World(cfg) as world:
        frames = []
        for seed in range(args.scenes):
            world.reset(seed, 10)
            frames.append(world.render_debug(T, frame_index=0))
        for _ in range(args.repeat):
            for f in frames:
                cam = CameraModel(f.K, np.zeros(5), f.T_world_camera)
                t0 = time.perf_counter()
                seg = segment_frame(f.rgb, cam, spec, cfg.perception.segmentation)
                t1 = time.perf_counter()
                pose_regions(f.rgb, _fresh(seg), cam, spec, cfg.perception.isolated,
                             model, cfg.perception.cluster)
                t2 = time.perf_counter()
                seg_ms.append((t1 - t0) * 1e3)
                pose_ms.append((t2 - t1) * 1e3)
    print(f"segment {statistics.median(seg_ms):.1f} ms, pose {statistics.median(pose_ms):.1f} ms "
          f"(medians of {len(seg_ms)} frames)")


if __name__ == "__main__":
    main()
