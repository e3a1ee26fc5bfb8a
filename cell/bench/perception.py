"""Perception benchmark (issue 3): segmentation, pose, latency and holes on seeded sim scenes.

Every scene is a `World.reset(seed + k, pellets)` clutter seen from the capture pose. The
camera handed to perception is the renderer's true K and pose (no calibration error: a
calibrated camera is tested separately). Ground truth is the sim's: the pellet mask from
the segmentation buffer, pellet poses and contacts from `World.truth_pellets()`.

Pose is measured per pipeline configuration (`CONFIGS`): the isolated-pellet method and
the cluster method. SVD and PCA+SVR pose isolated regions only; clustered regions (and
single regions one pellet does not explain) go to the cluster method, so figures are
split by true pellet (isolated / touching another) and by the `Detection.method` that
produced them. The result is plain data (JSON-able); see
`cell.bench.perception_report.format_report` for the tables.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import statistics
import time
from collections import Counter, defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from cell.bench.perception_report import format_report
from cell.config import CellConfig
from cell.geometry import axis_mean, match_gated
from cell.vision.camera import CameraModel
from cell.vision.evaluate import Match, axis_diff_deg, match, true_yaw
from cell.vision.holes import detect_holes
from cell.vision.learned import OrientationModel
from cell.vision.pipeline import FrameResult, pose_regions, segment_frame, single_area_px
from cell.vision.pose import Detection, PelletSpec
from cell.vision.segmentation import iou, segment
from trees.tracks import SIDE_AXES, SIDE_VIEW, SIDE_VIEW_Y, TRACK_GATE_M, Sighting

logger = logging.getLogger(__name__)

__all__ = ["CONFIGS", "GATES", "TARGETS", "format_report", "run_perception_bench", "summary"]

# pipeline configurations: name -> (isolated method, cluster method)
DEFAULT_CONFIG = "pca_svr+heuristic"  # the cell's default (perception.*)
CONFIGS: dict[str, tuple[str, str]] = {
    DEFAULT_CONFIG: ("pca_svr", "heuristic"),
    "svd+fit": ("svd", "fit"),
    "pca_svr+fit": ("pca_svr", "fit"),
    "svd+heuristic": ("svd", "heuristic"),
}
STATES = ("standing", "sleeping", "slant")
GROUPS = ("isolated", "clustered")
TARGETS = {"axis_deg": 0.5, "position_mm": 1.0, "iou": 0.97, "frame_ms": 10.0}
GATES = {"iou": 0.9, "axis_deg": 1.67, "position_mm": 3.0}
REGION_PELLET_MIN_PX = 30  # a true pellet counts as inside a region with this many pixels
# a clustered detection this far off the truth is wrong: the pick fails on it or takes two
WRONG_MM, WRONG_AXIS_DEG = 4.0, 10.0
WORST = 12


def summary(values: Sequence[float]) -> dict[str, float | int | None]:
    """n, mean, median, p5, p95, min and max of a sample (None when empty)."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"n": 0, "mean": None, "median": None, "p5": None, "p95": None, "min": None,
                "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "p5": float(np.percentile(v, 5)), "p95": float(np.percentile(v, 95)),
            "min": float(v.min()), "max": float(v.max())}


@contextlib.contextmanager
def single_threaded() -> Iterator[str]:
    """Limit OpenCV and the BLAS/OpenMP pools to one thread; yields a note of what was set."""
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
            yield f"cv2 1 thread; threadpoolctl missing, BLAS/OpenMP env {env}"
        else:
            with threadpool_limits(limits=1):
                yield "cv2 1 thread; BLAS/OpenMP 1 thread (threadpoolctl)"
    finally:
        cv2.setNumThreads(previous)


@dataclass
class _Tally:
    """What one configuration did over many scenes (raw records, summarised at the end)."""

    matches: list[dict[str, Any]] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)  # true pellets, `found` flag
    detections: Counter[tuple[str, bool]] = field(default_factory=Counter)  # (method, in_cl)
    pose_ms: list[float] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)


@dataclass
class _Run:
    """Raw records of one batch of scenes."""

    pellets: int
    seeds: list[int]
    iou: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    seg_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    regions: dict[str, list[int]] = field(default_factory=lambda: defaultdict(list))
    clusters: dict[str, list[int]] = field(default_factory=lambda: defaultdict(list))
    region_truth: Counter[str] = field(default_factory=Counter)
    true_pellets: list[int] = field(default_factory=list)
    true_clustered: list[int] = field(default_factory=list)
    configs: dict[str, _Tally] = field(default_factory=lambda: defaultdict(_Tally))
    side_offset: float | None = None  # m along +x of a second view (None: no second view)
    side: list[dict[str, Any]] = field(default_factory=list)  # clustered detections, judged


def _fresh(seg: FrameResult) -> FrameResult:
    """A copy of a segmentation that pose_regions may change (it re-flags clusters)."""
    regions = [replace(r, contour=r.contour.copy(), mask=r.mask.copy()) for r in seg.regions]
    return FrameResult(seg.mask, regions)


def _region_truth(seg: FrameResult, ids: np.ndarray, bodies: Sequence[int]) -> Counter[str]:
    """Regions by how many true pellets they hold × whether they were flagged clusters."""
    out: Counter[str] = Counter()
    for r in seg.regions:
        x, y, w, h = r.bbox
        inside = ids[y : y + h, x : x + w][r.mask > 0]
        counts = Counter(int(b) for b in inside if b in bodies)
        held = sum(1 for c in counts.values() if c >= REGION_PELLET_MIN_PX)
        kind = "none" if held == 0 else "one" if held == 1 else "several"
        out[f"{kind}/{'cluster' if r.cluster else 'single'}"] += 1
    return out


def _record(tally: _Tally, seed: int, dets: list[Detection], truth: list[dict[str, Any]],
            matches: list[Match], missed: list[int]) -> None:
    """Add one frame's matches, misses and detections to a tally."""
    by_id = {int(t["id"]): t for t in truth}
    for m in matches:
        t = by_id[m.truth_id]
        tally.matches.append({
            "seed": seed, "id": m.truth_id, "true_state": m.true_state,
            "state": m.detected_state, "method": m.method, "in_cluster": m.in_cluster,
            "group": "clustered" if m.truly_clustered else "isolated",
            "position_mm": m.position_error_mm, "axis_deg": m.yaw_error_deg,
            "inclination_deg": math.degrees(float(t["inclination"])),
            "inclination_error_deg": m.inclination_error_deg,
            "touching": len(t.get("touching") or []),
        })
    lost = set(missed)
    for t in truth:
        tally.truth.append({"seed": seed, "id": int(t["id"]), "state": t["state"],
                            "group": "clustered" if t.get("touching") else "isolated",
                            "found": int(t["id"]) not in lost})
    for d in dets:
        tally.detections[(d.method, d.in_cluster)] += 1


def _scene(run: _Run, world: Any, seed: int, T: np.ndarray, spec: PelletSpec,
           model: OrientationModel | None) -> None:
    """Render one seeded scene and measure every segmentation and pose configuration on it."""
    world.reset(seed, run.pellets)
    frame = world.render_debug(T, frame_index=0)
    cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)  # the true camera
    bodies = [i.body for i in world.pellets]
    truth_mask = np.isin(frame.seg, bodies)
    truth = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
    run.true_pellets.append(len(truth))
    run.true_clustered.append(sum(1 for t in truth if t.get("touching")))
    t0 = time.perf_counter()
    seg = segment_frame(frame.rgb, cam, spec, "nayar")
    t1 = time.perf_counter()
    otsu_mask, otsu_regions = segment(frame.rgb, "otsu", single_area_px(cam, spec))
    t2 = time.perf_counter()
    for method, mask, regions, ms in (("nayar", seg.mask, seg.regions, t1 - t0),
                                      ("otsu", otsu_mask, otsu_regions, t2 - t1)):
        run.seg_ms[method].append(ms * 1000)
        run.iou[method].append(iou(mask, truth_mask))
        run.regions[method].append(len(regions))
        run.clusters[method].append(sum(1 for r in regions if r.cluster))
    run.region_truth.update(_region_truth(seg, frame.seg, bodies))
    for name, (isolated, cluster) in CONFIGS.items():
        if isolated == "pca_svr" and model is None:
            continue
        work = _fresh(seg)
        t0 = time.perf_counter()
        dets = pose_regions(frame.rgb, work, cam, spec, isolated, model, cluster)
        ms = (time.perf_counter() - t0) * 1000
        tally = run.configs[name]
        tally.pose_ms.append(ms)
        tally.frame_ms.append(ms + run.seg_ms["nayar"][-1])
        matches, missed, _false = match(dets, truth)
        _record(tally, seed, dets, truth, matches, missed)
        if name == DEFAULT_CONFIG and run.side_offset is not None:
            _side_view(run, world, seed, T, spec, model, dets, matches, truth)


def side_view_agreement(main: Sequence[Detection], side: Sequence[Detection]) -> list[bool]:
    """Per detection of the main view: whether the side view saw it alike.

    The controller's test (`trees.tracks`): the detections of the two views are paired as
    a track pairs two looks (within `TRACK_GATE_M`), and a pair agrees when
    `Sighting.agrees` (the same state, place and axis). A detection the side view did not
    see at all does not agree.
    """
    pairs = _side_pairs(main, side)
    return [i in pairs and Sighting.of(d).agrees(Sighting.of(side[pairs[i]]))
            for i, d in enumerate(main)]


def _side_pairs(main: Sequence[Detection], side: Sequence[Detection]) -> dict[int, int]:
    """The side view's detection of each main-view one it saw (main index -> side index)."""
    return dict(match_gated([d.position for d in main], [d.position for d in side],
                            TRACK_GATE_M))


def _errors(d: Detection, yaw: float | None, position: Sequence[float] | np.ndarray,
            t: dict[str, Any]) -> tuple[float | None, float]:
    """Axis (deg) and position (mm) error of a pose against its true pellet."""
    axis = None if yaw is None or d.state == "standing" else axis_diff_deg(yaw, true_yaw(t["quat"]))
    return axis, float(np.linalg.norm(np.subtract(position, t["position"])) * 1000)


def _judged(m: Match | None) -> str:
    """A detection against the truth: right, wrong (state, place or axis off) or false."""
    if m is None:
        return "false"
    axis_off = m.yaw_error_deg is not None and m.yaw_error_deg > WRONG_AXIS_DEG
    if m.detected_state != m.true_state or m.position_error_mm > WRONG_MM or axis_off:
        return "wrong"
    return "right"


def _look_from(world: Any, T: np.ndarray, offset: float, view: int, spec: PelletSpec,
               model: OrientationModel | None) -> list[Detection]:
    """The detections of a side view (`trees.tracks.SIDE_AXES`) `offset` from the pose
    `T`, posed as the cell does."""
    T_view = T.copy()
    T_view[:2, 3] += np.multiply(SIDE_AXES[view], offset)
    frame = world.render_debug(T_view, frame_index=view)
    cam = CameraModel(frame.K, np.zeros(5), frame.T_world_camera)
    isolated, cluster = CONFIGS[DEFAULT_CONFIG]
    return pose_regions(frame.rgb, segment_frame(frame.rgb, cam, spec, "nayar"), cam, spec,
                        isolated, model, cluster)


def _judged_all(dets: list[Detection], truth: list[dict[str, Any]]) -> list[str]:
    """Each detection of a view against the truth: right, wrong or false (`_judged`)."""
    by_det = {m.detection: m for m in match(dets, truth)[0]}
    return [_judged(by_det.get(i)) for i in range(len(dets))]


def _side_view(run: _Run, world: Any, seed: int, T: np.ndarray, spec: PelletSpec,
               model: OrientationModel | None, dets: list[Detection], matches: list[Match],
               truth: list[dict[str, Any]]) -> None:
    """Look again from `run.side_offset` along +x; judge the main view's clustered detections.

    Those the side view doubts are looked at once more from as far along +y (the second
    side view of `tree.side_looks`)."""
    offset = float(run.side_offset or 0.0)
    side = _look_from(world, T, offset, SIDE_VIEW, spec, model)
    second = _look_from(world, T, offset, SIDE_VIEW_Y, spec, model)
    agreed = side_view_agreement(dets, side)
    pairs, pairs2 = _side_pairs(dets, side), _side_pairs(dets, second)
    judged_side, judged_second = _judged_all(side, truth), _judged_all(second, truth)
    by_det = {m.detection: m for m in matches}
    by_id = {int(t["id"]): t for t in truth}
    for i, d in enumerate(dets):
        if not d.in_cluster:
            continue
        m = by_det.get(i)
        rec: dict[str, Any] = {"seed": seed, "judged": _judged(m), "confirmed": agreed[i],
                               "state_right": m is not None and m.detected_state == m.true_state}
        if not agreed[i]:
            # doubted, as the cell takes it on: the side view's own detection of it (what
            # the pick took with one side look), and the second side view's, which confirms
            # it when it agrees with either look, or doubts it
            how, judged = "unseen", "unseen"
            if i in pairs2:
                seen = Sighting.of(second[pairs2[i]])
                looks = [d, *([side[pairs[i]]] if i in pairs else [])]
                how = "confirms" if any(seen.agrees(Sighting.of(x)) for x in looks) else "doubts"
                judged = judged_second[pairs2[i]]
            rec["second_side"] = {"side": judged_side[pairs[i]] if i in pairs else "unseen",
                                  "second": how, "judged": judged}
        if agreed[i] and m is not None and m.detected_state == m.true_state:
            # what each view, and the two averaged, make of a pellet both saw alike
            o, t = side[pairs[i]], by_id[m.truth_id]
            both_yaw = None if d.yaw is None or o.yaw is None else axis_mean(d.yaw, o.yaw)
            rec["errors"] = {"state": m.true_state, **{
                view: _errors(d, yaw, pos, t) for view, yaw, pos in (
                    ("main", d.yaw, d.position), ("side", o.yaw, o.position),
                    ("both", both_yaw, np.add(d.position, o.position) / 2))}}
        run.side.append(rec)


def _side_stats(run: _Run) -> dict[str, Any] | None:
    """How the second view sorts the clustered detections: the share of each kind it doubts."""
    if run.side_offset is None:
        return None
    kinds = ("right", "wrong", "false")
    n = Counter(r["judged"] for r in run.side)
    doubted = Counter(r["judged"] for r in run.side if not r["confirmed"])
    doubts = [r for r in run.side if "second_side" in r]

    def state_accuracy(rs: list[dict[str, Any]]) -> float | None:
        posed = [r for r in rs if r["judged"] != "false"]
        return sum(r["state_right"] for r in posed) / len(posed) if posed else None

    return {
        "offset_m": run.side_offset, "config": DEFAULT_CONFIG,
        "wrong_if": {"position_mm": WRONG_MM, "axis_deg": WRONG_AXIS_DEG},
        "detections": {k: n[k] for k in kinds}, "doubted": {k: doubted[k] for k in kinds},
        "doubted_share": {k: doubted[k] / n[k] if n[k] else None for k in kinds},
        "state_accuracy": {"all": state_accuracy(run.side),
                           "confirmed": state_accuracy([r for r in run.side if r["confirmed"]])},
        "confirmed_share": (sum(r["confirmed"] for r in run.side) / len(run.side)
                            if run.side else None),
        # the doubted ones: the side view's own detection of each (picked with one side
        # look), and the second side view's, by whether it confirms or doubts
        "second_side": {
            "side": dict(Counter(r["second_side"]["side"] for r in doubts)),
            **{how: dict(Counter(r["second_side"]["judged"] for r in doubts
                                 if r["second_side"]["second"] == how))
               for how in ("confirms", "doubts", "unseen")}},
        "confirmed_errors": {
            state: {view: {"axis_deg": summary([e[view][0] for e in errs
                                                if e[view][0] is not None]),
                           "position_mm": summary([e[view][1] for e in errs])}
                    for view in ("main", "side", "both")}
            for state in ("sleeping", "slant")
            for errs in [[r["errors"] for r in run.side
                          if "errors" in r and r["errors"]["state"] == state]]},
    }


def _group_stats(matches: list[dict[str, Any]], truth: list[dict[str, Any]]) -> dict[str, Any]:
    """Accuracy figures of one set of matches against its true pellets."""
    axis = {s: summary([m["axis_deg"] for m in matches
                        if m["true_state"] == s and m["axis_deg"] is not None])
            for s in ("sleeping", "slant")}
    position = {s: summary([m["position_mm"] for m in matches if m["true_state"] == s])
                for s in STATES}
    # a slant's inclination as detected (0 if taken for sleeping, 90° for standing)
    inclination = {"slant": summary([m["inclination_error_deg"] for m in matches
                                     if m["true_state"] == "slant"])}
    position["all"] = summary([m["position_mm"] for m in matches])
    confusion = {s: {d: 0 for d in (*STATES, "missed")} for s in STATES}
    for m in matches:
        confusion[m["true_state"]][m["state"]] += 1
    for t in truth:
        if not t["found"]:
            confusion[t["state"]]["missed"] += 1
    correct = sum(1 for m in matches if m["state"] == m["true_state"])
    return {"true": len(truth), "matched": len(matches),
            "recall": len(matches) / len(truth) if truth else None,
            "state_accuracy": correct / len(matches) if matches else None,
            "axis_deg": axis, "inclination_deg": inclination, "position_mm": position,
            "confusion": confusion}


def _config_stats(tally: _Tally) -> dict[str, Any]:
    """Per-group and per-method figures of one configuration."""
    out: dict[str, Any] = {
        g: _group_stats([m for m in tally.matches if m["group"] == g],
                        [t for t in tally.truth if t["group"] == g]) for g in GROUPS}
    matched = Counter((m["method"], m["in_cluster"]) for m in tally.matches)
    out["false_detections"] = sum(tally.detections.values()) - len(tally.matches)
    out["false_in_cluster"] = (sum(v for (_, c), v in tally.detections.items() if c)
                               - sum(v for (_, c), v in matched.items() if c))
    methods: dict[str, Any] = {}
    for meth in sorted({k[0] for k in tally.detections}):
        ms = [m for m in tally.matches if m["method"] == meth]
        n_det = sum(v for (k, _), v in tally.detections.items() if k == meth)
        methods[meth] = {
            "detections": n_det, "matched": len(ms), "false": n_det - len(ms),
            "isolated": sum(1 for m in ms if m["group"] == "isolated"),
            "clustered": sum(1 for m in ms if m["group"] == "clustered"),
            "sleeping_axis_deg": summary([m["axis_deg"] for m in ms if
                                          m["true_state"] == "sleeping" and
                                          m["axis_deg"] is not None]),
            "position_mm": summary([m["position_mm"] for m in ms]),
            "state_accuracy": (sum(1 for m in ms if m["state"] == m["true_state"]) / len(ms)
                               if ms else None),
        }
    out["by_method"] = methods
    out["pose_ms"] = summary(tally.pose_ms)
    out["frame_ms"] = summary(tally.frame_ms)
    worst = sorted((m for m in tally.matches if m["axis_deg"] is not None),
                   key=lambda m: -m["axis_deg"])[:WORST]
    out["worst_axis"] = worst
    out["worst_position"] = sorted(tally.matches, key=lambda m: -m["position_mm"])[:WORST]
    out["missed"] = [t for t in tally.truth if not t["found"]]
    return out


def _run_stats(run: _Run) -> dict[str, Any]:
    """Plain-data summary of one batch of scenes."""
    seg = {m: {"iou": summary(run.iou[m]), "ms": summary(run.seg_ms[m]),
               "regions_per_frame": statistics.fmean(run.regions[m]),
               "clusters_per_frame": statistics.fmean(run.clusters[m])} for m in run.iou}
    return {
        "pellets": run.pellets, "scenes": len(run.seeds), "seeds": run.seeds,
        "true_pellets_per_frame": statistics.fmean(run.true_pellets),
        "true_clustered_per_frame": statistics.fmean(run.true_clustered),
        "segmentation": seg, "regions_by_truth": dict(run.region_truth),
        "pose": {name: _config_stats(t) for name, t in run.configs.items()},
        "side_view": _side_stats(run),
    }


def _batch(world: Any, seeds: Sequence[int], pellets: int, T: np.ndarray, spec: PelletSpec,
           model: OrientationModel | None, side_offset: float | None = None) -> dict[str, Any]:
    """Measure a batch of seeded scenes with one pellet count (`side_offset`: and a second
    view of each, that far along +x, on the clustered detections)."""
    run = _Run(pellets, list(seeds), side_offset=side_offset)
    for k, seed in enumerate(seeds):
        _scene(run, world, seed, T, spec, model)
        if k % 10 == 9:
            logger.info("%d pellets: %d/%d scenes", pellets, k + 1, len(seeds))
    return _run_stats(run)


def bench_holes(world: Any, cfg: CellConfig, seeds: Sequence[int]) -> dict[str, Any]:
    """detect_holes on straight-down views of the hole plate against the true pipe tops."""
    from sim.render import look_at

    detected, matched, false, errors, ms = [], [], [], [], []
    height = cfg.camera.capture_height
    n_true = 0
    for seed in seeds:  # the seed changes the light (and its shadows), not the plate
        world.reset(seed, 0)
        holes = world.layout()["holes"]
        centres = np.asarray(holes["holes"], np.float64)
        n_true = len(centres)
        top_z = float(centres[0, 2])
        cx, cy = holes["center"][:2]
        T = look_at([cx, cy, top_z + height], [cx, cy, top_z])
        frame = world.render_debug(T, frame_index=0)
        cam = CameraModel(frame.K, np.zeros(5), T)
        t0 = time.perf_counter()
        found = detect_holes(frame.rgb, cam, top_z, float(holes["inner_diameter"]))
        ms.append((time.perf_counter() - t0) * 1000)
        gate = float(holes["inner_diameter"]) / 4  # beyond a quarter diameter: a miss
        d = np.array([[math.hypot(h.position[0] - c[0], h.position[1] - c[1]) for c in centres]
                      for h in found]).reshape(len(found), len(centres))
        hit = [1000 * float(d[:, k].min()) for k in range(len(centres))
               if len(found) and d[:, k].min() < gate]
        errors += hit
        detected.append(len(found))
        matched.append(len(hit))
        false.append(int(np.count_nonzero(d.min(axis=1) >= gate)) if len(found) else 0)
    return {"frames": len(detected), "true_per_frame": n_true, "height_m": height,
            "detected": int(sum(detected)), "matched": int(sum(matched)),
            "false": int(sum(false)), "recall": sum(matched) / max(n_true * len(detected), 1),
            "error_mm": summary(errors), "ms": summary(ms)}


def _gates_and_targets(main: dict[str, Any]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The issue-3 gates (pass/fail) and the gaps to the project's targets."""
    gates: list[dict[str, Any]] = []
    targets: list[dict[str, Any]] = []
    iou_mean = main["segmentation"]["nayar"]["iou"]["mean"]
    gates.append({"name": "nayar IoU mean", "value": iou_mean, "limit": GATES["iou"], "op": ">="})
    targets.append({"name": "nayar IoU mean", "value": iou_mean, "target": TARGETS["iou"],
                    "op": ">="})
    for name, stats in main["pose"].items():
        for g in GROUPS:
            axis = stats[g]["axis_deg"]["sleeping"]["mean"]
            pos = stats[g]["position_mm"]["all"]["mean"]
            gates.append({"name": f"{name} {g} sleeping axis mean deg", "value": axis,
                          "limit": GATES["axis_deg"], "op": "<="})
            gates.append({"name": f"{name} {g} position mean mm", "value": pos,
                          "limit": GATES["position_mm"], "op": "<="})
            targets.append({"name": f"{name} {g} sleeping axis mean deg", "value": axis,
                            "target": TARGETS["axis_deg"], "op": "<="})
            targets.append({"name": f"{name} {g} position mean mm", "value": pos,
                            "target": TARGETS["position_mm"], "op": "<="})
        targets.append({"name": f"{name} frame ms median (segment + pose)",
                        "value": stats["frame_ms"]["median"], "target": TARGETS["frame_ms"],
                        "op": "<="})
    for gate in gates:
        v = gate["value"]
        ok = v is not None and (v >= gate["limit"] if gate["op"] == ">=" else v <= gate["limit"])
        gate["pass"] = bool(ok)
    for t in targets:
        v = t["value"]
        t["gap"] = None if v is None else (t["target"] - v if t["op"] == ">=" else v - t["target"])
        t["met"] = v is not None and t["gap"] <= 0
    return gates, targets


def run_perception_bench(cfg: CellConfig, scenes: int = 50, seed: int = 0, pellets: int = 10,
                         dense_pellets: int = 40, dense_scenes: int = 10,
                         holes: bool = True) -> dict[str, Any]:
    """Measure segmentation, pose, latency and holes on seeded scenes; returns plain data."""
    from cell.workers.perception import load_model
    from sim.render import capture_pose
    from sim.world import World

    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    model = load_model(cfg)
    if model is None:
        logger.warning("no orientation model: pca_svr is not measured")
    T = capture_pose(cfg)
    with single_threaded() as threads, World(cfg) as world:
        t0 = time.perf_counter()
        main = _batch(world, range(seed, seed + scenes), pellets, T, spec, model)
        dense = (_batch(world, range(seed, seed + dense_scenes), dense_pellets, T, spec, model,
                        cfg.camera.side_view_offset) if dense_scenes > 0 else None)
        hole_stats = bench_holes(world, cfg, range(seed, seed + 10)) if holes else None
        wall = time.perf_counter() - t0
    gates, targets = _gates_and_targets(main)
    return {
        "setup": {
            "scenes": scenes, "seed": seed, "pellets": pellets, "width": cfg.camera.width,
            "height": cfg.camera.height, "fov_deg": cfg.camera.fov_deg,
            "capture_height_m": cfg.camera.capture_height,
            "camera": "true K and pose of the renderer (calibration tested separately)",
            "threads": threads, "model": "loaded" if model is not None else "missing",
            "configs": {k: {"isolated": v[0], "cluster": v[1]} for k, v in CONFIGS.items()},
            "wall_s": wall,
        },
        "main": main, "dense": dense, "holes": hole_stats, "gates": gates, "targets": targets,
    }
