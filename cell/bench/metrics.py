"""Figures of the whole-cell bench from recorded runs (pure functions over plain data).

Definitions (ground truth = the simulator's `sim/truth`):

- pick attempt: a `pick.started` (the gripper goes down on a chosen pellet); it succeeds
  when the truth right after the lift (`pick.done`) has a pellet in the gripper.
  Pick-up efficiency = successful attempts / attempts (the paper's figure).
- clearance: pellets at their target at the end / pellets present at the start.
  At its target: in the bin; upright in a grid slot no other pellet shares; upright
  and fully inside a pipe (resting at its bottom) no other pellet shares.
- hole insertion efficiency: pellets fully inside a pipe / insertion attempts (a
  `place.done` of the hole placement, or a failure in its Insert or Release stage).
- perception: every pick-area capture's detections against the truth of that moment
  (Hungarian on xy, 15 mm gate): axis error of sleeping and slant pellets (modulo π),
  position error, state classification accuracy. Apart, the same figures of the aimed
  pellets: the pellet of every pick as its plan saw it (the look it was planned from,
  the truth when the pick began), which is the perception the cell acts on; a doubtful
  detection the cell never picks counts in the first figures, not in these.
  A look kept for a later pick (`perceived` with `kept`) is no capture: its detections
  were counted when they were made.
- cycle time per mode: simulated seconds of the runs / pellets placed; motion share:
  arm-motion seconds / simulated seconds; limit ratio: simulated seconds / the sum of
  Ruckig's minimum-time durations of the motions commanded (1 = the arm at its limits
  all the time, nothing else).
- change-over first try: of the pellets picked lying (sleeping, slant) whose placement
  stood them up, those whose first set-down on the pedestal was re-grasped upright (a
  `changeover` event before any error after the pick, the truth then showing the pellet
  in the gripper within 10 degrees of upright: one caught leaning was carried on as
  upright once, and jammed); set-downs that lay down (`changeover_lying`) are counted
  beside.
- insertion contacts and jams: the guarded descents into a pipe that stopped on contact
  (`insert.contact`, each one re-centred) and the pellets taken out `jammed`.
- nudges: the push-only sweeps of a clutter in which nothing could be picked, by method
  (`apart`: one pellet pushed into free space; `stir`: towards the tray centre), the
  runs that ended stuck and why, and the pellets the run reports skipped.
- every pellet not at its target and every failed pick attempt gets one cause.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from cell.bench.accounting import account, at_target, final_and_layout, shared_slots
from cell.geometry import match_gated
from cell.vision.evaluate import MATCH_GATE_M, axis_diff_deg, true_yaw

# a detection this far off the truth misjudged the pellet (a grasp on it is perception's fault)
MISJUDGED_MM = 4.0
MISJUDGED_DEG = 10.0


def stats(values: Sequence[float]) -> dict[str, float | int | None]:
    """n, mean, median, p95, max of a list (None when empty)."""
    if not values:
        return {"n": 0, "mean": None, "median": None, "p95": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def ratio(num: int, den: int) -> float | None:
    """num / den, None when nothing was tried."""
    return num / den if den else None


# -- perception -------------------------------------------------------------------------
def score_detections(dets: Sequence[dict[str, Any]], truth: Sequence[dict[str, Any]]
                     ) -> tuple[list[dict[str, Any]], int, int]:
    """Pair detections (bus JSON) with the pick-area truth; (pairs, missed, false)."""
    area = [t for t in truth if t["location"] == "pick_area"]
    if not dets or not area:
        return [], len(area), len(dets)
    pairs = []
    for r, c in match_gated([d["position"] for d in dets], [t["position"] for t in area],
                            MATCH_GATE_M):
        d, t = dets[r], area[c]
        pos = float(np.linalg.norm(np.subtract(d["position"], t["position"])) * 1000)
        yaw = None
        if t["state"] != "standing" and d.get("yaw") is not None:
            yaw = axis_diff_deg(float(d["yaw"]), true_yaw(t["quat"]))
        pairs.append({"truth_id": int(t["id"]), "true_state": t["state"],
                      "state": d["state"], "position_mm": pos, "yaw_err_deg": yaw,
                      "true_yaw_deg": math.degrees(true_yaw(t["quat"])),
                      "yaw_deg": None if d.get("yaw") is None else math.degrees(float(d["yaw"])),
                      "touching": bool(t.get("touching"))})
    return pairs, len(area) - len(pairs), len(dets) - len(pairs)


def misjudged(pair: dict[str, Any] | None) -> bool:
    """A detection far enough off its pellet that acting on it can fail."""
    if pair is None:
        return True
    if pair["state"] != pair["true_state"]:
        return True
    return pair["position_mm"] > MISJUDGED_MM or (pair["yaw_err_deg"] or 0.0) > MISJUDGED_DEG


# -- one run ----------------------------------------------------------------------------
def on_plate(pellet: dict[str, Any], layout: dict[str, Any]) -> bool:
    """A pellet's centre over the hole plate (it tipped over a pipe's rim onto it)."""
    holes = (layout or {}).get("holes") or {}
    if "center" not in holes or "size" not in holes:
        return False
    (cx, cy, _), (ex, ey) = holes["center"], holes["size"]
    x, y = pellet["position"][:2]
    return abs(x - cx) <= ex / 2 and abs(y - cy) <= ey / 2


def _cause_of_attempt(error: dict[str, Any] | None, pair: dict[str, Any] | None) -> str:
    code = (error or {}).get("code", "no_pick_done")
    stage = (error or {}).get("stage", "")
    if code == "crowded_grasp":
        return "a neighbour caught in the grasp (let go there)"
    if code in ("grasp_failed", "still_holding") or stage.startswith(("Close", "StillHolding")):
        if misjudged(pair):
            return "perception misjudged the pellet"
        return "grasp slipped" if stage.startswith("StillHolding") else "grasp missed"
    if code in ("unreachable", "self_collision", "outside_workspace"):
        return f"motion refused ({code})"
    if code == "estop":
        return "e-stop"
    return f"pick failed ({code})"


HELD_UPRIGHT_MIN_DEG = 80.0  # a pellet re-grasped upright: its axis this near vertical


def held_upright(rec: dict[str, Any]) -> bool:
    """The truth of a record (if it has one) shows no pellet held off upright."""
    pellets = (rec.get("truth") or {}).get("pellets", [])
    return all(math.degrees(float(t["inclination"])) >= HELD_UPRIGHT_MIN_DEG
               for t in pellets if t.get("location") == "gripper")


def changeover_first_tries(records: Sequence[dict[str, Any]]) -> list[bool]:
    """Per pellet picked lying and then changed over: whether its first set-down stood
    (and the truth, where recorded, shows it held upright after)."""
    first: dict[Any, bool] = {}
    state: str | None = None
    track: Any = None
    pending: Any = None  # the lying pellet in hand, its change-over not decided yet
    for rec in records:
        ev = rec["event"]
        kind = ev.get("kind")
        if kind == "pick.started":
            track, state, pending = ev.get("track"), ev.get("state"), None
        elif kind == "pick.done":
            pending = track if state in ("sleeping", "slant") else None
        elif pending is not None and kind == "changeover":
            first.setdefault(pending, held_upright(rec))
            pending = None
        elif pending is not None and kind == "error" and ev.get("code") != "estop":
            first.setdefault(pending, False)
            pending = None
        elif kind == "place.done":  # placed as it was held: no change-over (the bin)
            pending = None
    return list(first.values())


def run_metrics(run: dict[str, Any], length: float = 0.04) -> dict[str, Any]:
    """Everything one recorded run says: picks, placement, perception, timing, failures."""
    mode = run["mode"]
    records = run["records"]
    initial = (run.get("initial") or {}).get("pellets") or []
    final, layout = final_and_layout(run)
    present = [t for t in initial if t["location"] == "pick_area"]
    failures: Counter[str] = Counter()

    # perception, over every pick-area capture
    pairs_all: list[dict[str, Any]] = []
    missed = false = 0
    last_seen: set[int] = set()
    for rec in records:
        if rec["event"].get("kind") == "perceived" and "truth" in rec:
            pairs, m, f = score_detections(rec["event"].get("pellets", []),
                                           rec["truth"]["pellets"])
            last_seen = {p["truth_id"] for p in pairs}
            if rec["event"].get("kept"):
                continue
            pairs_all += pairs
            missed += m
            false += f

    shared = shared_slots(final)
    by_id = {int(t["id"]): t for t in final}

    def seated(pid: int | None) -> bool:
        return pid is not None and pid in by_id and at_target(by_id[pid], mode, layout, shared,
                                                              length)

    # pick attempts and insertions, in event order
    attempts: list[dict[str, Any]] = []
    held_ids: list[int] = []
    open_attempt: dict[str, Any] | None = None
    insertions: list[int] = []
    for rec in records:
        ev = rec["event"]
        kind = ev.get("kind")
        if kind == "pick.started":
            if open_attempt is not None:
                attempts.append(open_attempt)
            pair = None
            if "truth" in rec:
                ps, _, _ = score_detections(
                    [{"position": ev["position"], "state": ev["state"], "yaw": ev.get("yaw")}],
                    rec["truth"]["pellets"])
                pair = ps[0] if ps else None
            open_attempt = {"state": ev["state"], "pair": pair, "ok": False, "error": None}
        elif kind == "pick.done" and open_attempt is not None:
            held = [t["id"] for t in rec.get("truth", {}).get("pellets", [])
                    if t["location"] == "gripper"]
            open_attempt["ok"] = bool(held) if "truth" in rec else True
            if held:
                held_ids.append(int(held[0]))
            attempts.append(open_attempt)
            open_attempt = None
        elif kind == "error" and open_attempt is not None and open_attempt["error"] is None:
            open_attempt["error"] = ev
        elif kind in ("retry", "done", "stuck") and open_attempt is not None:
            attempts.append(open_attempt)
            open_attempt = None
        if mode == "hole" and kind == "place.done":
            insertions.append(int(seated(held_ids[-1] if held_ids else None)))
        elif mode == "hole" and kind == "error" and ev.get("code") == "not_seated":
            # let go and judged not seated (the event comes from the stage that felt the
            # fingers, NotSeatedError, once the seat check failed): the truth says whether
            # it went in
            insertions.append(int(seated(held_ids[-1] if held_ids else None)))
        elif mode == "hole" and kind == "error" and str(ev.get("stage", "")).startswith(
                ("Insert", "Release")):
            insertions.append(0)
    if open_attempt is not None:
        attempts.append(open_attempt)
    for a in attempts:
        if not a["ok"]:
            a["cause"] = _cause_of_attempt(a["error"], a["pair"])
            failures[f"pick: {a['cause']}"] += 1

    # where every pellet ended
    placed = 0
    stuck = any(r["event"].get("kind") == "stuck" for r in records)
    errors = [r["event"] for r in records if r["event"].get("kind") == "error"]
    for t0 in present:
        t = by_id.get(int(t0["id"]))
        if t is None:
            failures["no final truth"] += 1
            continue
        was_held = int(t["id"]) in held_ids
        if at_target(t, mode, layout, shared, length):
            placed += 1
            continue
        loc = t["location"]
        if mode == "hole" and loc == "table" and was_held and on_plate(t, layout):
            cause = "insertion: let go over the rim, on the hole plate"
        elif loc in ("table", "floor"):
            cause = "pellet dropped on the way" if was_held else "knocked off the tray (push)"
        elif loc == "gripper":
            cause = "still in the gripper at the end"
        elif loc == "changeover":
            cause = "left on the change-over plate"
        elif loc == "pick_area":
            if int(t["id"]) not in last_seen:
                cause = "perception missed the pellet"
            elif stuck:
                cause = "case 5: left surrounded"
            elif run.get("timed_out"):
                cause = "run timed out"
            else:
                last = errors[-1]["code"] if errors else "unknown"
                cause = f"run gave up ({last})"
        elif mode == "hole" and loc == "hole":
            cause = "insertion jammed (not seated)"
        elif mode == "grid" and loc == "grid":
            cause = "not upright in a free slot"
        else:
            cause = f"ended in {loc}"
        failures[f"pellet: {cause}"] += 1

    report = run.get("report") or {}
    totals = report.get("totals") or {}
    ok_picks = sum(a["ok"] for a in attempts)
    return {
        "mode": mode, "seed": run["seed"], "present": len(present), "placed": placed,
        "attempts": len(attempts), "picks_ok": ok_picks, "insertions": insertions,
        "pairs": pairs_all, "missed": missed, "false": false,
        "pick_yaw_err_deg": [a["pair"]["yaw_err_deg"] for a in attempts
                             if a["pair"] and a["pair"]["yaw_err_deg"] is not None],
        "aimed": [a["pair"] for a in attempts if a["pair"]],
        "aimed_unmatched": sum(a["pair"] is None for a in attempts),
        "sim_time_s": float(totals.get("sim_time_s") or 0.0),
        "motion_s": float(totals.get("motion_s") or 0.0),
        "min_motion_s": float(totals.get("min_motion_s") or 0.0),
        "perception_ms": totals.get("perception_ms"),
        "wall_s": float(run.get("wall_s") or 0.0),
        "report_placed": int(totals.get("placed") or 0),
        "accounting": account(run, length),
        "failures": dict(failures),
        "changeover_first": changeover_first_tries(records),
        "set_downs": sum(r["event"].get("kind") == "changeover" or (
            r["event"].get("kind") == "error" and r["event"].get("code") == "changeover_lying")
            for r in records),
        "set_downs_lying": sum(r["event"].get("kind") == "error"
                               and r["event"].get("code") == "changeover_lying"
                               for r in records),
        "insert_contacts": sum(r["event"].get("kind") == "insert.contact" for r in records),
        "nudges": dict(Counter(r["event"].get("method", "stir") for r in records
                               if r["event"].get("kind") == "nudge")),
        "stuck_why": [r["event"].get("why", "") for r in records
                      if r["event"].get("kind") == "stuck"],
        "report_skipped": int(totals.get("skipped") or 0),
        "jams": sum(r["event"].get("kind") == "error" and r["event"].get("code") == "jammed"
                    for r in records),
        # every placed pellet's cycle by stage, in placing order (the report's view)
        "breakdowns": [pel["breakdown_s"] for pel in report.get("pellets", [])
                       if pel.get("breakdown_s")],
    }


def mean_breakdown(parts: list[dict[str, float]]) -> dict[str, float] | None:
    """The mean placed pellet's cycle by stage (the report's stages; they add up to it)."""
    if not parts:
        return None
    stages = list(dict.fromkeys(k for b in parts for k in b))
    return {k: sum(b.get(k, 0.0) for b in parts) / len(parts) for k in stages}


def perception_figures(pairs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Axis error (all lying pellets, and by true state), position error and state accuracy
    of scored detections."""
    yaw = [p["yaw_err_deg"] for p in pairs if p["yaw_err_deg"] is not None]
    return {
        "orientation_error_deg": {**stats(yaw), "by_state": {
            s: stats([p["yaw_err_deg"] for p in pairs
                      if p["true_state"] == s and p["yaw_err_deg"] is not None])
            for s in ("sleeping", "slant")}},
        "position_error_mm": stats([p["position_mm"] for p in pairs]),
        "classification_accuracy": ratio(sum(p["state"] == p["true_state"] for p in pairs),
                                         len(pairs)),
    }


# -- the whole bench --------------------------------------------------------------------
def aggregate(runs: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The bench's figures over per-run metrics (see the module docstring)."""
    runs = list(runs)
    pairs = [p for r in runs for p in r["pairs"]]
    failures: Counter[str] = Counter()
    for r in runs:
        failures.update(r["failures"])
    modes = sorted({r["mode"] for r in runs})
    cycle, pph, floor = {}, {}, {}
    for m in modes:
        rs = [r for r in runs if r["mode"] == m]
        placed = sum(r["placed"] for r in rs)
        sim = sum(r["sim_time_s"] for r in rs)
        cycle[m] = sim / placed if placed else None
        pph[m] = 3600.0 * placed / sim if sim else None
        floor_m = sum(r.get("floor_s") or 0.0 for r in rs)
        floor[m] = sim / floor_m if floor_m else None
    breakdown = {m: mean_breakdown([b for r in runs if r["mode"] == m
                                    for b in r.get("breakdowns", [])]) for m in modes}
    sim_all = sum(r["sim_time_s"] for r in runs)
    floor_all = sum(r.get("floor_s") or 0.0 for r in runs)
    placed_all = sum(r["placed"] for r in runs)
    motion = sum(r["motion_s"] for r in runs)
    min_motion = sum(r["min_motion_s"] for r in runs)
    perc = [float(r["perception_ms"]) for r in runs if r["perception_ms"] is not None]
    attempts = sum(r["attempts"] for r in runs)
    hole_runs = [r for r in runs if r["mode"] == "hole"]
    return {
        "pellets": sum(r["present"] for r in runs),
        "placed": placed_all,
        "pick_attempts": attempts,
        "pick_efficiency": ratio(sum(r["picks_ok"] for r in runs), attempts),
        "clearance": ratio(placed_all, sum(r["present"] for r in runs)),
        "hole_insertion_efficiency": ratio(sum(sum(r["insertions"]) for r in hole_runs),
                                           sum(len(r["insertions"]) for r in hole_runs)),
        "insertion_attempts": sum(len(r["insertions"]) for r in hole_runs),
        "insert_contacts": sum(r.get("insert_contacts", 0) for r in runs),
        "nudges": dict(sum((Counter(r.get("nudges", {})) for r in runs), Counter())),
        "stuck": [f"{r['mode']} seed {r['seed']}: {w}" for r in runs
                  for w in r.get("stuck_why", [])],
        "skipped": sum(r.get("report_skipped", 0) for r in runs),
        "jams": sum(r.get("jams", 0) for r in runs),
        "changeover_first_try": ratio(sum(sum(r.get("changeover_first", [])) for r in runs),
                                      sum(len(r.get("changeover_first", [])) for r in runs)),
        "changeover_pellets": sum(len(r.get("changeover_first", [])) for r in runs),
        "set_downs": sum(r.get("set_downs", 0) for r in runs),
        "set_downs_lying": sum(r.get("set_downs_lying", 0) for r in runs),
        **perception_figures(pairs),
        "aimed": {**perception_figures([p for r in runs for p in r.get("aimed", [])]),
                  "unmatched": sum(r.get("aimed_unmatched", 0) for r in runs)},
        "classification_confusion": {
            s: dict(Counter(p["state"] for p in pairs if p["true_state"] == s))
            for s in ("standing", "sleeping", "slant")},
        "detections": {"matched": len(pairs), "missed": sum(r["missed"] for r in runs),
                       "false": sum(r["false"] for r in runs)},
        "cycle_time_s": cycle,
        "cycle_breakdown_s": breakdown,
        "picks_per_hour": {"all": 3600.0 * placed_all / sim_all if sim_all else None, **pph},
        "motion_share": motion / sim_all if sim_all else None,
        "limit_ratio": sim_all / min_motion if min_motion else None,
        # the cycle over the task's stated lower bound (cell/bench/floor.py), all and by mode
        "floor_ratio": {"all": sim_all / floor_all if floor_all else None, **floor},
        "perception_ms": {"median": float(np.median(perc)) if perc else None,
                          "runs": len(perc)},
        "sim_time_s": sim_all,
        "wall_time_s": sum(r["wall_s"] for r in runs),
        "failures": dict(failures.most_common()),
        "accounting": {
            "present": sum(r["accounting"]["present"] for r in runs),
            "reported": sum(r["accounting"]["reported"] for r in runs),
            "mismatches": [f"{r['mode']} seed {r['seed']}: {m}" for r in runs
                           for m in r["accounting"]["mismatches"]],
        },
        "trials": {
            "pick_yaw_err_deg": [e for r in runs for e in r["pick_yaw_err_deg"]],
            "yaw_true_vs_pred_deg": [[p["true_yaw_deg"], p["yaw_deg"]] for p in pairs
                                     if p["yaw_err_deg"] is not None],
            "insertions": [i for r in hole_runs for i in r["insertions"]],
            "timeline": {f"{r['mode']} seed {r['seed']}": r.get("breakdowns", [])
                         for r in runs},
        },
    }
