"""Nudges: which pellet of a blocked clutter to push, which way and how far, so that the
next look finds pellets the cell can pick.

The paper leaves a pellet blocked on all four sides (case 5) in the tray. Its sections are
the open gripper's footprint, 58 mm across, so in a full tray (30-40 pellets in the
26 cm tray) nearly every pellet is case 5 while the tray is still more than half empty:
the pellets are not stuck, they are only too close together for the fingers. A nudge moves
one of them into a gap. The fingers go down nearly closed (one pusher, `pusher` below) in
free space just behind the pellet, and sweep at push height through where it lay, so that
it slides (lying along its axis) or rolls (lying across it) a few centimetres on.

Every pellet, `DIRECTIONS` directions, both ways of holding the pusher and `LENGTHS`
lengths are tried. A nudge is only taken when it is safe: the pusher comes down clear of
every pellet and the rim (it must not land on one), its sweep meets no pellet but the one
it pushes, and that pellet and the few it meets and carries ahead of it end clear of the
rim. No slant pellet is pushed and none that a slant one leans on (it would fall onto the
others). Of the safe nudges the one after which the most pellets can be picked
(Algorithm 3 and the policy's waiting rule on the moved scene) is taken; ties go to fewer
pellets carried, the longer push, the pellet that blocks the most others, then the lower
index and direction. Only the moved pellets and the pellets whose sections they blocked
can change from blocked to pickable, so only those are evaluated again.

No safe nudge means the clutter is truly stuck for a single-layer cell: no pellet has
room beside it for the pusher to come down.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace

from cell.planning.evaluate import Evaluation, evaluate_pellet
from cell.planning.model import Obs, PlanParams
from cell.planning.occupancy import footprints, leaned_on_by
from cell.planning.shapes import Point, Rect, Shape, half_along, hits_wall, moved, overlaps

NUDGE_GAP = 0.008  # m between the fingers for a nudge: a pusher no pellet can wedge into
DIRECTIONS = 12  # sweep directions tried per pellet, evenly over the full turn
LENGTHS = (0.04, 0.03, 0.02)  # m a pushed pellet travels, the longest clean one is kept
BEHIND = 0.005  # m between the pusher and the pellet where the pusher comes down
RIM_KEEP = 0.005  # m a pushed pellet ends clear of the rim, beyond the safety margin
NEAR = 0.15  # m: pellets farther than this from the pushed one cannot meet the push
MAX_CARRIED = 2  # pellets a pushed pellet may carry ahead of it


@dataclass(frozen=True)
class Nudge:
    """A push of one pellet: where the pusher comes down, where it stops, what it moves."""

    index: int  # the pellet pushed
    start: Point  # TCP xy where the pusher comes down
    end: Point  # TCP xy where the sweep ends
    heading: float  # direction of the sweep, rad about +z
    length: float  # m the pellet travels
    in_line: bool  # the fingers one behind the other along the sweep (else side by side)
    carried: tuple[int, ...] = ()  # pellets the pushed one meets and carries ahead of it
    frees: tuple[int, ...] = ()  # pellets pickable after it (none before: all were blocked)

    @property
    def pusher_yaw(self) -> float:
        """The tool's yaw for the sweep (the grasp yaw: the fingers side by side across it)."""
        return (self.heading + (math.pi / 2 if self.in_line else 0.0)) % math.pi

    def reason(self, names: Sequence[int] | None = None) -> str:
        """One line for the events and the log; pellets by index, or by `names[index]` (the
        controller's track ids)."""
        def name(i: int) -> int:
            return i if names is None else names[i]

        deg = math.degrees(self.heading) % 360
        carried = (f" (carrying pellets {[name(i) for i in self.carried]})" if self.carried
                   else "")
        frees = (f"then pellets {[name(i) for i in self.frees]} can be picked" if self.frees
                 else "it frees none by itself")
        return (f"nudge pellet {name(self.index)} {self.length * 1000:.0f} mm towards "
                f"{deg:.0f} deg{carried}: {frees}")


@dataclass(frozen=True)
class Push:
    """Where a push of one pellet leaves the pusher and the pellets it moves."""

    start: Point
    end: Point
    moves: dict[int, Point]  # pellet -> its displacement (dx, dy)


def pusher(params: PlanParams, heading: float, at: Point, in_line: bool = False) -> Rect:
    """The nearly closed fingers' footprint at `at`, sweeping along `heading`: side by side
    across the sweep (30 x 16 mm with the default fingers) or one behind the other."""
    across, along = params.finger_width + NUDGE_GAP / 2, params.finger_depth / 2
    if in_line:
        across, along = along, across
    return Rect(at[0], at[1], heading, along, across)


def _swept(shape: Shape, dx: float, dy: float) -> Rect:
    """What a shape covers while it moves by (dx, dy) (a disc: the box around its path)."""
    if isinstance(shape, Rect):
        return shape.swept(dx, dy)
    return Rect(shape.cx + dx / 2, shape.cy + dy / 2, math.atan2(dy, dx),
                shape.r + math.hypot(dx, dy) / 2, shape.r)


def _clear_of(shape: Shape, others: Sequence[tuple[int, Shape]], margin: float) -> bool:
    return not any(overlaps(shape, o, margin) for _, o in others)


def plan_push(index: int, shapes: Sequence[Shape], params: PlanParams, heading: float,
              length: float, in_line: bool = False) -> Push | None:
    """The push of pellet `index` by `length` along `heading`, or None when it is not safe.

    Safe: the pusher comes down clear of every pellet and the rim, its sweep meets no other
    pellet, and the pushed pellet and those it meets (carried just ahead of its leading
    edge, `MAX_CARRIED` at most) end clear of the rim.
    """
    me = shapes[index]
    ex, ey = math.cos(heading), math.sin(heading)
    others = [(i, s) for i, s in enumerate(shapes)
              if i != index and math.hypot(s.cx - me.cx, s.cy - me.cy) < NEAR]
    margin = params.safety_margin
    tool = pusher(params, heading, (0.0, 0.0), in_line)
    back = half_along(me, ex, ey) + tool.hx + BEHIND
    start = (me.cx - ex * back, me.cy - ey * back)
    down = pusher(params, heading, start, in_line)
    if hits_wall(down, params) or not _clear_of(down, others, margin):
        return None
    travel = BEHIND + length
    sweep = down.swept(ex * travel, ey * travel)
    if hits_wall(sweep, params) or not _clear_of(sweep, others, margin):
        return None
    rim = replace(params, safety_margin=margin + RIM_KEEP)
    if hits_wall(moved(me, ex * length, ey * length), rim):
        return None
    path = _swept(me, ex * length, ey * length)
    lead = length + half_along(me, ex, ey)  # its leading edge at the end, from its centre
    moves = {index: (ex * length, ey * length)}
    for i, shape in others:
        if not overlaps(path, shape, margin):
            continue
        along = (shape.cx - me.cx) * ex + (shape.cy - me.cy) * ey
        rest = max(0.0, lead + half_along(shape, ex, ey) + margin - along)
        if len(moves) > MAX_CARRIED or hits_wall(moved(shape, ex * rest, ey * rest), rim):
            return None
        moves[i] = (ex * rest, ey * rest)
    return Push(start, (start[0] + ex * travel, start[1] + ey * travel), moves)


def _ready(index: int, observations: Sequence[Obs], params: PlanParams,
           shapes: Sequence[Shape], waiting: dict[int, tuple[int, ...]]) -> bool:
    """Pellet `index` can be picked now (a path, and no slant pellet leans on it)."""
    if index in waiting:
        return False
    return evaluate_pellet(index, observations, params, shapes=shapes).pickable


def blocked_by(evaluations: Sequence[Evaluation]) -> dict[int, tuple[int, ...]]:
    """For every pellet, the pellets whose sections 1-4 it reaches into."""
    out: dict[int, list[int]] = {}
    for ev in evaluations:
        for s in (1, 2, 3, 4):
            for i in ev.occupancy.pellets(s):
                if ev.index not in out.setdefault(i, []):
                    out[i].append(ev.index)
    return {i: tuple(v) for i, v in out.items()}


def plan_nudge(observations: Sequence[Obs], evaluations: Sequence[Evaluation],
               params: PlanParams, exclude: Collection[int] = ()) -> Nudge | None:
    """The best nudge of a scene in which no pellet can be picked (module docstring); None
    when there is none. `evaluations` are the scene's (`evaluate_all`); pellets in
    `exclude` (given up after failed picks) may be pushed but do not count as freed."""
    shapes = footprints(observations, params)
    blocks = blocked_by(evaluations)
    leaning = leaned_on_by(observations, params, shapes)
    best: tuple[tuple[float, ...], Nudge] | None = None
    for index, obs in enumerate(observations):
        if obs.state == "slant" or index in leaning:
            continue  # it leans on others, or others on it: a push would drop one of them
        for k in range(DIRECTIONS):
            heading = 2 * math.pi * k / DIRECTIONS
            for in_line in (False, True):
                found = next(((length, push) for length in LENGTHS
                              if (push := plan_push(index, shapes, params, heading, length,
                                                    in_line))), None)
                if found is None:
                    continue
                length, push = found
                if any(i in leaning or observations[i].state == "slant" for i in push.moves):
                    continue
                touched = {j for i in push.moves for j in (i, *blocks.get(i, ()))}
                touched -= set(exclude)
                if best is not None and len(touched) < -best[0][0]:
                    continue  # it cannot free as many as the best so far
                after, after_shapes = list(observations), list(shapes)
                for i, (dx, dy) in push.moves.items():
                    x, y, z = observations[i].position
                    after[i] = replace(observations[i], position=(x + dx, y + dy, z))
                    after_shapes[i] = moved(shapes[i], dx, dy)
                waiting = leaned_on_by(after, params, after_shapes)
                frees = tuple(i for i in sorted(touched)
                              if _ready(i, after, params, after_shapes, waiting))
                carried = tuple(i for i in push.moves if i != index)
                key = (-len(frees), len(carried), -length, -len(blocks.get(index, ())),
                       index, k, int(in_line))
                if best is None or key < best[0]:
                    best = (key, Nudge(index, push.start, push.end, heading, length, in_line,
                                       carried, frees))
    return None if best is None else best[1]
