"""Benchmark: the database approach of [10] against SVD and PCA+SVR on isolated pellets.

Every scene is a `World.reset(seed + k, pellets)` clutter seen from the capture pose with
the renderer's true camera, segmented once (Nayar). The isolated (non-cluster) regions of
the frame are posed by each method in turn, the same regions for all:

- `database`: `ViewDatabase.match` over the `neighbours` nearest grid positions (state,
  yaw and position all come from the best entry, see `cell.vision.database`);
- `database_full`: the same database with every entry scored (`neighbours=None`);
- `svd`, `pca_svr`: the pipeline's isolated-region pose (`pose_regions`: Hough for
  standing, SVD or PCA+SVR for the axis, silhouette-centroid position refinement).

Detections are paired with the true pellets (`evaluate.match`); the accuracy figures are
over the true pellets that are sleeping and touch no other pellet. CPU time is
`process_time` of posing all isolated regions of one frame, single-threaded
(`bench.single_threaded`), so it also counts the frame's isolated standing pellets. For
SVD and PCA+SVR the axis step alone (what a database lookup replaces: no Hough test, no
position refinement) is also timed, as `axis_cpu_ms_per_region`; for the database that
figure is its whole lookup. A method's memory is the bytes of the arrays it needs at run
time: the database's stored views, the PCA+SVR model's arrays, nothing for SVD. The
database's build time (offline, once per camera pose) is reported apart. The result is
plain data (JSON-able); `format_database_report` makes the table.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cell.bench.perception import single_threaded, summary
from cell.config import CellConfig
from cell.vision.camera import CameraModel
from cell.vision.database import ViewDatabase, build_database, database_pose
from cell.vision.evaluate import match
from cell.vision.geometry import image_angle_to_yaw
from cell.vision.learned import OrientationModel, crop_features
from cell.vision.pipeline import FrameResult, pose_regions, segment_frame
from cell.vision.pose import Detection, PelletSpec, blob_axis
from cell.vision.segmentation import Region

logger = logging.getLogger(__name__)

METHODS = ("database", "database_full", "svd", "pca_svr")
LABELS = {
    "database": "database [10] (nearest positions)",
    "database_full": "database [10] (full scan)",
    "svd": "SVD (ours, §3.1.1)",
    "pca_svr": "PCA+SVR (ours, §3.1.2)",
}

PoseFn = Callable[[np.ndarray, FrameResult, CameraModel], list[Detection]]


@dataclass
class _Tally:
    """Raw records of one method over the scenes."""

    axis_deg: list[float] = field(default_factory=list)
    position_mm: list[float] = field(default_factory=list)
    state_ok: list[bool] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    axis_cpu_ms: list[float] = field(default_factory=list)
    wall_ms: list[float] = field(default_factory=list)
    regions: int = 0


def model_nbytes(model: OrientationModel) -> int:
    """Bytes of the arrays of a PCA+SVR orientation model."""
    arrays = [model.mean, model.components, *model.support, *model.dual, model.intercept,
              model.gamma]
    return int(sum(np.asarray(a).nbytes for a in arrays))


def _copy(seg: FrameResult, regions: list[Region]) -> FrameResult:
    """A frame result holding copies of some regions (posing may change them)."""
    return FrameResult(seg.mask, [replace(r, contour=r.contour.copy(), mask=r.mask.copy())
                                  for r in regions])


def _pipeline(isolated: str, model: OrientationModel | None, spec: PelletSpec) -> PoseFn:
    """Pose isolated regions with the pipeline's SVD or PCA+SVR method."""
    def run(rgb: np.ndarray, seg: FrameResult, cam: CameraModel) -> list[Detection]:
        return pose_regions(rgb, seg, cam, spec, isolated, model, cluster="heuristic")
    return run


def _axis_only(isolated: str, model: OrientationModel | None, spec: PelletSpec) -> PoseFn:
    """The axis step alone of SVD or PCA+SVR, as `pose_regions` computes it (no detections).

    No Hough test for standing, no position refinement: the part of the work that the
    database lookup replaces.
    """
    def run(rgb: np.ndarray, seg: FrameResult, cam: CameraModel) -> list[Detection]:
        f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
        for r in seg.regions:
            centroid, angle, _, _ = blob_axis(r.mask)
            if isolated == "pca_svr" and model is not None:
                feats = crop_features(r.mask, centroid, spec.length * f_px)
                angle = float(model.predict(feats)[0])
            image_angle_to_yaw(cam, centroid + r.bbox[:2], angle, spec.diameter / 2)
        return []
    return run


def _database(db: ViewDatabase, neighbours: int | None) -> PoseFn:
    """Pose isolated regions by database lookup."""
    def run(rgb: np.ndarray, seg: FrameResult, cam: CameraModel) -> list[Detection]:
        return [database_pose(db, r, neighbours) for r in seg.regions]
    return run


def _same_camera(a: CameraModel, b: CameraModel) -> bool:
    """Whether two cameras have the same intrinsics and pose (a database serves one)."""
    return bool(np.allclose(a.K, b.K) and np.allclose(a.T_world_camera, b.T_world_camera,
                                                      atol=1e-9))


def _stats(t: _Tally, targets: int, frames: int) -> dict[str, Any]:
    """Plain-data figures of one method."""
    n = len(t.state_ok)
    return {
        "matched": n, "recall": n / targets if targets else None,
        "state_accuracy": sum(t.state_ok) / n if n else None,
        "axis_deg": summary(t.axis_deg), "position_mm": summary(t.position_mm),
        "cpu_ms_per_frame": summary(t.cpu_ms), "wall_ms_per_frame": summary(t.wall_ms),
        "cpu_ms_per_region": sum(t.cpu_ms) / t.regions if t.regions else None,
        "axis_cpu_ms_per_region": (sum(t.axis_cpu_ms or t.cpu_ms) / t.regions if t.regions
                                   else None),
        "regions_per_frame": t.regions / frames if frames else None,
    }


def run_database_bench(
    cfg: CellConfig,
    scenes: int = 10,
    seed: int = 0,
    pellets: int = 10,
    yaw_step_deg: float = 2.0,
    position_step: float = 0.01,
    neighbours: int = 4,
    full_scan: bool = True,
    standing: bool = True,
) -> dict[str, Any]:
    """Axis and position error, CPU time and memory of database, SVD and PCA+SVR; plain data."""
    from cell.workers.perception import PACKAGED_MODEL, load_model
    from sim.render import capture_pose
    from sim.world import World

    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    model = load_model(cfg)
    if model is None:
        logger.warning("no orientation model: pca_svr is not measured")
    T = capture_pose(cfg)
    area = cfg.layout.pick_area_size
    tallies = {m: _Tally() for m in METHODS}
    db: ViewDatabase | None = None
    builds: list[dict[str, float]] = []
    targets = 0
    seeds = list(range(seed, seed + scenes))
    t_start = time.perf_counter()
    with single_threaded() as threads, World(cfg) as world:
        for k, s in enumerate(seeds):
            world.reset(s, pellets)
            frame = world.render_debug(T, frame_index=0)
            cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)  # the true camera
            if db is None or not _same_camera(db.cam, cam):  # a database serves one pose
                db = build_database(cam, spec, area, (0.0, 0.0), position_step, yaw_step_deg,
                                    standing)
                builds.append({"wall_s": db.build_wall_s, "cpu_s": db.build_cpu_s})
            truth = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
            wanted = {int(t["id"]) for t in truth
                      if t["state"] == "sleeping" and not t.get("touching")}
            targets += len(wanted)
            seg = segment_frame(frame.rgb, cam, spec, "nayar")
            isolated = [r for r in seg.regions if not r.cluster]
            methods: dict[str, PoseFn] = {"database": _database(db, neighbours),
                                          "svd": _pipeline("svd", None, spec)}
            if full_scan:
                methods["database_full"] = _database(db, None)
            if model is not None:
                methods["pca_svr"] = _pipeline("pca_svr", model, spec)
            axis_only = {"svd": _axis_only("svd", None, spec),
                         "pca_svr": _axis_only("pca_svr", model, spec)}
            for name, fn in axis_only.items():
                if name in methods:
                    c0 = time.process_time()
                    fn(frame.rgb, FrameResult(seg.mask, isolated), cam)
                    tallies[name].axis_cpu_ms.append((time.process_time() - c0) * 1000)
            for name, fn in methods.items():
                work = _copy(seg, isolated)
                c0, w0 = time.process_time(), time.perf_counter()
                dets = fn(frame.rgb, work, cam)
                c1, w1 = time.process_time(), time.perf_counter()
                tally = tallies[name]
                tally.cpu_ms.append((c1 - c0) * 1000)
                tally.wall_ms.append((w1 - w0) * 1000)
                tally.regions += len(isolated)
                matches, _missed, _false = match(dets, truth)
                for m in matches:
                    if m.truth_id not in wanted:
                        continue
                    tally.state_ok.append(m.detected_state == "sleeping")
                    tally.position_mm.append(m.position_error_mm)
                    if m.yaw_error_deg is not None:
                        tally.axis_deg.append(m.yaw_error_deg)
            if k % 10 == 9:
                logger.info("database bench: %d/%d scenes", k + 1, scenes)
    wall = time.perf_counter() - t_start
    assert db is not None or scenes == 0
    model_path = Path(cfg.perception.model_path) if cfg.perception.model_path else PACKAGED_MODEL
    memory = {"database": db.nbytes if db else 0, "database_full": db.nbytes if db else 0,
              "svd": 0, "pca_svr": model_nbytes(model) if model is not None else None}
    out_methods: dict[str, Any] = {}
    for name in METHODS:
        if not tallies[name].cpu_ms:
            continue
        out_methods[name] = {**_stats(tallies[name], targets, scenes),
                             "model_bytes": memory[name], "label": LABELS[name]}
    if "pca_svr" in out_methods and model_path.exists():
        out_methods["pca_svr"]["model_file_bytes"] = model_path.stat().st_size
    for name, nb in (("database", neighbours), ("database_full", None)):
        if name in out_methods and db is not None:
            n_pos = len(db.positions) if nb is None else min(nb, len(db.positions))
            out_methods[name]["compared_per_region"] = n_pos * db.contours.shape[1]
    database: dict[str, Any] = {}
    if db is not None:
        database = {
            "views": "projected cylinder silhouettes (geometry.silhouettes), resampled contours",
            "matching": "chamfer distance, centroid-aligned; symmetric rescoring per state",
            "yaw_step_deg": yaw_step_deg, "position_step_m": position_step, "area_size_m": area,
            "standing": standing, "points": int(db.contours.shape[2]), "neighbours": neighbours,
            "positions": int(len(db.positions)), "views_per_position": int(db.contours.shape[1]),
            "entries": db.entries, "bytes": db.nbytes,
            "build_wall_s": builds[0]["wall_s"], "build_cpu_s": builds[0]["cpu_s"],
            "builds": len(builds),
        }
    return {
        "setup": {"scenes": scenes, "seed": seed, "pellets": pellets, "seeds": seeds,
                  "segmentation": "nayar", "threads": threads,
                  "camera": "true K and pose of the renderer at the capture pose",
                  "model": "loaded" if model is not None else "missing", "wall_s": wall},
        "targets": targets, "database": database, "methods": out_methods,
    }


def _num(v: float | int | None, fmt: str = ".2f") -> str:
    return "–" if v is None else format(v, fmt)


def _bytes(n: int | None) -> str:
    if n is None:
        return "–"
    if n == 0:
        return "0"
    for unit, size in (("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def format_database_report(result: dict[str, Any]) -> str:
    """Markdown table of a `run_database_bench` result."""
    setup, db = result["setup"], result["database"]
    lines = [
        f"Isolated sleeping pellets: {result['targets']} true pellets in {setup['scenes']} "
        f"scenes × {setup['pellets']} pellets (seeds {setup['seed']}…"
        f"{setup['seed'] + setup['scenes'] - 1}), {setup['threads']}.",
        "",
        "| method | matched | axis mean ° | axis median ° | axis p95 ° | position mean mm "
        "| state ok | CPU ms/frame | CPU ms/region | axis-only CPU ms/region | templates/region "
        "| memory |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in result["methods"].values():
        ax, pos = m["axis_deg"], m["position_mm"]
        state = None if m["state_accuracy"] is None else 100 * m["state_accuracy"]
        lines.append(
            f"| {m['label']} | {m['matched']} | {_num(ax['mean'])} | {_num(ax['median'])} "
            f"| {_num(ax['p95'])} | {_num(pos['mean'])} | {_num(state, '.1f')} % "
            f"| {_num(m['cpu_ms_per_frame']['mean'])} | {_num(m['cpu_ms_per_region'], '.3f')} "
            f"| {_num(m['axis_cpu_ms_per_region'], '.3f')} "
            f"| {m.get('compared_per_region', '–')} | {_bytes(m['model_bytes'])} |")
    if db:
        lines += [
            "",
            f"Database: {db['positions']} grid positions ({1000 * db['position_step_m']:.0f} mm"
            f" over {1000 * db['area_size_m']:.0f} mm) × {db['views_per_position']} views "
            f"(sleeping every {db['yaw_step_deg']:g}°{', + standing' if db['standing'] else ''})"
            f" = {db['entries']} entries of {db['points']} contour points, "
            f"{_bytes(db['bytes'])}; built in {db['build_cpu_s']:.2f} s CPU "
            f"({db['build_wall_s']:.2f} s wall), offline, once per camera pose.",
        ]
    pca = result["methods"].get("pca_svr")
    if pca and "model_file_bytes" in pca:
        lines.append(f"PCA+SVR model file: {_bytes(pca['model_file_bytes'])} (compressed .npz).")
    return "\n".join(lines)
