"""The controller's tracks again over recorded bench runs, scored against the truth.

A bench run's probe (`runs/*/probe.json` of `cell bench --out DIR`) holds every look's
detections (`perceived`) with the truth at that moment, and the events that move the
tracks on (a pick begun, the pellet lifted, placed, a failed cycle, a set-down). This
feeds them to `trees.tracks.Tracks` as the tree does, and says:

- swaps: a track seen on one pellet at one fresh look and on another at a later one;
- orphans: tracks never picked, lost in the end, whose pellet (the one they were seen
  on most, in three looks or more) was picked under another track: each is a report line
  for no pellet (`cell.bench.accounting` names them "no pellet of the truth").

The looks are the recorded ones, so a change to the tracking is measured on the same
detections; the picks that follow them are not replanned.

    PYTHONPATH=$PWD .venv/bin/python tests/trees/track_replay.py /tmp/dense-run-1 /tmp/dense-run-2
"""

from __future__ import annotations

import argparse
import glob
import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from cell.bus.messages import Pellet
from trees.tracks import Tracks, view_index

BODY_GATE_M = 0.006  # a detection this near a true pellet is that pellet


def body_of(xy: list[float], truth: list[dict[str, Any]]) -> int | None:
    """The pick-area true pellet within BODY_GATE_M of a detection, if any."""
    near = [(math.dist(t["position"][:2], xy[:2]), int(t["id"])) for t in truth
            if t["location"] == "pick_area"]
    best = min(near, default=(math.inf, None))
    return best[1] if best[0] < BODY_GATE_M else None


def replay(probe: dict[str, Any]) -> tuple[int, int, int]:
    """(swaps, orphans, tracks) of one recorded run."""
    tracks = Tracks()
    ids: list[int] = []
    seen_on: dict[int, list[int]] = defaultdict(list)  # track -> pellet at each fresh look
    picked: dict[int, int] = {}  # track -> the pellet its pick lifted
    started: set[int] = set()
    swaps = 0
    for rec in probe["records"]:
        ev, kind = rec["event"], rec["event"].get("kind")
        if kind == "perceived":
            look = [Pellet.model_validate(p) for p in ev["pellets"]]
            ids, _ = tracks.observe(look, fresh=not ev["kept"], view=view_index(ev["view"]))
            if ev["kept"]:
                continue
            for tid, p in zip(ids, look, strict=True):
                body = body_of(list(p.position), rec["truth"]["pellets"])
                if body is None:
                    continue
                if seen_on[tid] and seen_on[tid][-1] != body:
                    swaps += 1
                seen_on[tid].append(body)
        elif kind == "pick.started":
            index = ev["plan"]["index"]
            current = ids[index] if 0 <= index < len(ids) else None
            tracks.start(current)
            if current is not None:
                started.add(current)
        elif kind == "pick.done":
            tracks.lifted()
            held = [int(t["id"]) for t in rec["truth"]["pellets"] if t["location"] == "gripper"]
            if held and tracks.current is not None:
                picked[tracks.current] = held[0]
        elif kind == "place.done":
            tracks.placed()
        elif kind == "retry":
            tracks.pick_failed(dropped=ev.get("code") == "dropped")
        elif kind == "set_down":
            tracks.set_down((ev["position"][0], ev["position"][1]))
    lifted = set(picked.values())
    orphans = 0
    for t in tracks.tracks:
        bodies = seen_on[t.id]
        if t.id in started or t.in_play or len(bodies) < 3:
            continue
        body = Counter(bodies).most_common(1)[0][0]
        orphans += body in lifted
    return swaps, orphans, len(tracks.tracks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benches", nargs="+", type=Path, help="`cell bench --out` folders")
    args = ap.parse_args()
    total = Counter[str]()
    for bench in args.benches:
        for run in sorted(glob.glob(str(bench / "runs" / "*"))):
            swaps, orphans, n = replay(json.loads(Path(run, "probe.json").read_text()))
            total.update(runs=1, swaps=swaps, orphans=orphans, tracks=n)
            print(f"{run}: {n} tracks, {swaps} swaps, {orphans} orphans")
    print(f"{total['runs']} runs: {total['tracks']} tracks, {total['swaps']} swaps, "
          f"{total['orphans']} orphans")


if __name__ == "__main__":
    main()
