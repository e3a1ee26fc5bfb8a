"""The whole-cell bench's markdown table and PNG plots (paper Figs 7–8, 27 and 28)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

PAPER = {"pick_efficiency": 0.9733, "hole_insertion_efficiency": 0.946,
         "orientation_error_deg": 1.67}
AIM = {"pick_efficiency": 0.995, "hole_insertion_efficiency": 0.99,
       "orientation_error_deg": 0.5}


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.2f} %"


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "–" if v is None else format(v, fmt)


def format_markdown(result: dict[str, Any]) -> str:
    """The bench's figures as markdown: beside the paper's, then timing, failures, baselines."""
    r = result
    o, p = r["orientation_error_deg"], r["position_error_mm"]
    modes = ", ".join(f"{m}: {n}" for m, n in r["pellets_by_mode"].items())
    lines = [
        f"cell bench ({r['preset']}): {r['scenes']} scenes, seed {r['seed']}, "
        f"{r['pellets']} pellets ({modes}); wall {r['wall_time_s']:.0f} s",
        "",
        "| figure | monopick | paper | aim |",
        "|---|---|---|---|",
        f"| pick-up efficiency (successful picks / attempts) | {_pct(r['pick_efficiency'])} "
        f"({r['pick_attempts']} attempts) | 97.33 % | ≥ 99.5 % |",
        f"| clearance (pellets placed / present) | {_pct(r['clearance'])} "
        f"({r['placed']}/{r['pellets']}) | – | 100 % |",
        f"| hole insertion (seated in a pipe / attempts) | "
        f"{_pct(r['hole_insertion_efficiency'])} ({r['insertion_attempts']} attempts) "
        f"| 94.6 % | ≥ 99 % |",
        f"| change-over: pellets stood up at the first set-down | "
        f"{_pct(r.get('changeover_first_try'))} ({r.get('changeover_pellets', 0)} pellets; "
        f"{r.get('set_downs_lying', 0)} of {r.get('set_downs', 0)} set-downs lay down) "
        f"| – | ≥ 95 % |",
        f"| insertion: guarded descents stopped on contact / pellets taken out jammed | "
        f"{r.get('insert_contacts', 0)} / {r.get('jams', 0)} | – | – |",
        "| orientation error, sleeping + slant, every detection of every look (mean / p95) "
        f"| {_num(o['mean'])}° / {_num(o['p95'])}° (n {o['n']}) | 1.67° | ≤ 0.5° |",
        "| position error, every detection (mean / p95) "
        f"| {_num(p['mean'])} mm / {_num(p['p95'])} mm | – | ≤ 1 mm |",
        f"| state classification accuracy, every detection | "
        f"{_pct(r['classification_accuracy'])} | – | – |",
        *_aimed_rows(r.get("aimed")),
        "",
        "| placement | cycle time per placed pellet (sim s) | picks per hour |",
        "|---|---|---|",
    ]
    for m, c in r["cycle_time_s"].items():
        lines.append(f"| {m} | {_num(c, '.1f')} | {_num(r['picks_per_hour'].get(m), '.0f')} |")
    lines += [
        f"| all | {_num(r['sim_time_s'] / r['placed'] if r['placed'] else None, '.1f')} | "
        f"{_num(r['picks_per_hour']['all'], '.0f')} |",
        "",
        *_breakdown_table(r.get("cycle_breakdown_s") or {}),
        f"Arm moving: {_pct(r['motion_share'])} of the cycle; cycle / Ruckig minimum-time "
        f"motion: {_num(r['limit_ratio'])}×; cycle / the task's lower bound (floor): "
        f"{_num((r.get('floor_ratio') or {}).get('all'))}× (" + ", ".join(
            f"{m} {_num(v)}×" for m, v in (r.get("floor_ratio") or {}).items() if m != "all")
        + f"); perception {_num(r['perception_ms']['median'], '.1f')}"
        f" ms per frame (median of the runs' medians); detections matched "
        f"{r['detections']['matched']}, missed {r['detections']['missed']}, "
        f"false {r['detections']['false']}.",
        "",
        "Sleeping / slant axis error: " + ", ".join(
            f"{s} {_num(v['mean'])}° mean, {_num(v['p95'])}° p95 (n {v['n']})"
            for s, v in o["by_state"].items()),
        "",
        "State classification (true → detected): " + "; ".join(
            f"{t}: " + ", ".join(f"{d} {n}" for d, n in sorted(row.items()))
            for t, row in r.get("classification_confusion", {}).items()),
        "",
        "Nudges of a blocked clutter: " + (", ".join(
            f"{n} {m}" for m, n in sorted((r.get("nudges") or {}).items())) or "none")
        + f"; pellets the runs report skipped: {r.get('skipped', 0)}"
        + "".join(f"; ended stuck: {w}" for w in r.get("stuck") or []) + ".",
        "",
        "### Failures by cause",
        "",
        "| cause | count |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v} |" for k, v in r["failures"].items()] or ["| none | 0 |"]
    acc = r.get("accounting")
    if acc:
        lines += ["", "### Every pellet accounted for (the run reports against the truth)", "",
                  f"{acc['present']} pellets present, {acc['reported']} report lines, "
                  f"{len(acc['mismatches'])} disagreements" + (":" if acc["mismatches"] else ".")]
        lines += [f"- {m}" for m in acc["mismatches"]]
    base = r.get("baselines") or {}
    if base:
        lines += ["", "### Baselines (same run)", ""]
        seg = base.get("segmentation") or {}
        if seg:
            lines += ["| segmentation | IoU mean | IoU min | ms per frame |", "|---|---|---|---|"]
            lines += [f"| {k} | {_num(v['iou_mean'], '.3f')} | {_num(v['iou_min'], '.3f')} | "
                      f"{_num(v['ms'], '.1f')} |" for k, v in seg.items()]
            lines.append("")
        orient = base.get("orientation") or {}
        if orient:
            lines += ["| sleeping-pellet axis | isolated ° mean / p95 (n) | clustered ° mean / p95 "
                      "(n) | position mm (isolated / clustered) | pose ms per frame |",
                      "|---|---|---|---|---|"]
            for k, v in orient.items():
                iso, clu = v.get("isolated") or {}, v.get("clustered") or {}
                lines.append(
                    f"| {k} | {_num(iso.get('mean'))} / {_num(iso.get('p95'))} "
                    f"({iso.get('n', 0)}) | {_num(clu.get('mean'))} / {_num(clu.get('p95'))} "
                    f"({clu.get('n', 0)}) | {_num(v.get('position_mm_isolated'))} / "
                    f"{_num(v.get('position_mm_clustered'))} | {_num(v.get('ms'), '.1f')} |")
        if base.get("database_table"):
            lines += ["", str(base["database_table"])]
    return "\n".join(lines) + "\n"


def _aimed_rows(a: dict[str, Any] | None) -> list[str]:
    """The figures rows of the picked pellets as their plans saw them."""
    if not a:
        return []
    by = a["orientation_error_deg"]["by_state"]
    return [
        f"| the picked pellets as planned: state / sleeping axis / slant axis / position "
        f"(means) | {_pct(a['classification_accuracy'])} / {_num(by['sleeping']['mean'])}° "
        f"(n {by['sleeping']['n']}) / {_num(by['slant']['mean'])}° (n {by['slant']['n']}) / "
        f"{_num(a['position_error_mm']['mean'])} mm"
        + (f"; {a['unmatched']} aimed at no pellet" if a.get("unmatched") else "")
        + " | – | ≥ 98 % / ≤ 1° / ≤ 1° / ≤ 1 mm (dense) |"]


def _breakdown_table(by_mode: dict[str, dict[str, float] | None]) -> list[str]:
    """Mean cycle per placed pellet by stage (sim s), one row per mode."""
    rows = {m: b for m, b in by_mode.items() if b}
    if not rows:
        return []
    stages = list(dict.fromkeys(k for b in rows.values() for k in b))
    lines = ["| cycle by stage (sim s per placed pellet) | " + " | ".join(stages) + " | sum |",
             "|---|" + "---|" * (len(stages) + 1)]
    for m, b in rows.items():
        lines.append(f"| {m} | " + " | ".join(_num(b.get(k, 0.0), '.2f') for k in stages)
                     + f" | {_num(sum(b.values()), '.2f')} |")
    return [*lines, ""]


STAGE_COLOURS = {"view_move": "tab:blue", "capture": "tab:cyan", "perception": "tab:purple",
                 "planning": "tab:pink", "push": "tab:orange", "pick": "tab:red",
                 "changeover": "tab:olive", "place": "tab:green", "gripper": "tab:brown",
                 "waiting": "tab:gray"}


def timeline_plot(name: str, breakdowns: list[dict[str, float]], path: Path) -> Path:
    """One bar per placed pellet, its cycle split by stage (sim s)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    left = [0.0] * len(breakdowns)
    stages = list(dict.fromkeys(k for b in breakdowns for k in b))
    for stage in stages:
        widths = [b.get(stage, 0.0) for b in breakdowns]
        ax.barh(range(1, len(breakdowns) + 1), widths, left=left, label=stage,
                color=STAGE_COLOURS.get(stage))
        left = [x + w for x, w in zip(left, widths, strict=True)]
    ax.invert_yaxis()
    ax.set(xlabel="sim s", ylabel="placed pellet", title=f"Cycle by stage: {name}")
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    _save(fig, path)
    return path


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(result: dict[str, Any], folder: Path) -> list[Path]:
    """Orientation error per trial (Fig 28), actual vs predicted (Figs 7–8), holes (Fig 27)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    out: list[Path] = []
    trials = result.get("trials") or {}

    err = trials.get("pick_yaw_err_deg") or []
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(range(1, len(err) + 1), err, "o-", ms=3, lw=0.8, label="monopick")
    ax.axhline(PAPER["orientation_error_deg"], color="r", ls="--", lw=1,
               label="paper mean 1.67°")
    ax.set(xlabel="pick trial (sleeping and slant pellets)", ylabel="axis error (°)",
           title="Orientation error per pick (cf. paper Fig 28)")
    ax.legend()
    out.append(folder / "orientation_error_per_trial.png")
    _save(fig, out[-1])

    pts = trials.get("yaw_true_vs_pred_deg") or []
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    if pts:
        xs, ys = zip(*pts, strict=True)
        ax.scatter(xs, ys, s=6)
    ax.plot([0, 180], [0, 180], "k--", lw=0.8)
    ax.set(xlim=(0, 180), ylim=(0, 180), xlabel="actual axis yaw (°)",
           ylabel="predicted axis yaw (°)", title="Actual vs predicted (cf. Figs 7–8)")
    out.append(folder / "orientation_actual_vs_predicted.png")
    _save(fig, out[-1])

    holes = trials.get("insertions") or []
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if holes:
        cum = [sum(holes[: k + 1]) / (k + 1) * 100 for k in range(len(holes))]
        ax.bar(range(1, len(holes) + 1), [100 * h for h in holes], color="tab:green",
               alpha=0.4, label="seated (1) / not (0)")
        ax.plot(range(1, len(holes) + 1), cum, "b-", label="running success rate")
    ax.axhline(100 * PAPER["hole_insertion_efficiency"], color="r", ls="--", lw=1,
               label="paper 94.6 %")
    ax.set(xlabel="insertion trial", ylabel="%", ylim=(0, 105),
           title="Hole insertion (cf. paper Fig 27)")
    ax.legend(loc="lower right")
    out.append(folder / "hole_insertion.png")
    _save(fig, out[-1])
    for name, breakdowns in (trials.get("timeline") or {}).items():
        if breakdowns:
            slug = name.replace(" ", "_")
            out.append(timeline_plot(name, breakdowns, folder / f"timeline_{slug}.png"))
    logger.info("plots: %s", ", ".join(str(p) for p in out))
    return out
