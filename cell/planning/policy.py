"""Which pellet to pick next, and why: the pick plan and the monitor's report.

Policy, applied in this order:

1. Never a pellet without a path: case 5 (the paper: "do not pick up this pellet") or a
   path whose fingers would hit the tray rim.
2. Never a pellet that a slant pellet leans on (the slant one's projected axis lies over
   it): it waits until the slant one is gone, or the slant one would fall into the grasp.
3. Fewest hurdle pellets pushed (0 = cases 1, 2a, 3b, and pushing cases whose occupant
   sits outside the fingers' sweep); pushes disturb the scene and every one may fail.
4. Higher detection score, in steps of `score_step` (scores closer than that are noise,
   so the tie-breaks below still decide).
5. Standing before lying: no change-over needed.
6. Fewer moves at push height (straight down first).
7. Nearer the tray centre: the capture view is centred there, so the pose is best.
8. Lower index (deterministic).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cell.planning.algorithm3 import PUSHING_CASES
from cell.planning.evaluate import Evaluation, evaluate_all, grasp_z, tool_down_quat
from cell.planning.model import Obs, PlanParams, as_obs
from cell.planning.occupancy import leaned_on_by
from cell.planning.shapes import Point

Detection = Obs | Mapping[str, Any]


@dataclass(frozen=True)
class GraspPose:
    """The TCP at the grasp, tool straight down.

    `yaw` is the direction of the tool's x axis (the non-closing one) about +z, the
    convention of `cell.geometry.tool_down`: for a lying pellet it is the pellet's axis.
    `closing_yaw` = yaw + pi/2 (mod pi) is the direction the fingers close along. The
    gripper is symmetric, so yaw + pi is the same grasp (fold it for the wrist's range).
    """

    x: float
    y: float
    z: float
    yaw: float
    closing_yaw: float
    quat: tuple[float, float, float, float]  # [qx, qy, qz, qw] of yaw

    def pose(self) -> list[float]:
        """[x, y, z, qx, qy, qz, qw] as `robot/move` takes it."""
        return [self.x, self.y, self.z, *self.quat]


@dataclass(frozen=True)
class Waypoint:
    """A point of the path at push height: its section (0 = the centre) and world xy."""

    section: int
    x: float
    y: float

    def to_json(self) -> dict[str, Any]:
        """`{"section", "xy"}`."""
        return {"section": self.section, "xy": [round(self.x, 6), round(self.y, 6)]}


@dataclass(frozen=True)
class PickPlan:
    """The next pick: which pellet, its case, the path at push height, the grasp.

    The gripper comes down at `path[0]` to `push_z` (at the grasp xy when `path` is
    empty), travels the path at `push_z`, moves to the grasp xy (section 0) and descends to
    the grasp z; `waypoints` is that path with the centre appended.
    """

    index: int
    state: str
    case: str
    grasp: GraspPose
    push_z: float  # TCP z along the path
    path: tuple[Waypoint, ...]  # the sections before the centre; empty = straight down
    hurdles: tuple[int, ...]  # detection indices expected to be pushed
    pushed_sections: tuple[int, ...]
    reason: str

    @property
    def waypoints(self) -> tuple[Waypoint, ...]:
        """The path with the centre (section 0) at its end."""
        return (*self.path, Waypoint(0, self.grasp.x, self.grasp.y))

    def to_json(self) -> dict[str, Any]:
        """The plan as plain JSON values ("pushes" = the hurdle indices)."""
        g = self.grasp
        return {
            "index": self.index, "state": self.state, "case": self.case,
            "grasp": {"x": round(g.x, 6), "y": round(g.y, 6), "z": round(g.z, 6),
                      "yaw": round(g.yaw, 6), "closing_yaw": round(g.closing_yaw, 6),
                      "quat": [round(q, 9) for q in g.quat]},
            "push_z": round(self.push_z, 6),
            "path": [w.to_json() for w in self.path],
            "pushes": list(self.hurdles), "pushed_sections": list(self.pushed_sections),
            "pushing_case": self.case in PUSHING_CASES, "reason": self.reason,
        }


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
    evals = evaluate_all(observations, params, reference)
    waiting = leaned_on_by(observations, params)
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
    grasp = GraspPose(o.position[0], o.position[1], grasp_z(o, params), frame.axis_yaw,
                      frame.closing_yaw, tool_down_quat(frame.axis_yaw))
    path = tuple(Waypoint(s, x, y) for s, (x, y) in ev.waypoints()[:-1])
    reason = (f"pellet {ev.index} ({o.state}, score {o.score:.2f}): {ev.summary()}; "
              f"fingers close at {math.degrees(frame.closing_yaw):.0f} deg")
    return PickPlan(ev.index, o.state, str(ev.case), grasp, params.push_height, path,
                    ev.hurdles, ev.path.pushed_sections, reason)


def plan_next_pick(detections: Sequence[Detection] | Mapping[str, Any],
                   params: PlanParams | None = None,
                   reference: Point = (0.0, 0.0),
                   failed: Mapping[int, int] | None = None,
                   exclude: Collection[int] = ()) -> tuple[PickPlan | None, list[str]]:
    """The next pick and why the others are not picked now; (None, reasons) if none can be.

    (None, []) means there was nothing to pick. `reference` is the point "nearer" is
    measured from (the tray centre unless the controller passes the gripper's xy).
    `failed` counts earlier failed picks per detection index: a pellet whose pick failed
    goes after every pellet with fewer failures (a retry tries another pellet first, and
    the scene may change under it); `exclude` are never chosen (they still occupy sections).
    """
    params = PlanParams() if params is None else params
    observations = observations_from(detections)
    ranked = _rank(observations, params, reference)
    fails = failed or {}
    order = sorted((ev for ev in ranked.order if ev.index not in exclude),
                   key=lambda ev: fails.get(ev.index, 0))  # stable: the rank within a count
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


choose = plan_next_pick  # the name the controller calls
