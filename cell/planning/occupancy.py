"""Which sections around a selected pellet are occupied, and which pellets rest on which."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cell.planning.model import Obs, PlanParams
from cell.planning.sections import ALL_SECTIONS, SectionFrame
from cell.planning.shapes import Rect, Shape, depth_into, footprint, hits_wall, overlaps

# A slant pellet rests on another slant pellet only if its centre is this much higher.
_SLANT_ON_SLANT_DZ = 0.001
# m: two pellets lying on the table cannot overlap; a corner of one seen this deep inside
# another (perception is off by well under a millimetre where they touch) rests on it
STACKED_DEPTH = 0.003


@dataclass(frozen=True)
class SectionState:
    """What is in one section: the other pellets reaching into it, and the tray's rim."""

    section: int
    pellets: tuple[int, ...] = ()
    wall: bool = False

    @property
    def occupied(self) -> bool:
        """Something is there: a pellet (can be pushed) or the rim (cannot)."""
        return bool(self.pellets) or self.wall

    def describe(self) -> str:
        """Short text of what is there, e.g. `pellets [3, 5] + wall`."""
        parts = [f"pellets {list(self.pellets)}"] if self.pellets else []
        if self.wall:
            parts.append("wall")
        return " + ".join(parts) if parts else "free"


@dataclass(frozen=True)
class Occupancy:
    """Occupancy of sections 1-8 around one selected pellet."""

    states: Mapping[int, SectionState]

    def occupied(self, section: int) -> bool:
        """Something (pellet or rim) is in the section."""
        return self.states[section].occupied

    def wall(self, section: int) -> bool:
        """The section reaches into the tray's rim."""
        return self.states[section].wall

    def pellets(self, section: int) -> tuple[int, ...]:
        """Indices of the pellets reaching into the section."""
        return self.states[section].pellets

    def occupied_set(self, sections: Sequence[int] = (1, 2, 3, 4)) -> frozenset[int]:
        """The occupied ones among the given sections."""
        return frozenset(s for s in sections if self.occupied(s))

    def to_json(self) -> dict[str, Any]:
        """`{"1": {"pellets": [...], "wall": bool}, ...}`."""
        return {str(k): {"pellets": list(st.pellets), "wall": st.wall}
                for k, st in sorted(self.states.items())}


def footprints(observations: Sequence[Obs], params: PlanParams) -> list[Shape]:
    """Every pellet's footprint on the table, by index."""
    return [footprint(o, params) for o in observations]


def occupancy(frame: SectionFrame, obstacles: Sequence[tuple[int, Shape]],
              params: PlanParams) -> Occupancy:
    """Occupancy of sections 1-8 from the other pellets' footprints and the tray rim."""
    states: dict[int, SectionState] = {}
    for section in ALL_SECTIONS:
        rect = frame.rect(section)
        hit = tuple(i for i, shape in obstacles if overlaps(rect, shape, params.safety_margin))
        states[section] = SectionState(section, hit, hits_wall(rect, params))
    return Occupancy(states)


def _axis_shadow(obs: Obs, params: PlanParams) -> Rect:
    """The projected axis of a lying pellet (its upper half if `rise_yaw` is known), end
    face rims included, as a zero-width box."""
    assert obs.yaw is not None
    x, y = obs.position[0], obs.position[1]
    half = params.projected_length(obs) / 2
    if obs.rise_yaw is None:
        return Rect(x, y, obs.yaw, half, 0.0)
    c, s = math.cos(obs.rise_yaw), math.sin(obs.rise_yaw)
    return Rect(x + c * half / 2, y + s * half / 2, obs.rise_yaw, half / 2, 0.0)


def supporters(observations: Sequence[Obs], params: PlanParams,
               shapes: Sequence[Shape] | None = None) -> dict[int, tuple[int, ...]]:
    """For every slant pellet, the pellets it leans on (its projected axis lies over them).

    With `rise_yaw` only the upper half of the axis is tested. Without it the yaw does not
    say which end is up, so the whole projected axis is: the lower half sits near the table
    and can only lie over a pellet it rests on, except for a neighbour touching its lower
    end head-on, which is then taken as a support too (conservative: that neighbour waits
    one pick longer). A slant pellet rests on another slant pellet only if its centre is
    higher, so the relation has no cycles.

    Two pellets seen sleeping whose footprints overlap cannot both lie on the table: the one
    whose corner reaches deeper into the other rests on it, a slant pellet seen lying (its
    raised end over the other's middle). Taken for a support, the other waits: picked
    first, it would lift the leaning one with it.
    """
    shapes = footprints(observations, params) if shapes is None else shapes
    out: dict[int, tuple[int, ...]] = {}
    for j, oj in enumerate(observations):
        if oj.state == "sleeping" and (on := _stacked_on(j, observations, shapes)):
            out[j] = on
        if oj.state != "slant" or oj.yaw is None:
            continue
        axis = _axis_shadow(oj, params)
        found = []
        for k, ok in enumerate(observations):
            if k == j or not overlaps(axis, shapes[k], params.safety_margin):
                continue
            if ok.state == "slant" and oj.position[2] <= ok.position[2] + _SLANT_ON_SLANT_DZ:
                continue
            found.append(k)
        if found:
            out[j] = tuple(found)
    return out


def _stacked_on(j: int, observations: Sequence[Obs],
                shapes: Sequence[Shape]) -> tuple[int, ...]:
    """The pellets seen sleeping that sleeping pellet `j` reaches deep into (it rests on them)."""
    a = shapes[j]
    if not isinstance(a, Rect):
        return ()
    found = []
    for k, ok in enumerate(observations):
        b = shapes[k]
        if k == j or ok.state != "sleeping" or not isinstance(b, Rect):
            continue
        depth = depth_into(a, b)
        if depth > STACKED_DEPTH and depth > depth_into(b, a):
            found.append(k)
    return tuple(found)


def leaned_on_by(observations: Sequence[Obs], params: PlanParams,
                 shapes: Sequence[Shape] | None = None,
                 leans: Mapping[int, tuple[int, ...]] | None = None,
                 ) -> dict[int, tuple[int, ...]]:
    """For every pellet that supports slant pellets, the slant pellets leaning on it
    (`leans`: the scene's `supporters`, computed when not given)."""
    out: dict[int, list[int]] = {}
    leans = supporters(observations, params, shapes) if leans is None else leans
    for j, under in leans.items():
        for k in under:
            out.setdefault(k, []).append(j)
    return {k: tuple(v) for k, v in out.items()}


def near(shape_a: Shape, shape_b: Shape, reach: float) -> bool:
    """Cheap pre-test: the shapes' bounding circles come within reach of each other."""
    ra = math.hypot(shape_a.hx, shape_a.hy) if isinstance(shape_a, Rect) else shape_a.r
    rb = math.hypot(shape_b.hx, shape_b.hy) if isinstance(shape_b, Rect) else shape_b.r
    return math.hypot(shape_a.cx - shape_b.cx, shape_a.cy - shape_b.cy) < ra + rb + reach
