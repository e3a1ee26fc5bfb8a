"""Every pellet of a recorded run accounted for: the run report against the truth, pellet by pellet.

The report knows pellets as tracks; the truth knows bodies. A track is tied to its body
by the truth right after its pick (the body in the gripper at `pick.done`); a track
never picked is tied by its last seen position to a body still in the pick area. Then
each report line must say what the truth shows: `placed` at its target, `skipped`
still in the pick area, `failed` not at its target; and every body present at the start
is on exactly one line. Anything else is a miscount, named.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

from cell.geometry import match_gated
from cell.vision.evaluate import MATCH_GATE_M

UPRIGHT_MIN_DEG = 70.0
SEATED_TOL_M = 0.004  # a pellet resting on the pipe bottom: centre within this of bottom + L/2


def _upright(t: dict[str, Any]) -> bool:
    return math.degrees(float(t["inclination"])) >= UPRIGHT_MIN_DEG


def at_target(t: dict[str, Any], mode: str, layout: dict[str, Any],
              shared: set[tuple[str, int]], length: float) -> bool:
    """The pellet ended where its placement mode puts it (a pipe: seated on its bottom)."""
    loc = t["location"]
    if mode == "bin":
        return loc == "bin"
    if loc != mode or (loc, t.get("slot")) in shared or not _upright(t):
        return False
    if mode == "hole":
        seat = float(layout["holes"]["bottom_z"]) + length / 2
        return float(t["position"][2]) <= seat + SEATED_TOL_M
    return True


def final_and_layout(run: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """A recorded run's pellets at the end and the cell's layout."""
    final_truth = run.get("final") or {}
    layout = final_truth.get("layout") or (run.get("initial") or {}).get("layout") or {}
    return final_truth.get("pellets") or [], layout


def placed_ids(run: dict[str, Any], length: float = 0.04) -> set[int]:
    """Ids of the pellets a recorded run left where its placement mode puts them."""
    final, layout = final_and_layout(run)
    shared = shared_slots(final)
    return {int(t["id"]) for t in final if at_target(t, run["mode"], layout, shared, length)}


def shared_slots(final: Sequence[dict[str, Any]]) -> set[tuple[str, int]]:
    """(station, slot) pairs more than one pellet ended in."""
    c = Counter((t["location"], t["slot"]) for t in final if t.get("slot") is not None)
    return {k for k, n in c.items() if n > 1}


def bodies_of_tracks(records: list[dict[str, Any]]) -> dict[int, int]:
    """Track → truth id of every track whose pick lifted a pellet (the last such pick)."""
    tied: dict[int, int] = {}
    track: int | None = None
    for rec in records:
        ev = rec["event"]
        if ev.get("kind") == "pick.started":
            track = ev.get("track")
        elif ev.get("kind") == "pick.done" and track is not None and "truth" in rec:
            held = [int(t["id"]) for t in rec["truth"].get("pellets", [])
                    if t["location"] == "gripper"]
            if held:
                tied[int(track)] = held[0]
            track = None
    return tied


def account(run: dict[str, Any], length: float = 0.04) -> dict[str, Any]:
    """Present (truth), reported (report lines), and every disagreement between them."""
    mode = run["mode"]
    present = [t for t in ((run.get("initial") or {}).get("pellets") or [])
               if t["location"] == "pick_area"]
    final, layout = final_and_layout(run)
    by_id = {int(t["id"]): t for t in final}
    shared = shared_slots(final)
    lines = (run.get("report") or {}).get("pellets") or []
    tied = bodies_of_tracks(run["records"])
    untied = [p for p in lines if int(p["id"]) not in tied]
    free = [t for t in final if int(t["id"]) not in tied.values()]
    if untied and free:
        for r, c in match_gated([p["position"] for p in untied], [t["position"] for t in free],
                                MATCH_GATE_M):
            tied[int(untied[r]["id"])] = int(free[c]["id"])
    # a failed pellet never lifted and moved far (knocked off the tray) has no identity
    # to tie by: such lines and such bodies (out of the pick area, not at a target) are
    # paired by count
    lost = [t for t in final if int(t["id"]) not in tied.values() and t["location"] != "pick_area"
            and not at_target(t, mode, layout, shared, length)]
    for line in lines:
        if int(line["id"]) not in tied and line["result"] == "failed" and lost:
            tied[int(line["id"])] = int(lost.pop(0)["id"])

    wrong: list[str] = []
    lines_of: dict[int, list[int]] = {}
    for line in lines:
        track, result = int(line["id"]), line["result"]
        body = by_id.get(tied.get(track, -1))
        if body is None:
            wrong.append(f"track {track} ({result}) is no pellet of the truth")
            continue
        lines_of.setdefault(int(body["id"]), []).append(track)
        placed = at_target(body, mode, layout, shared, length)
        if (result == "placed") != placed or (result == "skipped"
                                              and body["location"] != "pick_area"):
            wrong.append(f"track {track} reported {result}, pellet {body['id']} is "
                         f"{'at its target' if placed else 'in ' + body['location']}")
    for t in present:
        tracks = lines_of.get(int(t["id"]), [])
        if len(tracks) != 1:
            wrong.append(f"pellet {t['id']} (ends in {by_id.get(int(t['id']), {}).get('location')})"
                         f" is on {len(tracks)} report lines {tracks}")
    return {"present": len(present), "reported": len(lines), "mismatches": wrong}
