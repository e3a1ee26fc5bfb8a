"""Accounting: the run report against the truth, pellet by pellet, on hand-made records."""

from __future__ import annotations

from typing import Any

from cell.bench.accounting import account, bodies_of_tracks
from tests.cell.test_bench_metrics import LAYOUT, pellet, rec

T0 = [pellet(0, 0.0, 0.0), pellet(1, 0.05, 0.0), pellet(2, -0.05, 0.0), pellet(3, 0.0, 0.06)]
HELD = [[{**p, "location": "gripper"} if p["id"] == k else p for p in T0] for k in range(4)]


def line(track: int, result: str, x: float, y: float) -> dict[str, Any]:
    return {"id": track, "result": result, "position": [x, y, 0.01], "attempts": 1}


def run(lines: list[dict[str, Any]], final: list[dict[str, Any]],
        records: list[dict[str, Any]]) -> dict[str, Any]:
    return {"mode": "bin", "seed": 1, "records": records, "initial": {"pellets": T0},
            "final": {"pellets": final, "layout": LAYOUT}, "report": {"pellets": lines}}


PICKS = [rec("pick.started", None, track=10), rec("pick.done", HELD[0]),
         rec("pick.started", None, track=11), rec("pick.done", HELD[1])]
# 0 and 1 in the bin, 2 knocked off the tray, 3 left (placement full)
FINAL = [{**T0[0], "location": "bin"}, {**T0[1], "location": "bin"},
         {**T0[2], "position": [0.4, 0.0, 0.01], "location": "table"}, T0[3]]
LINES = [line(10, "placed", 0.0, 0.0), line(11, "placed", 0.05, 0.0),
         line(12, "failed", -0.05, 0.0), line(13, "skipped", 0.001, 0.06)]


def test_tracks_are_tied_to_the_pellet_their_pick_lifted() -> None:
    # a pick that lifted nothing ties nothing; a later one of the same track does
    records = [rec("pick.started", None, track=5), rec("pick.done", T0),
               rec("pick.started", None, track=5), rec("pick.done", HELD[2])]
    assert bodies_of_tracks(records) == {5: 2}


def test_a_report_that_says_what_happened_agrees() -> None:
    out = account(run(LINES, FINAL, PICKS))
    assert out == {"present": 4, "reported": 4, "mismatches": []}


def test_a_phantom_line_and_a_pellet_on_no_line_are_named() -> None:
    phantom = line(14, "failed", -0.08, 0.08)  # nothing was ever there
    out = account(run([*LINES[:3], phantom], FINAL, PICKS))
    assert out["mismatches"] == ["track 14 (failed) is no pellet of the truth",
                                 "pellet 3 (ends in pick_area) is on 0 report lines []"]


def test_a_pellet_seen_again_after_a_move_is_one_pellet() -> None:
    # track 12 was pellet 0, dropped back in the tray; track 10 picked it again
    records = [rec("pick.started", None, track=12), rec("pick.done", HELD[0]), *PICKS]
    out = account(run([*LINES, line(15, "failed", 0.0, 0.0)], FINAL, records))
    assert "pellet 0 (ends in bin) is on 2 report lines [10, 12]" in out["mismatches"]


def test_a_result_the_truth_does_not_show_is_named() -> None:
    final = [FINAL[0], {**FINAL[1], "location": "table"}, *FINAL[2:]]
    out = account(run(LINES, final, PICKS))
    assert out["mismatches"] == ["track 11 reported placed, pellet 1 is in table"]
