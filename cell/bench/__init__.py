"""`cell bench`: the paper's figures and the baselines, measured end to end on seeded scenes.

Each scene is one `cell run` (sim + driver, one perception worker, the controller, as
separate processes on loopback) of a seeded clutter into one placement mode; the bench
listens on the run's bus (`cell.bench.runner`) and scores it against `sim/truth`
(`cell.bench.metrics`). The perception baselines (Otsu against reflectance ratios; SVD,
PCA+SVR and the occlusion heuristic; the database approach of the paper's reference [10])
are measured in the same invocation on seeded static frames of the same sim.

Also here: the perception, sim and training benchmarks, the overlay demo, and
`cell.bench.truth`, the one place a process reads `sim/truth` (`cell run --truth` too).
May import every layer below the command line: the sim and `sim.truth`, the processes
(`trees`, `cell.workers`, `drivers.bullet`), the algorithms, the bus and the config.
Nothing below imports the bench; only `cell.cli` does.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.bench.metrics import aggregate, run_metrics
from cell.bench.report import format_markdown, write_plots
from cell.bench.runner import Scene, run_scenes
from cell.config import CellConfig

logger = logging.getLogger(__name__)

# the hole plate of the bench: 8 pipes in two rows (the default plate has 4)
HOLE_PLATE = ("layout.hole_count=8", "layout.hole_pitch=0.05")
# a dense tray: more of it in clusters, and a pellet with no free spot left slides against
# a neighbour instead of landing on top (the trays stay one layer; sim/scene.py)
DENSE_TRAY = ("sim.single_layer=true", "sim.cluster_fraction=0.6")


@dataclass(frozen=True)
class Preset:
    """How much work a bench does: scenes per mode and pellets per scene.

    With `most` a mode's scenes hold between `pellets` and `most` pellets, drawn from each
    scene's seed; `sets` are `--set`s of every scene of the preset.
    """

    scenes: dict[str, int]
    pellets: dict[str, int]
    baseline_scenes: int
    most: dict[str, int] = field(default_factory=dict)
    sets: tuple[str, ...] = ()

    def pellets_of(self, mode: str, seed: int) -> int:
        """The pellets of one scene: fixed, or drawn from its seed in [pellets, most]."""
        least = self.pellets[mode]
        if mode not in self.most:
            return least
        return int(np.random.default_rng(seed).integers(least, self.most[mode] + 1))


PRESETS = {
    # ≥ 100 pellets across the three modes in under 15 minutes on 2 cores
    "quick": Preset({"bin": 3, "grid": 3, "hole": 5}, {"bin": 12, "grid": 12, "hole": 8}, 10),
    # ≥ 1000 pellets
    "full": Preset({"bin": 28, "grid": 28, "hole": 42}, {"bin": 12, "grid": 12, "hole": 8}, 50),
    # the test's: two scenes
    "tiny": Preset({"bin": 1, "hole": 1}, {"bin": 3, "hole": 3}, 1),
    # full trays (issue 16): 30-40 pellets in one layer, many touching, into the bin (a
    # grid or a hole plate holds 12); no perception baselines (the quick bench has them)
    "dense": Preset({"bin": 4}, {"bin": 30}, 0, most={"bin": 40}, sets=DENSE_TRAY),
}


def plan_scenes(preset: Preset, seed: int, scenes: int | None = None,
                modes: tuple[str, ...] | None = None) -> list[Scene]:
    """The scenes of a bench: seeds seed, seed+1, ... per mode (`scenes` overrides the count)."""
    out = []
    for mode, n in preset.scenes.items():
        if modes and mode not in modes:
            continue
        extra = (*preset.sets, *(HOLE_PLATE if mode == "hole" else ()))
        for k in range(scenes if scenes is not None else n):
            out.append(Scene(mode, seed + k, preset.pellets_of(mode, seed + k), extra))
    return out


def perception_baselines(cfg: CellConfig, scenes: int, seed: int) -> dict[str, Any]:
    """Otsu vs reflectance ratios, SVD vs PCA+SVR vs the heuristic, and the database [10]."""
    from cell.bench.database import format_database_report, run_database_bench
    from cell.bench.perception import run_perception_bench

    res = run_perception_bench(cfg, scenes=scenes, seed=seed, dense_scenes=0, holes=False)
    main = res["main"]
    seg = {m: {"iou_mean": v["iou"]["mean"], "iou_min": v["iou"]["min"], "ms": v["ms"]["median"]}
           for m, v in main["segmentation"].items()}
    orient: dict[str, Any] = {}
    for name, stats in main["pose"].items():
        iso, clu = stats["isolated"], stats["clustered"]
        orient[name] = {
            "isolated": iso["axis_deg"]["sleeping"], "clustered": clu["axis_deg"]["sleeping"],
            "position_mm_isolated": iso["position_mm"]["all"]["mean"],
            "position_mm_clustered": clu["position_mm"]["all"]["mean"],
            "ms": stats["pose_ms"]["median"],
        }
    db = run_database_bench(cfg, scenes=scenes, seed=seed)
    return {"segmentation": seg, "orientation": orient, "database": db,
            "database_table": format_database_report(db),
            "scenes": scenes, "seed": seed}


def add_floors(cfg: CellConfig, runs: list[dict[str, Any]],
               per_run: list[dict[str, Any]]) -> None:
    """Each run's lower bound of the task (`floor_s`, cell/bench/floor.py)."""
    from cell.bench.accounting import placed_ids
    from cell.bench.floor import Floor, run_floor_s

    floor = Floor(cfg)
    try:
        for run, metrics in zip(runs, per_run, strict=True):
            initial = (run.get("initial") or {}).get("pellets") or []
            final = (run.get("final") or {}).get("pellets") or []
            metrics["floor_s"] = run_floor_s(floor, run["mode"], initial, final,
                                             placed_ids(run, cfg.pellet.length))
    finally:
        floor.close()


def run_cell_bench(cfg: CellConfig, preset: str = "quick", seed: int = 0,
                   scenes: int | None = None, out_dir: Path | None = None,
                   config: str | None = None, sets: list[str] | None = None,
                   baselines: bool = True, modes: tuple[str, ...] | None = None,
                   progress: Any = None) -> dict[str, Any]:
    """Run the bench; returns its JSON (also written with the markdown and plots to out_dir)."""
    p = PRESETS[preset]
    t0 = time.monotonic()
    plan = plan_scenes(p, seed, scenes, modes)
    folder = out_dir or Path("bench-results")
    folder.mkdir(parents=True, exist_ok=True)
    runs = run_scenes(plan, list(sets or []), config, folder / "runs", progress)
    per_run = [run_metrics(r, cfg.pellet.length) for r in runs]
    add_floors(cfg, runs, per_run)
    result = aggregate(per_run)
    by_mode: dict[str, int] = {}
    for r in per_run:
        by_mode[r["mode"]] = by_mode.get(r["mode"], 0) + r["present"]
    result.update({
        "preset": preset, "seed": seed, "scenes": len(plan), "pellets_by_mode": by_mode,
        "runs": [{k: v for k, v in r.items() if k not in ("pairs", "aimed")} for r in per_run],
        "timed_out": sum(bool(r["timed_out"]) for r in runs),
    })
    result["baselines"] = (perception_baselines(cfg, p.baseline_scenes, seed)
                           if baselines and p.baseline_scenes > 0 else {})
    result["wall_time_s"] = time.monotonic() - t0
    (folder / "bench.json").write_text(json.dumps(result, indent=1) + "\n")
    (folder / "bench.md").write_text(format_markdown(result))
    result["plots"] = [str(x) for x in write_plots(result, folder)]
    return result
