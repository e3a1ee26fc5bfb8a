"""Algorithm 3: every case, its path of sections and the hurdles it pushes."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import replace

import pytest

from cell.planning import Case, Obs, classify, evaluate_pellet, plan_path, section_frame
from cell.planning.occupancy import Occupancy, SectionState
from cell.planning.sections import ALL_SECTIONS
from tests.planning.scene import CU, CV, PARAMS, at, sleeping, standing

P = (0.01, -0.015)
YAWS = [0.0, math.radians(37), math.radians(120)]
CENTRES = {1: (CU, 0.0), 2: (0.0, CV), 3: (-CU, 0.0), 4: (0.0, -CV)}

# occupied sections -> case (the paper's definitions)
CASES = {
    (): Case.C1,
    (1,): Case.C2A, (3,): Case.C2A, (2,): Case.C2B, (4,): Case.C2B,
    (1, 2): Case.C3A, (1, 4): Case.C3A, (2, 3): Case.C3A, (3, 4): Case.C3A,
    (1, 3): Case.C3B, (2, 4): Case.C3C,
    (2, 3, 4): Case.C4A, (1, 2, 4): Case.C4A, (1, 3, 4): Case.C4B, (1, 2, 3): Case.C4B,
    (1, 2, 3, 4): Case.C5,
}

# (occupied, nearer end) -> (path, pushed sections); 0 is the centre
PATHS = {
    ((), 1): ((0,), ()), ((), 3): ((0,), ()),
    ((1,), 1): ((3, 0), ()), ((1,), 3): ((3, 0), ()),
    ((3,), 1): ((1, 0), ()), ((3,), 3): ((1, 0), ()),
    ((2,), 1): ((1, 0), (2,)), ((2,), 3): ((3, 0), (2,)),
    ((4,), 1): ((1, 0), (4,)), ((4,), 3): ((3, 0), (4,)),
    ((1, 2), 1): ((3, 0), (2,)), ((1, 4), 3): ((3, 0), (4,)),
    ((2, 3), 1): ((1, 0), (2,)), ((3, 4), 3): ((1, 0), (4,)),
    ((1, 3), 1): ((0,), ()), ((1, 3), 3): ((0,), ()),
    ((2, 4), 1): ((1, 0), (2, 4)), ((2, 4), 3): ((3, 0), (2, 4)),
    ((2, 3, 4), 3): ((1, 0), (2, 4)), ((1, 2, 4), 1): ((3, 0), (2, 4)),
    # 4b: down in the free long side, round the corner to the nearer end, in to the centre
    ((1, 3, 4), 3): ((2, 5, 3, 0), (5, 3, 4)), ((1, 3, 4), 1): ((2, 7, 1, 0), (7, 1, 4)),
    ((1, 2, 3), 3): ((4, 6, 3, 0), (6, 3, 2)), ((1, 2, 3), 1): ((4, 8, 1, 0), (8, 1, 2)),
    ((1, 2, 3, 4), 1): ((), ()),
}


def test_classify_every_subset_of_sections_1_to_4() -> None:
    for n in range(5):
        for occupied in itertools.combinations((1, 2, 3, 4), n):
            assert classify(set(occupied)) is CASES[occupied], occupied


@pytest.mark.parametrize("yaw", YAWS, ids=["0deg", "37deg", "120deg"])
@pytest.mark.parametrize(("occupied", "nearer"), list(PATHS), ids=str)
def test_case_path_and_hurdles(occupied: tuple[int, ...], nearer: int, yaw: float) -> None:
    """Standing neighbours in exactly the given sections; the reference picks the nearer end."""
    neighbours = [standing(*at(P, yaw, *CENTRES[s])) for s in occupied]
    scene = [sleeping(*P, yaw), *neighbours]
    reference = at(P, yaw, 0.2 if nearer == 1 else -0.2, 0.0)
    ev = evaluate_pellet(0, scene, PARAMS, reference)
    path, pushed = PATHS[(occupied, nearer)]
    assert ev.case is CASES[occupied]
    assert ev.occupancy.occupied_set() == frozenset(occupied)
    assert ev.path.sections == path
    assert ev.path.pushed_sections == pushed
    if ev.case is Case.C5:
        assert not ev.pickable and "must not be picked" in (ev.blocked or "")
        return
    assert ev.pickable
    # the hurdles are the neighbours in the long-side and end sections the fingers sweep
    swept = {s for s in pushed if s <= 4}
    assert set(ev.hurdles) == {k + 1 for k, s in enumerate(occupied) if s in swept}
    assert [s for s, _ in ev.waypoints()] == list(path)
    for section, xy in ev.waypoints():  # world xy, rotating with the pellet
        assert xy == pytest.approx(ev.frame.centre_of(section), abs=1e-12)
        assert xy == pytest.approx(at(P, yaw, *ev.frame.offset(section)), abs=1e-12)


@pytest.mark.parametrize("yaw", YAWS)
def test_yaw_and_yaw_plus_pi_are_the_same_pellet(yaw: float) -> None:
    """The detection's yaw is folded into [0, pi): both ends keep their numbers."""
    a = Obs.from_json({"state": "sleeping", "position": [*P, 0.01], "yaw": yaw})
    b = Obs.from_json({"state": "sleeping", "position": [*P, 0.01], "yaw": yaw + math.pi})
    fa, fb = section_frame(a, PARAMS), section_frame(b, PARAMS)
    assert fa.centre_of(1) == pytest.approx(fb.centre_of(1))


def _occ(pellets: Mapping[int, tuple[int, ...]], walls: set[int]) -> Occupancy:
    return Occupancy({s: SectionState(s, pellets.get(s, ()), s in walls) for s in ALL_SECTIONS})


def test_4b_avoids_a_corner_in_the_rim_and_gives_up_when_both_are() -> None:
    frame = section_frame(sleeping(0.0, 0.0, 0.0), PARAMS)
    occupied = {1: (1,), 3: (2,), 4: (3,)}
    near3 = (-1.0, 0.0)
    assert plan_path(_occ(occupied, set()), frame, near3).sections == (2, 5, 3, 0)
    assert plan_path(_occ(occupied, {5}), frame, near3).sections == (2, 7, 1, 0)
    blocked = plan_path(_occ(occupied, {5, 7}), frame, near3)
    assert blocked.sections == () and "rim" in (blocked.blocked or "")


def test_wall_blocked_end_is_never_an_approach() -> None:
    frame = section_frame(sleeping(0.0, 0.0, 0.0), PARAMS)
    path = plan_path(_occ({}, {1}), frame, reference=(1.0, 0.0))
    assert path.case is Case.C2A and path.sections == (3, 0) and path.pushed_sections == ()


def test_pellet_along_the_rim_is_refused_across_and_gripped_by_its_ends() -> None:
    """Its wall-side finger would come down in the rim: walls cannot be pushed. Its end
    faces have room: the fingers close on them, along its axis."""
    half = PARAMS.tray_size / 2
    along_rim = [sleeping(0.0, half - 0.02, 0.0)]
    ev = evaluate_pellet(0, along_rim, replace(PARAMS, end_grip=False))
    assert ev.occupancy.occupied_set() == {1, 2, 3}  # the wide end sections reach the rim too
    assert ev.case is Case.C4B and not ev.pickable and "rim" in (ev.blocked or "")
    end = evaluate_pellet(0, along_rim, PARAMS)
    assert end.pickable and end.end_grip and end.hurdles == ()
    assert math.sin(end.frame.closing_yaw) == pytest.approx(0.0, abs=1e-9)  # along the axis
    fingers = end.frame.fingers_at(0.0, 0.0)
    assert sorted(abs(f.cx) for f in fingers) == pytest.approx(
        [PARAMS.end_span / 2 + PARAMS.finger_width / 2] * 2)  # beyond the ends, not the sides
    assert "end faces" in end.summary()


def test_pellet_a_finger_width_from_the_rim_is_picked_without_pushes() -> None:
    half = PARAMS.tray_size / 2
    ev = evaluate_pellet(0, [sleeping(0.0, half - 0.036, 0.0)], PARAMS)
    assert ev.occupancy.wall(2) and not ev.occupancy.pellets(2)
    assert ev.case is Case.C2B and ev.pickable
    assert ev.path.sections == (1, 0) and ev.hurdles == () and ev.path.pushed_sections == ()
