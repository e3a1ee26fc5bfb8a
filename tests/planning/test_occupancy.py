"""Occupancy of the sections from synthetic neighbours, walls, and who leans on whom."""

from __future__ import annotations

import math

import pytest

from cell.planning import Obs, leaned_on_by, occupancy, section_frame, supporters
from cell.planning.occupancy import footprints
from cell.planning.sections import ALL_SECTIONS
from tests.planning.scene import CU, CV, PARAMS, D, L, at, slant, sleeping, standing

P = (0.01, -0.015)
YAWS = [0.0, math.radians(37), math.radians(120)]


def occupied_by(selected: Obs, others: list[Obs]) -> dict[int, tuple[int, ...]]:
    """Section -> indices (into others) of the pellets reaching into it; walls as -1."""
    shapes = footprints(others, PARAMS)
    occ = occupancy(section_frame(selected, PARAMS), list(enumerate(shapes)), PARAMS)
    out = {}
    for s in ALL_SECTIONS:
        hits = occ.pellets(s) + ((-1,) if occ.wall(s) else ())
        if hits:
            out[s] = hits
    return out


@pytest.mark.parametrize("yaw", YAWS)
def test_parallel_neighbour_touching_a_long_side_occupies_2_only(yaw: float) -> None:
    touching = sleeping(*at(P, yaw, 0.0, D), yaw)
    assert occupied_by(sleeping(*P, yaw), [touching]) == {2: (0,)}
    other_side = sleeping(*at(P, yaw, 0.0, -D), yaw)
    assert occupied_by(sleeping(*P, yaw), [other_side]) == {4: (0,)}


@pytest.mark.parametrize("yaw", YAWS)
def test_far_neighbour_occupies_nothing(yaw: float) -> None:
    far = [standing(*at(P, yaw, 0.0, 0.085)), sleeping(*at(P, yaw, 0.07, 0.0), yaw + 1.0)]
    assert occupied_by(sleeping(*P, yaw), far) == {}


@pytest.mark.parametrize("yaw", YAWS)
def test_standing_neighbour_in_a_section_centre_occupies_that_section(yaw: float) -> None:
    sel = sleeping(*P, yaw)
    for section, (u, v) in {1: (CU, 0), 3: (-CU, 0), 2: (0, CV), 4: (0, -CV)}.items():
        found = occupied_by(sel, [standing(*at(P, yaw, u, v))])
        assert [s for s in found if s <= 4] == [section]


@pytest.mark.parametrize("yaw", YAWS)
def test_slant_neighbour_is_foreshortened(yaw: float) -> None:
    incl = math.radians(60)
    half = (PARAMS.length * math.cos(incl) + D * math.sin(incl)) / 2  # 18.7 mm, not 20
    outer = CU + PARAMS.finger_depth / 2  # far edge of section 1
    u = outer + PARAMS.safety_margin + half + 0.0005
    sel = sleeping(*P, yaw)
    assert occupied_by(sel, [slant(*at(P, yaw, u, 0.0), yaw, incl)]) == {}
    full = occupied_by(sel, [sleeping(*at(P, yaw, u, 0.0), yaw)])
    assert {s: hit for s, hit in full.items() if s <= 4} == {1: (0,)}


def test_rim_blocks_the_sections_beyond_it() -> None:
    half = PARAMS.tray_size / 2
    near_wall = sleeping(half - 0.035, 0.0, 0.0)  # axis towards the +x rim
    found = occupied_by(near_wall, [])
    assert found[1] == (-1,) and 3 not in found and 2 not in found and 4 not in found
    along_wall = sleeping(0.0, half - 0.04, 0.0)  # long side facing the +y rim
    found = occupied_by(along_wall, [])
    assert found[2] == (-1,) and 1 not in found and 4 not in found


def test_slant_leaning_on_a_sleeping_pellet_is_supported_by_it() -> None:
    under = sleeping(-0.06, -0.06, math.pi / 2)
    leaning = slant(-0.035, -0.06, 0.0, 0.4)
    lone = sleeping(0.05, 0.05, 0.0)
    scene = [under, leaning, lone]
    assert supporters(scene, PARAMS) == {1: (0,)}
    assert leaned_on_by(scene, PARAMS) == {0: (1,)}


def test_rise_yaw_tells_the_upper_end_from_the_lower() -> None:
    under = sleeping(-0.06, -0.06, math.pi / 2)  # under the -x end
    behind = sleeping(-0.003, -0.06, math.pi / 2)  # touching the +x end head-on
    up_left = slant(-0.035, -0.06, 0.0, 0.4, rise_yaw=math.pi)
    unknown = slant(-0.035, -0.06, 0.0, 0.4)
    assert supporters([under, up_left, behind], PARAMS) == {1: (0,)}
    assert supporters([under, unknown, behind], PARAMS) == {1: (0, 2)}  # conservative


def test_slant_rests_only_on_a_lower_slant_pellet() -> None:
    low = slant(0.0, 0.0, math.pi / 2, 0.3)
    high = slant(0.02, 0.0, 0.0, 0.9)
    assert supporters([low, high], PARAMS) == {1: (0,)}


# a grid run (seed 0): a slant pellet (35 deg) leaning on a sleeping one was seen lying,
# its corner 8.5 mm inside the other's footprint; picked first, the other lifted it along
SUPPORT = sleeping(0.074513, -0.068146, 2.75046)
SEEN_LYING = sleeping(0.055421, -0.085258, 0.453973)


def test_a_pellet_seen_lying_deep_inside_another_rests_on_it() -> None:
    scene = [SUPPORT, SEEN_LYING, sleeping(0.05, 0.05, 0.0)]
    assert supporters(scene, PARAMS) == {1: (0,)}
    assert leaned_on_by(scene, PARAMS) == {0: (1,)}


@pytest.mark.parametrize("into", [0.0, 0.001, 0.0025])
def test_sleeping_pellets_touching_end_to_side_rest_on_nothing(into: float) -> None:
    # a T: the end of one against the long side of the other, perception a little off
    side = sleeping(0.0, 0.0, 0.0)
    end = sleeping(0.0, D / 2 + L / 2 - into, math.pi / 2)
    assert supporters([side, end], PARAMS) == {}
    assert supporters([end, side], PARAMS) == {}


def test_two_sleeping_pellets_overlapping_alike_rest_on_neither() -> None:
    # crossed in the middle, neither reaching deeper: no cycle, no support
    a, b = sleeping(0.0, 0.0, 0.0), sleeping(0.0, 0.0, math.pi / 2)
    assert supporters([a, b], PARAMS) == {}
