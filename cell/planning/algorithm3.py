"""Algorithm 3 of the paper: the case from sections 1-4, and the path of sections per case.

A path is the sequence of sections the gripper passes through at push height, ending at
the pellet's centre (section 0). The first section is where the gripper comes down; it is
always empty (no pellet, no rim). Cases 1 and 3b come straight down at the centre.

"Nearer" (cases 2b, 3c, 4b) is the end section (1 or 3) whose centre is closer to a
reference point, by default the tray centre; ties go to 1. Coming in from the inner end
keeps the descent away from the rim and pushes hurdles outwards, away from the clutter.
The controller may pass the gripper's position instead.

Case 4b: the paper writes "if !2 then 4->6->3->center, if !4 then 2->5->3->center", which
starts in the occupied long-edge section; the numbers are swapped. We implement the U the
text describes: come down in the FREE long-edge section s, go round the corner to the
nearer end e, then in to the centre: s -> corner(s, e) -> e -> 0, i.e. 2->5->3, 4->6->3,
and with our mirrored corners 2->7->1, 4->8->1 when 1 is the nearer end. If the nearer
end or its corner is in the rim (walls cannot be pushed) the farther end is used; if both
are, there is no path.

Case 3b: the paper's parenthesis "(if (2&4), then nearer->center)" is copied from 3c; its
path text says "Center of the detected pellet", which we follow (the long sides, where the
fingers go down, are free).

Walls: a section reaching into the tray's rim is occupied for the classification but is
never a place to come down in or push through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from cell.planning.occupancy import Occupancy
from cell.planning.sections import CENTRE, CORNER, LONG_EDGES, SHORT_EDGES, SectionFrame
from cell.planning.shapes import Point


class Case(StrEnum):
    """The cases of Algorithm 3."""

    C1 = "1"  # surrounded by none
    C2A = "2a"  # one short edge
    C2B = "2b"  # one long edge
    C3A = "3a"  # one short + one long edge
    C3B = "3b"  # both short edges
    C3C = "3c"  # both long edges
    C4A = "4a"  # all but one short edge
    C4B = "4b"  # all but one long edge
    C5 = "5"  # all four: must not be picked


# The paper's asterisks: these paths remove hurdle pellets.
PUSHING_CASES = frozenset({Case.C2B, Case.C3A, Case.C3C, Case.C4A, Case.C4B})

CASE_TEXT = {
    Case.C1: "free on all four sides",
    Case.C2A: "one end blocked",
    Case.C2B: "one long side blocked",
    Case.C3A: "one end and one long side blocked",
    Case.C3B: "both ends blocked",
    Case.C3C: "both long sides blocked",
    Case.C4A: "only one end free",
    Case.C4B: "only one long side free",
    Case.C5: "blocked on all four sides: must not be picked now",
}


def classify(occupied: frozenset[int] | set[int]) -> Case:
    """The case from the set of occupied sections among 1-4."""
    short = [s for s in SHORT_EDGES if s in occupied]
    long = [s for s in LONG_EDGES if s in occupied]
    n = len(short) + len(long)
    if n == 0:
        return Case.C1
    if n == 1:
        return Case.C2A if short else Case.C2B
    if n == 2:
        if len(short) == 1:
            return Case.C3A
        return Case.C3B if short else Case.C3C
    if n == 3:
        return Case.C4A if len(short) == 1 else Case.C4B
    return Case.C5


@dataclass(frozen=True)
class Path:
    """The sections to pass through (ending at 0 = the centre), and whose occupants move."""

    case: Case
    sections: tuple[int, ...]  # empty when there is no path
    pushed_sections: tuple[int, ...] = ()
    blocked: str | None = None  # why there is no path

    @property
    def direct(self) -> bool:
        """The gripper comes straight down at the centre."""
        return self.sections == (CENTRE,)


def ends_by_nearness(frame: SectionFrame, reference: Point) -> tuple[int, int]:
    """Sections 1 and 3 ordered nearer first to the reference point (ties: 1 first)."""
    d1 = math.dist(frame.centre_of(1), reference)
    d3 = math.dist(frame.centre_of(3), reference)
    return (3, 1) if d3 < d1 - 1e-9 else (1, 3)


def swept_sections(sections: tuple[int, ...]) -> tuple[int, ...]:
    """Sections the fingers travel through after coming down (an end -> 0 leg sweeps 2, 4)."""
    if len(sections) < 2:
        return ()
    out = list(sections[1:-1])
    out += [s for s in LONG_EDGES if s not in out]
    return tuple(out)


def _path(case: Case, sections: tuple[int, ...], occ: Occupancy) -> Path:
    """A path whose pushed sections are the swept ones holding pellets."""
    pushed = tuple(s for s in swept_sections(sections) if occ.pellets(s))
    return Path(case, sections, pushed)


def plan_path(occ: Occupancy, frame: SectionFrame, reference: Point = (0.0, 0.0)) -> Path:
    """The path of Algorithm 3 for the occupancy around one pellet."""
    occupied = occ.occupied_set()
    case = classify(occupied)
    free_ends = [s for s in ends_by_nearness(frame, reference) if s not in occupied]
    if case in (Case.C1, Case.C3B):
        return _path(case, (CENTRE,), occ)
    if case in (Case.C2A, Case.C2B, Case.C3A, Case.C3C, Case.C4A):
        # 2a/3a/4a: the one free end; 2b/3c: the nearer of the two free ends.
        return _path(case, (free_ends[0], CENTRE), occ)
    if case is Case.C4B:
        side = next(s for s in LONG_EDGES if s not in occupied)
        for end in ends_by_nearness(frame, reference):
            corner = CORNER[(side, end)]
            if not occ.wall(corner) and not occ.wall(end):
                return _path(case, (side, corner, end, CENTRE), occ)
        return Path(case, (), blocked="both U-turns of case 4b run into the tray rim")
    return Path(case, (), blocked=CASE_TEXT[Case.C5])
