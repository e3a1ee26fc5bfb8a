"""One pellet's grasp: sections, case, path, the hurdles its fingers push, its clearance.

Hurdles are counted exactly: the two open fingers are swept along every leg of the path
(legs run along the pellet's u or v, so a swept finger is again a box) and every other
pellet whose footprint comes within the safety margin of a swept finger is pushed. The
selected pellet passes between the fingers. A path whose fingers would reach into the rim
is refused (walls cannot be pushed), and so is one that would drive a hurdle into the rim
(a pellet pushed against a wall this low rides over it): a hurdle a leg meets ends just ahead
of the fingers' leading edge at the end of that leg.

A standing pellet has no axis: every candidate axis (`candidate_axis_yaws`) is evaluated
and the best kept: a path first, then fewest hurdles, then fewest legs, then the largest
clearance between the grasping fingers and anything else (capped), then the first tried.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from cell.planning.algorithm3 import CASE_TEXT, Case, Path, plan_path
from cell.planning.model import Obs, PlanParams
from cell.planning.occupancy import Occupancy, footprints, near, occupancy, supporters
from cell.planning.sections import (
    CENTRE,
    LONG_EDGES,
    SectionFrame,
    candidate_axis_yaws,
    end_grip_frame,
    gripper_footprint,
    section_frame,
)
from cell.planning.shapes import (
    Disc,
    Point,
    Shape,
    distance,
    half_along,
    hits_wall,
    moved,
    overlaps,
    wall_clearance,
)

CLEARANCE_CAP = 0.03  # m: farther than this from the fingers makes no difference
# A slant pellet gripped at least this many diameters up (its centre) is gripped above the
# sleeping pellets round it: their tops are a diameter up (see `_over_lying`)
ABOVE_LYING = 0.9
# m along such a slant pellet's axis, towards its raised end, that its grip may move to
# clear a neighbour (see `_over_lying`)
GRIP_SHIFTS = (0.0, 0.003, 0.006, 0.009)


@dataclass(frozen=True)
class Evaluation:
    """Everything the policy needs to know about picking one pellet now."""

    index: int
    obs: Obs
    frame: SectionFrame
    occupancy: Occupancy
    path: Path
    hurdles: tuple[int, ...]
    clearance: float  # m between the grasping fingers and the nearest pellet or rim
    blocked: str | None = None  # why it cannot be picked now
    shift: float = 0.0  # m from the pellet's centre to the grip, along its axis to its raised end
    over_lying: bool = False  # a slant pellet gripped straight down over the lying ones
    end_grip: bool = False  # a sleeping pellet gripped by its end faces (`_end_grip`)

    @property
    def case(self) -> Case:
        """The Algorithm 3 case."""
        return self.path.case

    @property
    def pickable(self) -> bool:
        """There is a path and nothing in it is a wall."""
        return self.blocked is None

    @property
    def legs(self) -> int:
        """Moves at push height before the grasp (0 = straight down)."""
        return max(len(self.path.sections) - 1, 0)

    def waypoints(self) -> list[tuple[int, Point]]:
        """(section, world xy) of every path point, ending at the centre."""
        return [(s, self.frame.centre_of(s)) for s in self.path.sections]

    def summary(self) -> str:
        """One line: case, what blocks which section, the path and the pushes."""
        occ = self.occupancy
        around = ", ".join(f"{s}: {occ.states[s].describe()}" for s in (1, 2, 3, 4)
                           if occ.occupied(s))
        text = f"case {self.case} ({CASE_TEXT[self.case]})"
        if around:
            text += f"; {around}"
        if self.path.sections:
            route = " -> ".join("centre" if s == CENTRE else str(s) for s in self.path.sections)
            text += f"; path {route}"
        if self.hurdles:
            text += f"; pushes pellets {list(self.hurdles)}"
        if self.over_lying:
            text += "; gripped straight down over the lying pellets round it"
        if self.end_grip:
            text += "; gripped by its end faces"
        if self.shift:
            text += f", {self.shift * 1e3:.0f} mm off centre towards its raised end"
        if self.blocked and self.case is not Case.C5:
            text += f"; not pickable: {self.blocked}"
        return text


def _legs(path: Path, frame: SectionFrame) -> list[tuple[Point, Point]]:
    """Consecutive pellet-frame points of the path."""
    pts = [frame.offset(s) for s in path.sections]
    return list(zip(pts[:-1], pts[1:], strict=False))


def _sweeps(path: Path, frame: SectionFrame) -> list[Shape]:
    """The boxes the two fingers cover along the path, and at the grasp."""
    shapes: list[Shape] = list(frame.fingers_at(0.0, 0.0))
    for (u0, v0), (u1, v1) in _legs(path, frame):
        x0, y0 = frame.to_world(u0, v0)
        x1, y1 = frame.to_world(u1, v1)
        shapes += [f.swept(x1 - x0, y1 - y0) for f in frame.fingers_at(u0, v0)]
    return shapes


def pushed_into_rim(path: Path, frame: SectionFrame, obstacles: Sequence[tuple[int, Shape]],
                    params: PlanParams) -> list[int]:
    """Hurdles a leg of the path would carry into the tray's rim."""
    out: list[int] = []
    for (u0, v0), (u1, v1) in _legs(path, frame):
        x0, y0 = frame.to_world(u0, v0)
        x1, y1 = frame.to_world(u1, v1)
        length = math.hypot(x1 - x0, y1 - y0)
        if length < 1e-9:
            continue
        ex, ey = (x1 - x0) / length, (y1 - y0) / length
        fingers = frame.fingers_at(u0, v0)
        sweep = [f.swept(x1 - x0, y1 - y0) for f in fingers]
        for i, shape in obstacles:
            met = [f for f, s in zip(fingers, sweep, strict=True)
                   if overlaps(s, shape, params.safety_margin)]
            if i in out or not met:
                continue
            # it ends just ahead of the leading edge, at the end of the leg, of the finger
            # that meets it: a leg across the pellet's axis (case 4b's corner to its end)
            # carries the fingers side by side, the leading one a finger's offset ahead
            lead = length + max((f.cx - x0) * ex + (f.cy - y0) * ey + half_along(f, ex, ey)
                                for f in met)
            along = (shape.cx - x0) * ex + (shape.cy - y0) * ey
            rest = max(0.0, lead + half_along(shape, ex, ey) - along)
            if wall_clearance(moved(shape, ex * rest, ey * rest), params.tray_size) < 0:
                out.append(i)
    return out


def _clearance(frame: SectionFrame, obstacles: Sequence[tuple[int, Shape]],
               params: PlanParams) -> float:
    """Between the grasping fingers and the nearest pellet or rim (capped)."""
    fingers = frame.fingers_at(0.0, 0.0)
    grasp = frame.gripper_at(0.0, 0.0)
    close = [shape for _, shape in obstacles if near(grasp, shape, CLEARANCE_CAP)]
    return min([CLEARANCE_CAP, *(wall_clearance(f, params.tray_size) for f in fingers),
                *(distance(f, shape) for f in fingers for shape in close)])


def _evaluate_frame(index: int, obs: Obs, frame: SectionFrame,
                    obstacles: Sequence[tuple[int, Shape]], params: PlanParams,
                    reference: Point) -> Evaluation:
    """Evaluate one pellet for one section frame."""
    occ = occupancy(frame, obstacles, params)
    path = plan_path(occ, frame, reference)
    clearance = _clearance(frame, obstacles, params)
    if path.blocked:
        return Evaluation(index, obs, frame, occ, path, (), clearance, path.blocked)
    ev = _swept(index, obs, frame, occ, path, clearance, obstacles, params)
    if not obs.lying and path.sections and path.sections[0] in LONG_EDGES:
        clear = _clear_descent(ev, obstacles, params)
        return clear if clear is not None and clear.pickable else ev
    return ev


def _clear_descent(ev: Evaluation, obstacles: Sequence[tuple[int, Shape]],
                   params: PlanParams) -> Evaluation | None:
    """The path of a standing pellet that comes down beside it (case 4b, in section 2 or
    4), coming down `end_gap` farther out, as a path down beyond an end does: None if the
    gripper has no room there.

    At push height the fingertips pass over a lying pellet's round side, but the near
    finger came down on a standing pellet's rim wherever it stood a millimetre or more off
    where it was seen (1.2 to 4.9 mm), and toppled it or drove it into the tray: the
    five standing 4b picks that closed on nothing in seven dense runs, each replayed from
    its recorded start. Come down 4 mm farther out, all five closed on their pellet; of
    the 65 standing 4b picks of those runs replayed so, none closed on nothing.
    The sections that decide the case stay where they are: made 4 mm wider round every
    standing pellet, they left more of those by the rim blocked on all sides.
    """
    frame = replace(ev.frame, side_gap=params.end_gap)
    down = frame.rect(ev.path.sections[0])
    if hits_wall(down, params) or any(overlaps(down, shape, params.safety_margin)
                                      for _, shape in obstacles):
        return None
    return _swept(ev.index, ev.obs, frame, ev.occupancy, ev.path, ev.clearance, obstacles,
                  params)


def _swept(index: int, obs: Obs, frame: SectionFrame, occ: Occupancy, path: Path,
           clearance: float, obstacles: Sequence[tuple[int, Shape]],
           params: PlanParams) -> Evaluation:
    """The evaluation of a path: the hurdles its fingers sweep, and whether it is blocked."""
    sweeps = _sweeps(path, frame)
    hurdles = tuple(i for i, shape in obstacles
                    if any(overlaps(s, shape, params.safety_margin) for s in sweeps))
    blocked = None
    if any(hits_wall(s, params) for s in sweeps):
        blocked = "the fingers would hit the tray rim"
    elif over := pushed_into_rim(path, frame, obstacles, params):
        blocked = f"the path would push pellets {over} into the tray rim"
    return Evaluation(index, obs, frame, occ, path, hurdles, clearance, blocked)


def _yaw_key(ev: Evaluation) -> tuple[int, int, int, float]:
    """Sort key of a standing pellet's candidate grasps, best first."""
    return (0 if ev.pickable else 1, len(ev.hurdles), ev.legs, -round(ev.clearance, 4))


def obstacles_of(index: int, observations: Sequence[Obs], params: PlanParams,
                 shapes: Sequence[Shape], skip: Sequence[int] = (),
                 frame: SectionFrame | None = None) -> list[tuple[int, Shape]]:
    """The other pellets (but `skip`) whose footprints can occupy the sections or sweeps
    (of any frame of an across grip, or of `frame`)."""
    obs = observations[index]
    # Everything the sections and sweeps can reach lies within this disc around the pellet.
    if frame is None:
        fp = gripper_footprint(params)
        along = math.hypot(params.length, params.diameter) / 2 + params.end_gap + fp.along
        across = params.diameter / 2 + fp.across
    else:
        fp = frame.footprint
        along = frame.half_length + frame.end_gap + fp.along
        across = frame.half_width + fp.across
    reach = Disc(obs.position[0], obs.position[1], math.hypot(along, across))
    return [(i, s) for i, s in enumerate(shapes)
            if i != index and i not in skip and near(reach, s, params.safety_margin)]


def grip_point(obs: Obs, shift: float) -> tuple[float, float, float]:
    """The point `shift` along a slant pellet's axis from its centre, towards its raised end."""
    if shift == 0.0 or obs.rise_yaw is None:
        return obs.position
    run = shift * math.cos(obs.inclination)
    x, y, z = obs.position
    return (x + run * math.cos(obs.rise_yaw), y + run * math.sin(obs.rise_yaw),
            z + shift * math.sin(obs.inclination))


def _over_lying(index: int, observations: Sequence[Obs], params: PlanParams,
                shapes: Sequence[Shape], under: Sequence[int],
                reference: Point) -> Evaluation | None:
    """A slant pellet gripped straight down over the lying pellets round it, if it can be.

    Gripped a diameter up (`ABOVE_LYING`, its centre), the fingers come down beside it to
    about the tops of the sleeping pellets round it and of those it leans on, and press
    them aside at most. Counted as occupants they made every slant pellet leaning on a
    neighbour by the rim "case 5", its support wait for it, and the cell stir the tray (10
    stirs, 0.6 s a pellet, in a quick bench); gripped straight down, each of 5 such slant
    pellets replayed came up alone. Only straight down: a path swept at its grasp height
    through them pushed one out of the tray, replayed.

    Where a finger would come down on another slant pellet, the grip may move up to 9 mm
    along the axis towards the raised end (`GRIP_SHIFTS`, a known rising end only): the
    fingers move off the neighbour and come down higher. Two slant pellets that each
    kept the other's fingers out were the stir left in a quick bench (the same scene in
    bin and grid seed 0), and the pick after it the one pick that failed. Of the shifts
    that clear, the one farthest from anything is taken (the smaller on a tie).
    """
    obs = observations[index]
    if obs.state != "slant" or grasp_z(obs, params) < ABOVE_LYING * params.diameter:
        return None
    skip = [i for i, o in enumerate(observations) if o.state == "sleeping" or i in under]
    obstacles = obstacles_of(index, observations, params, shapes, skip)
    best: Evaluation | None = None
    for shift in GRIP_SHIFTS if obs.rise_yaw is not None else (0.0,):
        grip = replace(obs, position=grip_point(obs, shift))
        frame = section_frame(grip, params)
        fingers = frame.fingers_at(0.0, 0.0)
        if any(hits_wall(f, params) or any(overlaps(f, shape, params.safety_margin)
                                           for _, shape in obstacles) for f in fingers):
            continue
        clearance = _clearance(frame, obstacles, params)
        if best is None or round(clearance, 3) > round(best.clearance, 3):
            occ = occupancy(frame, obstacles, params)
            path = Path(plan_path(occ, frame, reference).case, (CENTRE,))
            best = Evaluation(index, obs, frame, occ, path, (), clearance, shift=shift,
                              over_lying=True)
    return best


def _end_grip(index: int, observations: Sequence[Obs], params: PlanParams,
              shapes: Sequence[Shape], reference: Point) -> Evaluation:
    """A sleeping pellet gripped by its end faces: the fingers open to `end_span` and close
    along its axis (`sections.end_grip_frame`).

    A pellet lying along the tray's rim, or between two lying beside it, leaves no room
    for a finger at its long sides, and a push can not move it off the rim (the pusher has
    no room behind it either): the cell stirred such pellets and then left them (case 5,
    1 to 11 of them in each dense bench run). Its ends are usually free, and its end faces
    are flat: closed on them, the fingers hold it as well as across its diameter.
    """
    obs = observations[index]
    frame = end_grip_frame(obs, params)
    obstacles = obstacles_of(index, observations, params, shapes, frame=frame)
    return replace(_evaluate_frame(index, obs, frame, obstacles, params, reference),
                   end_grip=True)


def evaluate_pellet(index: int, observations: Sequence[Obs], params: PlanParams,
                    reference: Point = (0.0, 0.0),
                    shapes: Sequence[Shape] | None = None,
                    under: Sequence[int] | None = None) -> Evaluation:
    """Evaluate picking pellet `index` among the others (standing: the best grasp yaw).

    A sleeping pellet that cannot be picked so may yet be gripped by its end faces
    (`_end_grip`, when `params.end_grip`). A slant pellet that cannot be picked so may yet
    be gripped straight down over the lying
    pellets round it (`_over_lying`; `under`: the pellets it leans on, `supporters`). Nor
    may its path push a pellet it leans on: swept at push height, its support stayed under
    it and the fingers closed on both (a quick bench's hole seed 2, in two runs: both came
    up, and the sleeping one fell back into the tray 13 cm away); gripped straight down,
    the slant pellet came up alone in each of 22 recorded such picks replayed.
    """
    obs = observations[index]
    shapes = footprints(observations, params) if shapes is None else shapes
    obstacles = obstacles_of(index, observations, params, shapes)
    if obs.lying:
        ev = _evaluate_frame(index, obs, section_frame(obs, params), obstacles, params,
                             reference)
        if obs.state != "slant":
            if ev.pickable or not params.end_grip:
                return ev
            end = _end_grip(index, observations, params, shapes, reference)
            return end if end.pickable else ev
        if under is None:
            under = supporters(observations, params, shapes).get(index, ())
        if pushed := sorted(set(ev.hurdles) & set(under)):
            ev = replace(ev, blocked=f"the path would push pellets {pushed} it leans on")
        if ev.pickable:
            return ev
        return _over_lying(index, observations, params, shapes, under, reference) or ev
    best: Evaluation | None = None
    for yaw in candidate_axis_yaws(params):
        ev = _evaluate_frame(index, obs, section_frame(obs, params, yaw), obstacles, params,
                             reference)
        if best is None or _yaw_key(ev) < _yaw_key(best):
            best = ev
    assert best is not None
    return best


def evaluate_all(observations: Sequence[Obs], params: PlanParams,
                 reference: Point = (0.0, 0.0),
                 leans: Mapping[int, tuple[int, ...]] | None = None) -> list[Evaluation]:
    """Evaluate every pellet of a scene (`leans`: its `supporters`, computed when not given)."""
    shapes = footprints(observations, params)
    leans = supporters(observations, params, shapes) if leans is None else leans
    return [evaluate_pellet(i, observations, params, reference, shapes, leans.get(i, ()))
            for i in range(len(observations))]


def grasp_z(obs: Obs, params: PlanParams, shift: float = 0.0) -> float:
    """TCP height of the grasp: the pellet's centre (or `grip_point`), never below
    `min_grasp_z`."""
    return max(grip_point(obs, shift)[2], params.min_grasp_z)
