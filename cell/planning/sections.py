"""The sections around a selected pellet (paper Fig 15), each the gripper's footprint.

Frame: `u` runs along the pellet's axis (yaw), `v` is `u` turned +90 deg about +z. A lying
pellet is grasped with the gripper's closing direction (its y axis) along `v`, so the two
fingers straddle the pellet's long sides.

Footprint of the gripper on the pick plane (the box around both open fingers; the palm is
90 mm above the fingertips and never reaches a pellet):

* along `u` (non-closing): `finger_depth` = 16 mm,
* across `v` (closing): `open_span + 2 * finger_width` = (20 + 2 x 8) + 2 x 11 = 58 mm,
  where `open_span` = diameter + 2 x `grasp_clearance` is the opening used for this pellet
  (capped at the gripper's maximum width).

The margin is not baked into the footprint: every collision test grows the obstacles by
`safety_margin` instead, so the sections stay the bare size of the gripper.

Layout (`Lp` = the pellet's projected length, `d` its diameter, `a` x `b` the footprint):

    v ^   5 | 2 | 7      1, 3: beyond the ends, centres at u = +-(Lp/2 + end_gap + a/2)
      |  ---+---+---     2, 4: beside the long sides, centres at v = +-(d/2 + b/2)
      |   3 | P | 1      5, 6: the corners between 2 and 3, 4 and 3 (as the paper)
      |  ---+---+---     7, 8: the mirrored corners between 2 and 1, 4 and 1 (ours: they
      |   6 | 4 | 8            let the U-path of case 4b end at 1 as well as at 3)
      +----------------> u  (the pellet's axis; every section is a x b, a along u)

Sections 2 and 4 start right at a lying pellet's long sides, so the fingers of a grasp at
the centre lie inside them; sections 1 and 3 start `end_gap` past the ends, so a neighbour
lying parallel and touching a long side occupies 2 (or 4) but not 1 or 3. Section 0 is the
gripper at the grasp (the centre).

A frame with a `side_gap` has its sections 2 and 4 (and so the corners) that much farther
out from the sides: where a path comes down beside a standing pellet
(cell/planning/evaluate.py, `_clear_descent`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cell.planning.model import Obs, PlanParams
from cell.planning.shapes import Point, Rect

CENTRE = 0
SHORT_EDGES = (1, 3)
LONG_EDGES = (2, 4)
NEIGHBOURS = (1, 2, 3, 4)
ALL_SECTIONS = (1, 2, 3, 4, 5, 6, 7, 8)
# The corner section between a long-edge section and a short-edge section.
CORNER = {(2, 3): 5, (4, 3): 6, (2, 1): 7, (4, 1): 8}
# Unit offsets (sign along u, sign along v) of each section's centre.
_GRID = {0: (0, 0), 1: (1, 0), 2: (0, 1), 3: (-1, 0), 4: (0, -1),
         5: (-1, 1), 6: (-1, -1), 7: (1, 1), 8: (1, -1)}


@dataclass(frozen=True)
class Footprint:
    """The gripper's box on the pick plane: `along` the pellet axis, `across` it (m)."""

    along: float
    across: float
    open_span: float
    finger_width: float


def gripper_footprint(params: PlanParams, span: float | None = None) -> Footprint:
    """The footprint of the open gripper for a pellet grasp (see the module docstring),
    open to `span` (default: `open_span`, across a diameter)."""
    span = params.open_span if span is None else span
    return Footprint(params.finger_depth, span + 2 * params.finger_width, span,
                     params.finger_width)


@dataclass(frozen=True)
class SectionFrame:
    """Where the sections of one selected pellet lie, for one axis direction."""

    x: float
    y: float
    axis_yaw: float  # direction of u in the world, [0, pi)
    half_length: float  # half the projected length of the selected pellet
    half_width: float  # half its diameter
    footprint: Footprint
    end_gap: float
    side_gap: float = 0.0  # sections 2, 4 (and the corners) start this far out from the sides

    @property
    def closing_yaw(self) -> float:
        """Direction of the gripper's closing axis (its y) in the world, [0, pi)."""
        return (self.axis_yaw + math.pi / 2) % math.pi

    def offset(self, section: int) -> Point:
        """Centre of a section in the pellet frame (u, v)."""
        su, sv = _GRID[section]
        cu = self.half_length + self.end_gap + self.footprint.along / 2
        cv = self.half_width + self.side_gap + self.footprint.across / 2
        return su * cu, sv * cv

    def to_world(self, u: float, v: float) -> Point:
        """A pellet-frame point in the world."""
        c, s = math.cos(self.axis_yaw), math.sin(self.axis_yaw)
        return self.x + u * c - v * s, self.y + u * s + v * c

    def centre_of(self, section: int) -> Point:
        """World xy of a section's centre (section 0 = the pellet's centre)."""
        return self.to_world(*self.offset(section))

    def gripper_at(self, u: float, v: float) -> Rect:
        """The footprint box with the gripper centred at pellet-frame (u, v)."""
        x, y = self.to_world(u, v)
        return Rect(x, y, self.axis_yaw, self.footprint.along / 2, self.footprint.across / 2)

    def rect(self, section: int) -> Rect:
        """A section's rectangle in the world."""
        return self.gripper_at(*self.offset(section))

    def fingers_at(self, u: float, v: float) -> tuple[Rect, Rect]:
        """The two open fingers' boxes with the gripper centred at pellet-frame (u, v)."""
        fp = self.footprint
        off = fp.open_span / 2 + fp.finger_width / 2
        left = Rect(*self.to_world(u, v + off), self.axis_yaw, fp.along / 2, fp.finger_width / 2)
        right = Rect(*self.to_world(u, v - off), self.axis_yaw, fp.along / 2, fp.finger_width / 2)
        return left, right


def section_frame(obs: Obs, params: PlanParams, axis_yaw: float | None = None) -> SectionFrame:
    """The sections of a pellet; `axis_yaw` is required for (and only used by) standing ones."""
    if obs.lying:
        assert obs.yaw is not None
        yaw = obs.yaw
    elif axis_yaw is None:
        raise ValueError("a standing pellet has no axis: give the candidate axis_yaw")
    else:
        yaw = axis_yaw
    return SectionFrame(obs.position[0], obs.position[1], yaw % math.pi,
                        params.projected_length(obs) / 2, params.diameter / 2,
                        gripper_footprint(params), params.end_gap)


def end_grip_frame(obs: Obs, params: PlanParams) -> SectionFrame:
    """The sections of a sleeping pellet gripped by its end faces: the frame of a pellet
    turned a quarter turn (`u` across its axis, `v` along it), the fingers open to
    `end_span` and closing along the axis."""
    assert obs.yaw is not None
    return SectionFrame(obs.position[0], obs.position[1], (obs.yaw + math.pi / 2) % math.pi,
                        params.diameter / 2, params.length / 2,
                        gripper_footprint(params, params.end_span), params.end_gap)


def candidate_axis_yaws(params: PlanParams) -> list[float]:
    """The axis directions tried for a standing pellet: every step over [0, pi)."""
    n = max(1, round(math.pi / params.standing_yaw_step))
    return [k * math.pi / n for k in range(n)]
