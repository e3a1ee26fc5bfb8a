"""The perception pipeline on the trays a cell run really met, scored against the truth.

The perception bench's dense frames are freshly spawned trays. A cell's later looks are
trays its sweeps and picks have rearranged: standing pellets pushed into rows along the
rim, where the view's perspective stretches them to a lying pellet's length. This takes
the recorded runs of dense benches (`cell bench --dense --out DIR`: every look's truth is
in `runs/*/probe.json`), rebuilds every second fresh pick-view look's tray in the sim
(the run's pellet sizes, the truth's poses), renders it from the capture pose into a
cache, and scores the cell's default pipeline on it: the state confusion by true state,
the axis and position errors, every match counted whatever its state.

    PYTHONPATH=$PWD nice -n 19 .venv/bin/python tests/vision/cell_looks.py /tmp/dense-run-1
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from cell.bench.perception import single_threaded
from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.evaluate import match
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import load_model

MIN_PELLETS = 4  # trays nearly cleared say little


def render(cfg: CellConfig, runs: list[str], path: Path) -> None:
    """Rebuild and render the runs' looks into an .npz cache."""
    from sim.render import capture_pose
    from sim.world import World

    T = capture_pose(cfg)
    rgb, K, pose, truth = [], [], [], []
    tags: list[str] = []
    for run in runs:
        probe = json.loads(Path(run, "probe.json").read_text())
        snap = json.loads(Path(run, "logs", "sim-world.json").read_text())
        looks = [r for r in probe["records"] if r["event"].get("kind") == "perceived"
                 and not r["event"]["kept"] and r["event"]["view"] == "pick_area"]
        for rec in looks[1::2]:
            tray = [t for t in rec["truth"]["pellets"] if t["location"] == "pick_area"]
            if len(tray) < MIN_PELLETS:
                continue
            with World(cfg) as world:
                world.restore(snap["seed"], 0.0, [
                    {**snap["pellets"][t["id"]], "position": t["position"], "quat": t["quat"]}
                    for t in tray])
                frame = world.render_debug(T, frame_index=len(tags))
            rgb.append(frame.rgb)
            K.append(frame.K)
            pose.append(frame.T_world_camera)
            truth.append(tray)
            tags.append(f"{run}@{rec['event']['sim_time']:.1f}")
    np.savez_compressed(path, rgb=np.stack(rgb), K=np.stack(K), T=np.stack(pose),
                        truth=json.dumps(truth), tags=json.dumps(tags))


def score(cfg: CellConfig, data: dict[str, Any]) -> dict[str, Any]:
    """State confusion, axis and position errors, frame time of the pipeline on the looks."""
    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    model, p = load_model(cfg), cfg.perception
    truth = json.loads(str(data["truth"]))
    confusion: Counter[tuple[str, str]] = Counter()
    axis: dict[str, list[float]] = {"sleeping": [], "slant": []}
    pos, ms = [], []
    missed = false = 0
    with single_threaded():
        for k, tray in enumerate(truth):
            cam = CameraModel(data["K"][k], np.zeros(5), data["T"][k])
            t0 = time.process_time()
            res = detect_frame(data["rgb"][k], cam, spec, p.segmentation, p.isolated, model,
                               p.cluster)
            ms.append((time.process_time() - t0) * 1e3)
            matches, lost, extra = match(res.pellets, tray)
            missed, false = missed + len(lost), false + extra
            for m in matches:
                confusion[(m.true_state, m.detected_state)] += 1
                pos.append(m.position_error_mm)
                if m.yaw_error_deg is not None and m.true_state in axis:
                    axis[m.true_state].append(m.yaw_error_deg)
    n = sum(confusion.values())
    by_state = {s: {d: v for (t, d), v in confusion.items() if t == s}
                for s in ("standing", "sleeping", "slant")}
    return {
        "looks": len(truth), "matched": n, "missed": missed, "false": false,
        "state_acc": sum(v for (t, d), v in confusion.items() if t == d) / max(n, 1),
        "by_true_state": by_state,
        "sleeping_axis": float(np.mean(axis["sleeping"])) if axis["sleeping"] else None,
        "slant_axis": float(np.mean(axis["slant"])) if axis["slant"] else None,
        "pos_mm": float(np.mean(pos)) if pos else None,
        "cpu_ms_median": float(np.median(ms)) if ms else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benches", nargs="+", type=Path, help="`cell bench --dense --out` folders")
    ap.add_argument("--cache", type=Path, help="the rendered looks (default: in the temp folder)")
    args = ap.parse_args()
    runs = sorted(r for b in args.benches for r in glob.glob(str(b / "runs" / "*")))
    key = hashlib.sha1("\n".join(runs).encode()).hexdigest()[:10]
    cache = args.cache or Path(tempfile.gettempdir()) / f"monopick-cell-looks-{key}.npz"
    cfg = CellConfig()
    if not cache.exists():
        render(cfg, runs, cache)
    print(json.dumps(score(cfg, dict(np.load(cache))), indent=1))


if __name__ == "__main__":
    main()
