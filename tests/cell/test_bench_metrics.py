"""Whole-cell bench metrics on hand-made run records (events + truth), no processes."""

from __future__ import annotations

import math
from typing import Any

import pytest

from cell.bench.accounting import at_target, placed_ids
from cell.bench.metrics import aggregate, run_metrics, score_detections

LAYOUT = {"holes": {"bottom_z": 0.01}}


def pellet(i: int, x: float, y: float, loc: str = "pick_area", state: str = "sleeping",
           yaw: float = 0.0, z: float = 0.01, slot: int | None = None) -> dict[str, Any]:
    """A truth record: a pellet whose axis points at `yaw` (sleeping) or up (standing)."""
    if state == "standing":
        quat, incl = [0.0, 0.0, 0.0, 1.0], math.pi / 2
    else:  # axis (body z) turned to the table: rotate about y by 90°, then about z by yaw
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        r = math.sqrt(0.5)
        quat = [-sy * r, cy * r, sy * r, cy * r]
        incl = 0.0
    rec = {"id": i, "position": [x, y, z], "quat": quat, "state": state, "inclination": incl,
           "location": loc, "touching": []}
    if slot is not None:
        rec["slot"] = slot
    return rec


def det(x: float, y: float, state: str = "sleeping", yaw: float | None = 0.0) -> dict[str, Any]:
    return {"position": [x, y, 0.01], "state": state, "yaw": yaw, "inclination": 0.0}


def rec(kind: str, truth: list[dict[str, Any]] | None = None, **fields: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"event": {"kind": kind, **fields}}
    if truth is not None:
        out["truth"] = {"pellets": truth}
    return out


def test_detections_score_against_the_truth_of_their_moment() -> None:
    truth = [pellet(0, 0.0, 0.0, yaw=0.3), pellet(1, 0.05, 0.0, state="standing", z=0.02),
             pellet(2, 0.3, 0.3, loc="bin")]
    dets = [det(0.001, 0.0, yaw=0.3 + math.radians(2)), det(0.05, 0.0, "standing", None),
            det(-0.08, 0.0)]
    pairs, missed, false = score_detections(dets, truth)
    assert (missed, false) == (0, 1)  # the bin pellet is not in the pick area
    by = {p["truth_id"]: p for p in pairs}
    assert by[0]["yaw_err_deg"] == pytest.approx(2.0, abs=1e-6)
    assert by[0]["position_mm"] == pytest.approx(1.0, abs=1e-6)
    assert by[1]["yaw_err_deg"] is None and by[1]["state"] == "standing"


def test_targets_per_mode() -> None:
    up = pellet(0, 0, 0, loc="hole", state="standing", z=0.03, slot=1)
    assert at_target(up, "hole", LAYOUT, set(), 0.04)
    high = {**up, "position": [0, 0, 0.04]}  # stuck 10 mm above the bottom: not seated
    assert not at_target(high, "hole", LAYOUT, set(), 0.04)
    assert not at_target(up, "hole", LAYOUT, {("hole", 1)}, 0.04)  # shared pipe
    lying = pellet(0, 0, 0, loc="grid", slot=2)
    assert not at_target(lying, "grid", LAYOUT, set(), 0.04)
    assert at_target(pellet(0, 0, 0, loc="bin"), "bin", LAYOUT, set(), 0.04)


def _run() -> dict[str, Any]:
    """Three pellets: one placed, one whose first grasp missed then placed, one knocked off."""
    t0 = [pellet(0, 0.0, 0.0), pellet(1, 0.05, 0.0), pellet(2, -0.05, 0.0)]
    held0 = [{**t0[0], "location": "gripper"}, t0[1], t0[2]]
    held1 = [{**t0[0], "location": "bin"}, {**t0[1], "location": "gripper"}, t0[2]]
    records = [
        rec("perceived", t0, pellets=[det(0.0, 0.0), det(0.05, 0.0, yaw=0.1), det(-0.05, 0.0)]),
        rec("pick.started", t0, position=[0.0, 0.0, 0.01], state="sleeping", yaw=0.0),
        rec("pick.done", held0),
        rec("place.done", held0, mode="bin"),
        rec("pick.started", t0, position=[0.05, 0.0, 0.01], state="sleeping", yaw=0.1),
        rec("error", None, stage="Close", code="grasp_failed", message="empty"),
        rec("retry", None, attempt=1, of=3, stage="Close", code="grasp_failed"),
        rec("pick.started", t0, position=[0.05, 0.0, 0.01], state="sleeping", yaw=0.0),
        rec("pick.done", held1),
        rec("place.done", held1, mode="bin"),
        rec("clear", None),
        rec("done", None, status="SUCCESS"),
    ]
    final = [{**t0[0], "location": "bin"}, {**t0[1], "location": "bin"},
             {**t0[2], "location": "table"}]
    report = {"totals": {"sim_time_s": 60.0, "motion_s": 45.0, "min_motion_s": 30.0,
                         "perception_ms": 25.0, "placed": 2}}
    return {"mode": "bin", "seed": 7, "records": records, "initial": {"pellets": t0},
            "final": {"pellets": final, "layout": LAYOUT}, "report": report, "wall_s": 12.0,
            "timed_out": False}


def test_a_run_gives_picks_clearance_and_causes() -> None:
    m = run_metrics(_run())
    assert (m["present"], m["placed"], m["attempts"], m["picks_ok"]) == (3, 2, 3, 2)
    # the failed grasp aimed at a detection 5.7° off the pellet: not perception's fault
    assert m["failures"] == {"pick: grasp missed": 1, "pellet: knocked off the tray (push)": 1}
    assert len(m["pairs"]) == 3 and m["missed"] == 0


def test_a_look_kept_for_the_next_pick_is_not_scored_again() -> None:
    run = _run()
    first = run["records"][0]
    kept = rec("perceived", first["truth"]["pellets"][1:],
               pellets=first["event"]["pellets"][1:], kept=True)
    run["records"].insert(4, kept)  # after the first place, before the second pick
    m = run_metrics(run)
    assert len(m["pairs"]) == 3 and m["missed"] == 0 and m["false"] == 0


def test_the_aimed_pellets_are_scored_apart_from_the_captures() -> None:
    run = _run()
    look = run["records"][0]["event"]["pellets"]
    look[2] = det(-0.05, 0.0, state="slant")  # a detection no pick acted on, wrong state
    out = aggregate([run_metrics(run)])
    assert out["classification_accuracy"] == pytest.approx(2 / 3)
    aimed = out["aimed"]
    assert aimed["classification_accuracy"] == 1.0 and aimed["unmatched"] == 0
    # the three picks: planned at the pellet's axis, 0.1 rad off it, at it again
    sleeping = aimed["orientation_error_deg"]["by_state"]["sleeping"]
    assert sleeping["n"] == 3
    assert sleeping["mean"] == pytest.approx(math.degrees(0.1) / 3, abs=1e-6)
    assert aimed["orientation_error_deg"]["by_state"]["slant"]["n"] == 0


def test_placed_ids_are_the_pellets_at_their_target() -> None:
    assert placed_ids(_run()) == {0, 1}


def test_aggregate_over_runs() -> None:
    a = run_metrics(_run())
    out = aggregate([a, a])
    assert out["pick_efficiency"] == pytest.approx(4 / 6)
    assert out["clearance"] == pytest.approx(4 / 6)
    assert out["hole_insertion_efficiency"] is None  # no hole run
    assert out["cycle_time_s"] == {"bin": pytest.approx(30.0)}
    assert out["picks_per_hour"]["bin"] == pytest.approx(120.0)
    assert out["motion_share"] == pytest.approx(0.75)
    assert out["limit_ratio"] == pytest.approx(2.0)
    assert out["floor_ratio"] == {"all": None, "bin": None}  # no floor computed for these runs
    assert aggregate([{**a, "floor_s": 24.0}] * 2)["floor_ratio"] == {
        "all": pytest.approx(2.5), "bin": pytest.approx(2.5)}
    assert out["orientation_error_deg"]["n"] == 6
    assert out["classification_accuracy"] == 1.0
    assert out["failures"]["pick: grasp missed"] == 2


def test_the_change_over_first_try_and_the_insertion_contacts_are_counted() -> None:
    records = [
        # track 1, lying: the first set-down lay down, the second stood
        rec("pick.started", track=1, state="sleeping"), rec("pick.done"),
        rec("error", stage="HeldUpright", code="changeover_lying", message=""),
        rec("changeover", upright=True),
        rec("insert.contact", attempt=1), rec("place.done", mode="hole"),
        # track 2, lying: stood at once; track 3 standing: no change-over
        rec("pick.started", track=2, state="slant"), rec("pick.done"),
        rec("changeover", upright=True), rec("place.done", mode="hole"),
        rec("pick.started", track=3, state="standing"), rec("pick.done"),
        rec("insert.contact", attempt=1), rec("insert.contact", attempt=2),
        rec("error", stage="InsertJammed", code="jammed", message=""),
    ]
    run = {**_run(), "mode": "hole", "records": records}
    m = run_metrics(run)
    assert m["changeover_first"] == [False, True]
    assert (m["set_downs"], m["set_downs_lying"]) == (3, 1)
    assert (m["insert_contacts"], m["jams"]) == (3, 1)
    assert m["insertions"][-1] == 0  # the jam is a failed insertion
    out = aggregate([m, m])
    assert out["changeover_first_try"] == pytest.approx(0.5) and out["changeover_pellets"] == 4
    assert (out["insert_contacts"], out["jams"]) == (6, 2)


def test_a_change_over_that_caught_the_pellet_leaning_is_no_first_try() -> None:
    # the controller believed it upright (`changeover`), but the truth then shows the
    # pellet in the gripper 70 degrees over: it jams at the pipe
    def held(incl_deg: float) -> list[dict[str, Any]]:
        return [{"id": 2, "location": "gripper", "inclination": math.radians(incl_deg)},
                {"id": 3, "location": "pick_area", "inclination": 0.0}]

    records = [
        rec("pick.started", track=1, state="sleeping"), rec("pick.done"),
        rec("changeover", held(20.0), upright=True), rec("place.done", mode="hole"),
        rec("pick.started", track=2, state="sleeping"), rec("pick.done"),
        rec("changeover", held(89.5), upright=True), rec("place.done", mode="hole"),
    ]
    assert run_metrics({**_run(), "mode": "hole", "records": records})["changeover_first"] == [
        False, True]


def test_an_insertion_judged_not_seated_is_an_attempt_the_truth_decides() -> None:
    up = pellet(0, 0.0, 0.0, loc="gripper", state="standing", z=0.03)
    records = [
        rec("pick.started", [up], track=0, state="standing", position=[0, 0, 0.03]),
        rec("pick.done", [up]),
        rec("error", None, stage="NotSeatedError", code="not_seated", message="over the rim"),
    ]
    final = [{**up, "location": "table", "position": [0.1, 0.0, 0.02]}]
    plate = {"holes": {**LAYOUT["holes"], "center": [0.1, 0.0, 0.01], "size": [0.2, 0.1]}}
    start = {**up, "location": "pick_area"}
    run = {**_run(), "mode": "hole", "records": records, "initial": {"pellets": [start]},
           "final": {"pellets": final, "layout": plate}}
    m = run_metrics(run)
    assert m["insertions"] == [0]
    assert m["failures"] == {"pellet: insertion: let go over the rim, on the hole plate": 1}
