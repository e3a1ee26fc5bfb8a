"""Markdown tables of a perception benchmark result (`cell.bench.perception`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

STATES = ("standing", "sleeping", "slant")
GROUPS = ("isolated", "clustered")


def _f(v: float | int | None, digits: int = 2) -> str:
    """A number for a table cell ('–' when missing)."""
    if v is None:
        return "–"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A markdown table."""
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _segmentation(run: dict[str, Any]) -> list[str]:
    rows = []
    for m, s in run["segmentation"].items():
        rows.append([m, _f(s["iou"]["mean"], 3), _f(s["iou"]["min"], 3), _f(s["iou"]["p5"], 3),
                     _f(s["regions_per_frame"], 1), _f(s["clusters_per_frame"], 1),
                     _f(s["ms"]["median"], 1)])
    out = _table(["segmentation", "IoU mean", "IoU min", "IoU p5", "regions/frame",
                  "flagged clusters/frame", "ms median"], rows)
    rt = run["regions_by_truth"]
    out += ["", f"Truth per frame: {run['true_pellets_per_frame']:.1f} pellets in the pick area, "
            f"{run['true_clustered_per_frame']:.1f} of them touching another. Nayar regions by "
            "the true pellets they hold (≥ 30 px each) × the segmentation's cluster flag:", ""]
    out += _table(["holds", "flagged single", "flagged cluster"],
                  [[k, str(rt.get(f"{k}/single", 0)), str(rt.get(f"{k}/cluster", 0))]
                   for k in ("none", "one", "several")])
    return out


def _accuracy(run: dict[str, Any]) -> list[str]:
    rows = []
    for name, st in run["pose"].items():
        for g in GROUPS:
            s = st[g]
            a, sl = s["axis_deg"]["sleeping"], s["axis_deg"]["slant"]
            inc = _inclination(s)
            p = s["position_mm"]["all"]
            rows.append([name, g, str(s["true"]), _pct(s["recall"]), _pct(s["state_accuracy"]),
                         f"{_f(a['mean'])} / {_f(a['median'])} / {_f(a['p95'])} ({a['n']})",
                         f"{_f(sl['mean'])} / {_f(sl['median'])} / {_f(sl['p95'])} ({sl['n']})",
                         f"{_f(inc['mean'])} / {_f(inc['median'])} / {_f(inc['p95'])} ({inc['n']})",
                         f"{_f(p['mean'])} / {_f(p['p95'])}"])
    return _table(["config", "true pellets", "n", "recall", "state acc",
                   "sleeping axis ° mean / median / p95 (n)",
                   "slant axis ° mean / median / p95 (n)",
                   "slant inclination ° mean / median / p95 (n)", "position mm mean / p95"], rows)


def _inclination(group: dict[str, Any]) -> dict[str, Any]:
    """The slant inclination error summary of a group (empty for results without it)."""
    empty = {"n": 0, "mean": None, "median": None, "p95": None}
    return dict(group.get("inclination_deg", {}).get("slant", empty))


def _position(run: dict[str, Any]) -> list[str]:
    rows = []
    for name, st in run["pose"].items():
        for g in GROUPS:
            cells = []
            for s in STATES:
                p = st[g]["position_mm"][s]
                cells.append(f"{_f(p['mean'])} / {_f(p['p95'])} ({p['n']})")
            rows.append([name, g, *cells])
    return _table(["config", "true pellets", *(f"{s} mm mean / p95 (n)" for s in STATES)], rows)


def _methods(run: dict[str, Any]) -> list[str]:
    rows = []
    for name, st in run["pose"].items():
        for meth, m in st["by_method"].items():
            a, p = m["sleeping_axis_deg"], m["position_mm"]
            rows.append([name, meth, str(m["detections"]), str(m["matched"]), str(m["false"]),
                         f"{m['isolated']} / {m['clustered']}", _pct(m["state_accuracy"]),
                         f"{_f(a['mean'])} / {_f(a['p95'])} ({a['n']})",
                         f"{_f(p['mean'])} / {_f(p['p95'])}"])
        rows.append([name, "**all**", "", "", f"{st['false_detections']} "
                     f"({st['false_in_cluster']} in clusters)", "", "", "", ""])
    return _table(["config", "Detection.method", "detections", "matched", "false",
                   "matched isolated / clustered", "state acc", "sleeping axis ° mean / p95 (n)",
                   "position mm mean / p95"], rows)


def _confusion(run: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for name, st in run["pose"].items():
        rows = []
        for g in GROUPS:
            c = st[g]["confusion"]
            for s in STATES:
                rows.append([f"{name} {g}", s, *(str(c[s][d]) for d in (*STATES, "missed"))])
        out += _table(["config", "true \\ detected", *STATES, "missed"], rows) + [""]
    return out[:-1]


def _latency(result: dict[str, Any]) -> list[str]:
    rows = []
    for run in (result["main"], result["dense"]):
        if run is None:
            continue
        seg = run["segmentation"]
        cells = [f"{_f(st['pose_ms']['median'], 1)} / {_f(st['frame_ms']['median'], 1)}"
                 for st in run["pose"].values()]
        rows.append([str(run["pellets"]), str(run["scenes"]), _f(seg["nayar"]["ms"]["median"], 1),
                     _f(seg["otsu"]["ms"]["median"], 1), *cells])
    names = list(result["main"]["pose"])
    return _table(["pellets", "scenes", "segment nayar ms", "segment otsu ms",
                   *(f"{n} pose / total ms" for n in names)], rows)


def _dense(run: dict[str, Any]) -> list[str]:
    rows = []
    for name, st in run["pose"].items():
        for g in GROUPS:
            s = st[g]
            rows.append([name, g, str(s["true"]), _pct(s["recall"]), _pct(s["state_accuracy"]),
                         _f(s["axis_deg"]["sleeping"]["mean"]), _f(s["axis_deg"]["slant"]["mean"]),
                         _f(_inclination(s)["mean"]), _f(s["position_mm"]["all"]["mean"])])
    return _table(["config", "true pellets", "n", "recall", "state acc", "sleeping axis ° mean",
                   "slant axis ° mean", "slant inclination ° mean", "position mm mean"], rows)


def _side_view(sv: dict[str, Any]) -> list[str]:
    n, doubted, acc = sv["detections"], sv["doubted"], sv["state_accuracy"]
    w = sv["wrong_if"]
    kinds = ("right", "wrong", "false")
    return [
        f"A second view {sv['offset_m'] * 1000:.0f} mm along +x (`camera.side_view_offset`), "
        f"{sv['config']}: the cell picks a clustered pellet once both views agree on it "
        f"(`tree.confirm_clustered`). Wrong: the state, or the place {w['position_mm']:.0f} mm "
        f"or the axis {w['axis_deg']:.0f}° off; false: no true pellet there.", "",
        *_table(["clustered detections", *kinds, *(f"{k} doubted" for k in kinds),
                 "state acc, all", "state acc, confirmed", "confirmed"],
                [[str(sum(n.values())), *(str(n[k]) for k in kinds),
                  *(f"{doubted[k]} ({_pct(sv['doubted_share'][k])})" for k in kinds),
                  _pct(acc["all"]), _pct(acc["confirmed"]), _pct(sv["confirmed_share"])]]),
        "", *_second_side(sv.get("second_side")),
        "", "Clustered pellets both views saw alike and right, posed by each view and by the "
        "two averaged (the axis modulo π, the place):", "",
        *_table(["true state", "n", "axis ° mean: pick view / side view / both",
                 "position mm mean: pick view / side view / both"],
                [[state, str(e["main"]["position_mm"]["n"]),
                  " / ".join(_f(e[v]["axis_deg"]["mean"]) for v in ("main", "side", "both")),
                  " / ".join(_f(e[v]["position_mm"]["mean"]) for v in ("main", "side", "both"))]
                 for state, e in sv["confirmed_errors"].items()]),
    ]


def _second_side(ss: dict[str, Any] | None) -> list[str]:
    """The detections the side view doubted, as one side look and as two take them on."""
    if not ss:
        return []
    kinds = ("right", "wrong", "false", "unseen")
    rows: list[tuple[str, dict[str, int]]] = [
        ("the side view's detection (one side look: the pick takes it)", ss["side"]),
        ("the second side view's, where it agrees with either look (confirmed)",
         ss["confirms"]),
        ("the second side view's, where it agrees with neither (doubtful still)", ss["doubts"]),
        ("not seen from the second side view", ss["unseen"])]
    return [
        "The doubted detections, looked at once more from as far along +y (the second side "
        "view, `tree.side_looks` 2): which detection of each the cell would go on, judged "
        "against the truth:", "",
        *_table(["detection", "n", *kinds],
                [[name, str(sum(c.values())), *(str(c.get(k, 0)) for k in kinds)]
                 for name, c in rows]),
    ]


def _worst(run: dict[str, Any], config: str) -> list[str]:
    st = run["pose"][config]
    rows = [[str(m["seed"]), str(m["id"]), m["group"], m["true_state"], m["state"], m["method"],
             _f(m["inclination_deg"], 1), _f(m["axis_deg"]), _f(m["position_mm"])]
            for m in st["worst_axis"][:8]]
    return _table(["seed", "id", "true pellet", "true state", "detected", "method",
                   "true incl °", "axis °", "position mm"], rows)


def format_report(result: dict[str, Any]) -> str:
    """The benchmark result as markdown tables."""
    s = result["setup"]
    main = result["main"]
    lines = [
        f"perception bench: {s['scenes']} scenes (seeds {s['seed']}..{s['seed'] + s['scenes'] - 1})"
        f" × {s['pellets']} pellets, {s['width']}x{s['height']} capture-pose frames "
        f"({s['capture_height_m']:.2f} m, fov {s['fov_deg']:.0f}°).",
        f"Camera: {s['camera']}. Threads: {s['threads']}. Wall {s['wall_s']:.0f} s.",
        "Configs (isolated + cluster method): "
        + ", ".join(f"{k} = {v['isolated']} + {v['cluster']}" for k, v in s["configs"].items())
        + ". True pellets: 'clustered' = touching another pellet in the sim.",
        "", "### Segmentation", "", *_segmentation(main),
        "", "### Pose accuracy (by true pellet)", "", *_accuracy(main),
        "", "### Position error by true state", "", *_position(main),
        "", "### By Detection.method (which method posed what)", "",
        "SVD and PCA+SVR pose single regions only; clusters (and single regions one "
        "pellet's silhouette does not explain: IoU < 0.85) go to the cluster method; "
        "'hough' = isolated standing.", "", *_methods(main),
        "", "### State confusion (true × detected)", "", *_confusion(main),
        "", "### Latency (median ms per frame, single-threaded)", "", *_latency(result),
    ]
    if result["dense"] is not None:
        d = result["dense"]
        lines += ["", f"### Dense clutter: {d['scenes']} scenes × {d['pellets']} pellets", "",
                  *_dense(d)]
        if d.get("side_view") is not None:
            lines += ["", *_side_view(d["side_view"])]
    h = result["holes"]
    if h is not None:
        e = h["error_mm"]
        lines += ["", f"### Holes ({h['frames']} straight-down views of the hole plate, "
                  f"{h['height_m']:.2f} m above the pipe tops, seeded light)", "",
                  *_table(["true holes", "detected", "matched (< d/4)", "recall", "false",
                           "centre error mm mean / p95 / max", "ms median"],
                          [[str(h["true_per_frame"] * h["frames"]), str(h["detected"]),
                            str(h["matched"]), _pct(h["recall"]), str(h["false"]),
                            f"{_f(e['mean'], 3)} / {_f(e['p95'], 3)} / {_f(e['max'], 3)}",
                            _f(h["ms"]["median"], 1)]])]
    lines += ["", "### Issue-3 gates", "",
              *_table(["gate", "value", "limit", ""],
                      [[g["name"], _f(g["value"], 3), f"{g['op']} {g['limit']}",
                        "PASS" if g["pass"] else "**FAIL**"] for g in result["gates"]]),
              "", "### Gap to the targets", "",
              *_table(["figure", "value", "target", "gap", ""],
                      [[t["name"], _f(t["value"], 3), f"{t['op']} {t['target']}",
                        _f(t["gap"], 3), "met" if t["met"] else "not met"]
                       for t in result["targets"]])]
    first = next(iter(main["pose"]), None)
    if first is not None:
        lines += ["", f"### Worst axis errors ({first})", "", *_worst(main, first)]
    return "\n".join(lines)
