"""Failure breakdown of the heuristic cluster search on the perception bench's dense frames.

Renders the bench's dense scenes (World.reset(seed, 40), capture pose, true camera) once
into an .npz cache with their ground truth, runs the cell's default pipeline
(nayar + pca_svr + heuristic) on each, and for every clustered (touching) true pellet
says what went wrong: missed, wrong state, large axis or position error, with the
circumstances (touching count, occlusion from the seg buffer, slant lying on it, frame
edge, pellets in its blob) and what the pipeline proposed near it.

    PYTHONPATH=$PWD nice -n 19 .venv/bin/python tests/vision/dense_breakdown.py --seeds 0-9 \
        --out bd.md --json bd.json
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cell.bench.perception import single_threaded
from cell.config import CellConfig
from cell.geometry import match_gated
from cell.vision.camera import CameraModel
from cell.vision.evaluate import MATCH_GATE_M, match
from cell.vision.geometry import silhouette
from cell.vision.pipeline import detect_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import load_model

CACHE = Path(tempfile.gettempdir()) / "monopick-dense-frames.npz"  # rendered once, reused
AXIS_BAD_DEG = 2.0
POS_BAD_MM = 2.0


def render(cfg: CellConfig, seeds: list[int], pellets: int, path: Path) -> None:
    from sim.render import capture_pose
    from sim.world import World

    T = capture_pose(cfg)
    rgb, seg, K, pose, truth = [], [], [], [], []
    with World(cfg) as world:
        for seed in seeds:
            world.reset(seed, pellets)
            frame = world.render_debug(T, frame_index=0)
            tr = [t for t in world.truth_pellets() if t["location"] == "pick_area"]
            sizes = {i: (p.diameter, p.length) for i, p in enumerate(world.pellets)}
            for t in tr:
                t["size"] = sizes[int(t["id"])]
            rgb.append(frame.rgb)
            seg.append(frame.seg)
            K.append(frame.K)
            pose.append(frame.T_world_camera)
            truth.append(tr)
    np.savez_compressed(path, rgb=np.stack(rgb), seg=np.stack(seg), K=np.stack(K),
                        T=np.stack(pose), seeds=np.array(seeds), pellets=pellets,
                        truth=json.dumps(truth))


def load(cfg: CellConfig, seeds: list[int], pellets: int, path: Path) -> dict[str, Any]:
    if path.exists():
        d = np.load(path)
        if list(d["seeds"]) == seeds and int(d["pellets"]) == pellets:
            return dict(d)
    render(cfg, seeds, pellets, path)
    return dict(np.load(path))


def body_axis(quat: list[float]) -> np.ndarray:
    x, y, z, w = quat
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def full_mask(cam: CameraModel, t: dict[str, Any], shape: tuple[int, int]) -> np.ndarray:
    d, length = t["size"]
    poly = silhouette(cam, np.array(t["position"]), body_axis(t["quat"]), d, length)
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(poly * 4).astype(np.int32)], 1, shift=2)
    return m > 0


def analyse(seed: int, rgb: np.ndarray, seg: np.ndarray, cam: CameraModel,
            truth: list[dict[str, Any]], spec: PelletSpec, model: Any,
            cfg: CellConfig) -> tuple[list[dict[str, Any]], float]:
    p = cfg.perception
    t0 = time.process_time()
    res = detect_frame(rgb, cam, spec, p.segmentation, p.isolated, model, p.cluster)
    ms = (time.process_time() - t0) * 1e3
    dets = res.pellets
    matches, missed, _ = match(dets, truth)
    h, w = seg.shape
    by_id = {int(t["id"]): t for t in truth}
    body_of = {int(t["id"]): int(t["body"]) for t in truth}
    # which detection matched which truth (the same gated Hungarian as `match`)
    det_of: dict[int, int] = {}
    pairs_pos = {m.truth_id: m for m in matches}
    if dets and truth:
        for r_, c_ in match_gated([d.position for d in dets], [t["position"] for t in truth],
                                  MATCH_GATE_M):
            det_of[int(truth[c_]["id"])] = r_
    matched_det = {v: k for k, v in det_of.items()}
    # region labels of the segmentation
    region_of = np.full((h, w), -1, np.int32)
    for ri, r in enumerate(res.regions):
        x, y, rw, rh = r.bbox
        sub = region_of[y:y + rh, x:x + rw]
        sub[r.mask > 0] = ri
    masks = {int(t["id"]): full_mask(cam, t, (h, w)) for t in truth}
    rows = []
    for t in truth:
        i = int(t["id"])
        if not t.get("touching"):
            continue
        vis = seg == body_of[i]
        full = masks[i]
        visible = float(np.count_nonzero(vis)) / max(int(np.count_nonzero(full)), 1)
        ys, xs = np.nonzero(full)
        edge = bool(len(xs) == 0 or xs.min() <= 2 or ys.min() <= 2 or xs.max() >= w - 3
                    or ys.max() >= h - 3)
        regs = Counter(region_of[vis].tolist())
        reg = max(regs, key=lambda r: regs[r]) if regs else -1
        blob = 0
        if reg >= 0:
            inside = seg[region_of == reg]
            counts = Counter(inside.tolist())
            blob = sum(1 for b, c in counts.items() if b in body_of.values() and c >= 30)
        # occluders: other pellets whose visible pixels lie inside this one's full silhouette
        occ = []
        for j, tj in by_id.items():
            if j == i:
                continue
            over = np.count_nonzero(full & (seg == body_of[j]))
            if over > 0.05 * np.count_nonzero(full):
                occ.append((j, tj["state"], over))
        slant_on = [j for j, s, _ in occ if s == "slant"]
        near = []
        tp = np.array(t["position"][:2])
        for k, d in enumerate(dets):
            dist = float(np.hypot(*(np.array(d.position[:2]) - tp))) * 1000
            if dist < 20:
                near.append((round(dist, 1), d.state, matched_det.get(k)))
        near.sort()
        row: dict[str, Any] = {
            "seed": seed, "id": i, "state": t["state"],
            "incl": round(math.degrees(t["inclination"]), 1),
            "touching": len(t["touching"]), "visible": round(visible, 2), "edge": edge,
            "blob": blob, "occluders": [(j, s) for j, s, _ in occ], "slant_on": slant_on,
            "near": near, "found": i not in missed,
        }
        if i in pairs_pos:
            m = pairs_pos[i]
            d = dets[det_of[i]]
            row.update(det_state=m.detected_state, pos_mm=round(m.position_error_mm, 2),
                       axis_deg=None if m.yaw_error_deg is None else round(m.yaw_error_deg, 2),
                       incl_err=round(m.inclination_error_deg, 1),
                       det_incl=round(math.degrees(d.inclination), 1))
        rows.append(row)
    return rows, ms


def cause_missed(r: dict[str, Any]) -> str:
    if r["edge"]:
        return "missed: at the frame edge"
    if r["visible"] < 0.5:
        return "missed: mostly hidden (<50% visible)" + (" under a slant" if r["slant_on"] else "")
    if r["slant_on"]:
        return "missed: a slant lies on it (>=50% visible)"
    if any(n[2] is None for n in r["near"] if n[0] < 15):
        return "missed: an unmatched detection near it (>15 mm off / other pellet)"
    return f"missed: no spare detection within 15 mm (blob {'>=6' if r['blob'] >= 6 else '<6'})"


def cause_state(r: dict[str, Any]) -> str:
    s, d = r["state"], r["det_state"]
    base = f"state {s} -> {d}"
    if s == "slant" and d == "sleeping":
        return base + (" (low incl <20°)" if r["incl"] < 20 else "")
    if s == "slant" and d == "standing":
        return base + (" (steep >=60°)" if r["incl"] >= 60 else "")
    return base


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--pellets", type=int, default=40)
    ap.add_argument("--cache", type=Path, default=CACHE)
    ap.add_argument("--out", type=Path, default=Path("dense_breakdown.md"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    a, b = (int(v) for v in args.seeds.split("-"))
    seeds = list(range(a, b + 1))
    cfg = CellConfig()
    spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
    data = load(cfg, seeds, args.pellets, args.cache)
    truth_all = json.loads(str(data["truth"]))
    model = load_model(cfg)
    rows: list[dict[str, Any]] = []
    cost = []
    with single_threaded():
        for k, seed in enumerate(seeds):
            cam = CameraModel(data["K"][k], np.zeros(5), data["T"][k])
            r, ms = analyse(seed, data["rgb"][k], data["seg"][k], cam, truth_all[k], spec,
                            model, cfg)
            rows += r
            cost.append(ms)
    found = [r for r in rows if r["found"]]
    missed = [r for r in rows if not r["found"]]
    wrong = [r for r in found if r["det_state"] != r["state"]]
    right = [r for r in found if r["det_state"] == r["state"]]
    slant_axis = [r["axis_deg"] for r in found
                  if r["state"] == "slant" and r["axis_deg"] is not None]
    summary = {
        "clustered": len(rows), "recall": len(found) / len(rows),
        "state_acc": len(right) / len(found),
        "sleeping_axis": float(np.mean([r["axis_deg"] for r in found if r["state"] == "sleeping"
                                         and r["axis_deg"] is not None])),
        "slant_axis": float(np.mean(slant_axis)) if slant_axis else None,
        "pos_mm": float(np.mean([r["pos_mm"] for r in found])),
        # found in the right state, the axis within AXIS_BAD_DEG and the place within POS_BAD_MM
        "right": sum(1 for r in right if r["pos_mm"] <= POS_BAD_MM
                     and (r["axis_deg"] is None or r["axis_deg"] <= AXIS_BAD_DEG)) / len(rows),
        "cpu_ms_median": float(np.median(cost)),
    }
    causes = Counter(cause_missed(r) for r in missed) + Counter(cause_state(r) for r in wrong)
    big_axis = [r for r in right if r["axis_deg"] is not None and r["axis_deg"] > AXIS_BAD_DEG]
    big_pos = [r for r in right if r["pos_mm"] > POS_BAD_MM]
    lines = [f"# Dense breakdown, seeds {args.seeds} ({args.pellets} pellets), "
             "nayar + pca_svr + heuristic, clustered (touching) pellets", "",
             "```", json.dumps(summary, indent=1), "```", "",
             "## Causes (missed and wrong state)", "", "| cause | count |", "|---|---|"]
    lines += [f"| {c} | {n} |" for c, n in causes.most_common()]
    lines += ["", f"Right state but axis > {AXIS_BAD_DEG}°: {len(big_axis)} "
              f"(by state {dict(Counter(r['state'] for r in big_axis))}); "
              f"position > {POS_BAD_MM} mm: {len(big_pos)} "
              f"(by state {dict(Counter(r['state'] for r in big_pos))})", ""]

    def table(title: str, rs: list[dict[str, Any]], extra: bool) -> None:
        lines.extend(["", f"## {title} ({len(rs)})", "",
                      "| seed | id | state | incl° | touch | visible | edge | blob | slant on it | "
                      "occluders | det | det incl° | axis° | pos mm | "
                      "near (mm, state, matched to) |",
                      "|" + "---|" * 15])
        for r in rs:
            lines.append(
                f"| {r['seed']} | {r['id']} | {r['state']} | {r['incl']} | {r['touching']} | "
                f"{r['visible']} | {'y' if r['edge'] else ''} | {r['blob']} | {r['slant_on']} | "
                f"{r['occluders']} | {r.get('det_state', '-')} | {r.get('det_incl', '-')} | "
                f"{r.get('axis_deg', '-')} | {r.get('pos_mm', '-')} | {r['near'][:3]} |")

    table("Missed", missed, False)
    table("Wrong state", wrong, True)
    table(f"Right state, axis > {AXIS_BAD_DEG}°", sorted(big_axis, key=lambda r: -r["axis_deg"]),
          True)
    table(f"Right state, position > {POS_BAD_MM} mm", sorted(big_pos, key=lambda r: -r["pos_mm"]),
          True)
    args.out.write_text("\n".join(lines) + "\n")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    print(json.dumps(summary))
    for c, n in causes.most_common():
        print(n, c)


if __name__ == "__main__":
    main()
