"""What perceiving a 10-pellet frame costs the perception worker, in one process (not a test).

With the honest clock the arm waits while `perception/detect` runs, so this time is on the
cell's critical path (issue 10: at most 20 ms a 10-pellet frame). The frames are the
perception bench's (seeded scenes from the capture pose, the renderer's true camera),
rendered once and kept in an .npz so that two versions of the code are timed on the very
same pixels; each frame is detected `--runs` times with the worker's pipeline (the default
`perception.*` configuration, one thread like the bench) and its minimum wall time is kept,
and its minimum CPU time (the process's: steadier than the wall clock on a shared machine).
The detections' digest says whether two versions gave the same answer.

    PYTHONPATH=$PWD .venv/bin/python -m tests.vision.perception_cost --runs 5
    PYTHONPATH=$PWD .venv/bin/python -m tests.vision.perception_cost --profile /tmp/p.prof
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from cell.bench.perception import single_threaded
from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.pipeline import detect_frame
from cell.vision.pose import Detection, PelletSpec
from cell.workers.perception import load_model

FRAMES = Path("/tmp/monopick_perception_frames.npz")


def render_frames(cfg: CellConfig, seeds: range, pellets: int, path: Path) -> None:
    """Render the seeded scenes once and keep their pixels and cameras."""
    from sim.render import capture_pose
    from sim.world import World

    T = capture_pose(cfg)
    rgb, K, pose = [], [], []
    with World(cfg) as world:
        for seed in seeds:
            world.reset(seed, pellets)
            frame = world.render_debug(T, frame_index=0)
            rgb.append(frame.rgb)
            K.append(frame.K)
            pose.append(frame.T_world_camera)
    np.savez_compressed(path, rgb=np.stack(rgb), K=np.stack(K), T=np.stack(pose),
                        seeds=np.array(list(seeds)), pellets=pellets)


def digest(dets: list[Detection]) -> str:
    """A short hash of the detections (state, position to 0.1 mm, yaw and inclination)."""
    rows = [(d.state, *(round(v * 1e4) for v in d.position),
             None if d.yaw is None else round(d.yaw, 3), round(d.inclination, 3))
            for d in dets]
    return hashlib.sha1(repr(rows).encode()).hexdigest()[:10]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="detections per frame (min kept)")
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pellets", type=int, default=10)
    parser.add_argument("--frames", type=Path, default=FRAMES, help="the frames' .npz cache")
    parser.add_argument("--profile", type=Path, help="write a cProfile of the runs here")
    args = parser.parse_args()
    cfg = CellConfig()
    p = cfg.perception
    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    seeds = range(args.seed, args.seed + args.scenes)
    if not args.frames.exists():
        render_frames(cfg, seeds, args.pellets, args.frames)
    data = np.load(args.frames)
    if list(data["seeds"]) != list(seeds) or int(data["pellets"]) != args.pellets:
        render_frames(cfg, seeds, args.pellets, args.frames)
        data = np.load(args.frames)
    model = load_model(cfg) if p.isolated == "pca_svr" else None
    frames = [(data["rgb"][k], CameraModel(data["K"][k], np.zeros(5), data["T"][k]))
              for k in range(len(seeds))]
    best = [float("inf")] * len(frames)
    best_cpu = [float("inf")] * len(frames)
    digests = [""] * len(frames)
    profiler = cProfile.Profile() if args.profile else None
    with single_threaded():
        for _ in range(args.runs):
            for k, (rgb, cam) in enumerate(frames):
                if profiler:
                    profiler.enable()
                t0, c0 = time.perf_counter(), time.process_time()
                result = detect_frame(rgb, cam, spec, p.segmentation, p.isolated, model,
                                      p.cluster)
                best[k] = min(best[k], time.perf_counter() - t0)
                best_cpu[k] = min(best_cpu[k], time.process_time() - c0)
                if profiler:
                    profiler.disable()
                digests[k] = digest(result.pellets)
    if profiler and args.profile:
        profiler.dump_stats(str(args.profile))
    ms, cpu = np.array(best) * 1e3, np.array(best_cpu) * 1e3
    print(json.dumps({
        "cpu_ms_median": round(float(np.median(cpu)), 2),
        "cpu_ms_p90": round(float(np.percentile(cpu, 90)), 2),
        "frame_ms_median": round(float(np.median(ms)), 2),
        "frame_ms_p90": round(float(np.percentile(ms, 90)), 2),
        "frame_ms_mean": round(float(ms.mean()), 2),
        "frame_ms": [round(float(v), 2) for v in ms],
        "digest": hashlib.sha1("".join(digests).encode()).hexdigest()[:10],
        "digests": digests,
    }))


if __name__ == "__main__":
    main()
