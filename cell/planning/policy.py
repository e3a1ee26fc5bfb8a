"""Which pellet to pick next, and why: the pick plan and the monitor's report.

Policy, applied in this order:

1. Never a pellet without a path: case 5 (the paper: "do not pick up this pellet") or a
   path whose fingers would hit the tray rim. A slant pellet gripped a diameter up is
   gripped straight down over the sleeping pellets round it and those it leans on, when
   nothing else is where its fingers come down (`evaluate._over_lying`).
2. Never a pellet that a slant pellet leans on (the slant one's projected axis lies over
   it), nor one that a pellet seen sleeping rests on (a corner of it deep inside this
   one's footprint: a slant pellet seen lying, `occupancy.supporters`): it waits until
   the other is gone, or the other would fall into the grasp or be lifted with it.
3. Fewest hurdle pellets pushed (0 = cases 1, 2a, 3b, and pushing cases whose occupant
   sits outside the fingers' sweep); pushes disturb the scene and every one may fail.
4. Higher detection score, in steps of `score_step` (scores closer than that are noise,
   so the tie-breaks below still decide).
5. Standing before lying: no change-over needed.
6. Fewer moves at push height (straight down first).
7. Nearer the tray centre: the capture view is centred there, so the pose is best.
8. Lower index (deterministic).

Over all of these, the controller's memory of earlier looks: a pellet whose pick failed
goes after every pellet with fewer failures, and a doubtful one (a clustered pellet two
views did not see alike, `trees.tracks`) after the others with as many.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cell.bus.messages import Grasp, Pellet, PickPlan, Waypoint
from cell.geometry import fold_yaw
from cell.planning.evaluate import Evaluation, evaluate_all, grasp_z, grip_point
from cell.planning.model import Obs, PlanParams, as_obs
from cell.planning.occupancy import leaned_on_by, supporters
from cell.planning.shapes import Point

Detection = Obs | Pellet | Mapping[str, Any]


@dataclass(frozen=True)
class PelletReport:
    """One pellet's line in the pick-order report."""

    index: int
    state: str
    case: str
    rank: int | None  # 1 = next; None when it cannot be picked now
    pickable: bool
    waiting_for: tuple[int, ...]  # slant pellets leaning on it
    hurdles: tuple[int, ...]
    closing_yaw: float
    reason: str

    def to_json(self) -> dict[str, Any]:
        """The report line as plain JSON values."""
        return {"index": self.index, "state": self.state, "case": self.case, "rank": self.rank,
                "pickable": self.pickable, "waiting_for": list(self.waiting_for),
                "hurdles": list(self.hurdles), "closing_yaw": round(self.closing_yaw, 6),
                "reason": self.reason}


def observations_from(detections: Sequence[Detection] | Mapping[str, Any]) -> list[Obs]:
    """`Obs` from a list of Obs or pellet entries, or from a whole Detections message."""
    if isinstance(detections, Mapping):
        detections = list(detections.get("pellets", []))
    return [as_obs(d) for d in detections]


def _rank_key(ev: Evaluation, params: PlanParams) -> tuple[float, ...]:
    """Sort key of the pickable pellets, best first (see the module docstring)."""
    o = ev.obs
    score_bucket = math.floor(o.score / params.score_step + 1e-9)
    return (len(ev.hurdles), -score_bucket, 0 if o.state == "standing" else 1, ev.legs,
            round(math.hypot(o.position[0], o.position[1]), 4), ev.index)


@dataclass(frozen=True)
class _Ranked:
    """Evaluations with the waiting relation, the pickable ones in pick order."""

    evaluations: list[Evaluation]
    waiting: dict[int, tuple[int, ...]]
    order: list[Evaluation]


def _rank(observations: Sequence[Obs], params: PlanParams, reference: Point) -> _Ranked:
    """Evaluate a scene and order the pellets that can be picked now."""
    leans = supporters(observations, params)
    evals = evaluate_all(observations, params, reference, leans)
    waiting = leaned_on_by(observations, params, leans=leans)
    ready = [ev for ev in evals if ev.pickable and ev.index not in waiting]
    return _Ranked(evals, waiting, sorted(ready, key=lambda ev: _rank_key(ev, params)))


def _why_not(ev: Evaluation, waiting: Mapping[int, tuple[int, ...]]) -> str:
    """Why a pellet is not picked now."""
    head = f"pellet {ev.index} ({ev.obs.state})"
    if ev.index in waiting and ev.pickable:
        return f"{head}: waits, slant pellets {list(waiting[ev.index])} lean on it"
    if ev.index in waiting:
        return (f"{head}: slant pellets {list(waiting[ev.index])} lean on it, "
                f"and {ev.summary()}")
    return f"{head}: {ev.summary()}"


def _plan(ev: Evaluation, params: PlanParams) -> PickPlan:
    """The pick plan of one evaluated pellet."""
    o, frame = ev.obs, ev.frame
    # the gripper is symmetric: of the axis yaw and its half turn, the one nearer the
    # wrist's zero
    x, y, _ = grip_point(o, ev.shift)
    grasp = Grasp.down(x, y, grasp_z(o, params, ev.shift), fold_yaw(frame.axis_yaw))
    path = [Waypoint(section=s, x=x, y=y) for s, (x, y) in ev.waypoints()[:-1]]
    reason = (f"pellet {ev.index} ({o.state}, score {o.score:.2f}): {ev.summary()}; "
              f"fingers close at {math.degrees(frame.closing_yaw):.0f} deg")
    return PickPlan(index=ev.index, state=o.state, case=str(ev.case), grasp=grasp,
                    push_z=params.push_height, path=path, hurdles=list(ev.hurdles),
                    pushed_sections=list(ev.path.pushed_sections), grip_shift=ev.shift,
                    end_grip=ev.end_grip, reason=reason)


def plan_next_pick(detections: Sequence[Detection] | Mapping[str, Any],
                   params: PlanParams | None = None,
                   reference: Point = (0.0, 0.0),
                   failed: Mapping[int, int] | None = None,
                   exclude: Collection[int] = (),
                   doubtful: Collection[int] = ()) -> tuple[PickPlan | None, list[str]]:
    """The next pick and why the others are not picked now; (None, reasons) if none can be.

    (None, []) means there was nothing to pick. `reference` is the point "nearer" is
    measured from (the tray centre unless the controller passes the gripper's xy).
    `failed` counts earlier failed picks per detection index: a pellet whose pick failed
    goes after every pellet with fewer failures (a retry tries another pellet first, and
    the scene may change under it); `doubtful` go after the others with as many failures;
    `exclude` are never chosen (they still occupy sections).
    """
    params = PlanParams() if params is None else params
    observations = observations_from(detections)
    ranked = _rank(observations, params, reference)
    fails = failed or {}
    order = sorted((ev for ev in ranked.order if ev.index not in exclude),
                   key=lambda ev: (fails.get(ev.index, 0), ev.index in doubtful))  # stable
    ready = {ev.index for ev in order}
    reasons = [_why_not(ev, ranked.waiting) if ev.index not in exclude
               else f"pellet {ev.index} ({ev.obs.state}): given up after failed picks"
               for ev in ranked.evaluations if ev.index not in ready]
    if not order:
        return None, reasons
    return _plan(order[0], params), reasons


def pick_order_report(detections: Sequence[Detection] | Mapping[str, Any],
                      params: PlanParams | None = None,
                      reference: Point = (0.0, 0.0)) -> list[PelletReport]:
    """Every pellet's case and why, the pickable ones first in the order they would go."""
    params = PlanParams() if params is None else params
    ranked = _rank(observations_from(detections), params, reference)
    rank = {ev.index: k + 1 for k, ev in enumerate(ranked.order)}
    lines = []
    for ev in [*ranked.order, *(e for e in ranked.evaluations if e.index not in rank)]:
        text = _plan(ev, params).reason if ev.index in rank else _why_not(ev, ranked.waiting)
        lines.append(PelletReport(ev.index, ev.obs.state, str(ev.case), rank.get(ev.index),
                                  ev.pickable, ranked.waiting.get(ev.index, ()), ev.hurdles,
                                  ev.frame.closing_yaw, text))
    return lines

