"""Nudges of a blocked clutter: a safe push into free space that frees pellets, or none."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from cell.planning import Obs, evaluate_all, plan_next_pick
from cell.planning.nudge import BEHIND, LENGTHS, plan_nudge, plan_push, pusher
from cell.planning.occupancy import footprints
from cell.planning.shapes import hits_wall, overlaps
from tests.planning.scene import PARAMS, slant, sleeping, standing


def lattice(nx: int, ny: int, px: float, py: float, drop: tuple[int, ...] = ()) -> list[Obs]:
    """Sleeping pellets on a grid centred on the tray, all along x, some left out."""
    out = [sleeping((i - (nx - 1) / 2) * px, (j - (ny - 1) / 2) * py, 0.0)
           for i in range(nx) for j in range(ny)]
    return [o for k, o in enumerate(out) if k not in drop]


def pushed(observations: list[Obs], moves: dict[int, tuple[float, float]]) -> list[Obs]:
    """The scene after a push: every moved pellet displaced."""
    out = list(observations)
    for i, (dx, dy) in moves.items():
        x, y, z = out[i].position
        out[i] = replace(out[i], position=(x + dx, y + dy, z))
    return out


def test_a_push_in_free_space_comes_down_behind_the_pellet_and_moves_only_it() -> None:
    obs = [sleeping(0.0, 0.0, 0.0), standing(0.0, 0.08)]
    shapes = footprints(obs, PARAMS)
    push = plan_push(0, shapes, PARAMS, 0.0, 0.03)
    assert push is not None
    # down behind the pellet's end (half its length, half the pusher, the gap), at push
    # height nothing is under the pusher
    back = PARAMS.length / 2 + PARAMS.finger_depth / 2 + BEHIND
    assert push.start == pytest.approx((-back, 0.0))
    assert push.end == pytest.approx((-back + BEHIND + 0.03, 0.0))
    assert push.moves == {0: pytest.approx((0.03, 0.0))}
    down = pusher(PARAMS, 0.0, push.start)
    assert not any(overlaps(down, s, PARAMS.safety_margin) for s in shapes)


def test_a_push_never_lands_the_pusher_on_a_pellet() -> None:
    # a standing pellet right where the pusher would come down behind the sleeping one
    obs = [sleeping(0.0, 0.0, 0.0), standing(-0.042, 0.0)]
    assert plan_push(0, footprints(obs, PARAMS), PARAMS, 0.0, 0.03) is None
    # pushed sideways the pusher comes down beside it, in free space
    assert plan_push(0, footprints(obs, PARAMS), PARAMS, math.pi / 2, 0.03) is not None


def test_a_pellet_met_on_the_way_is_carried_ahead_and_none_into_the_rim() -> None:
    obs = [sleeping(0.0, 0.0, 0.0), standing(0.035, 0.0)]
    shapes = footprints(obs, PARAMS)
    push = plan_push(0, shapes, PARAMS, 0.0, 0.03)
    assert push is not None and set(push.moves) == {0, 1}
    after = footprints(pushed(obs, push.moves), PARAMS)
    # the carried pellet ends ahead of the pushed one, not inside it
    assert not overlaps(after[0], after[1])
    assert after[1].cx > after[0].cx
    # near the rim the same push would drive it into the wall: refused
    half = PARAMS.tray_size / 2
    near_rim = [sleeping(half - 0.07, 0.0, 0.0), standing(half - 0.035, 0.0)]
    assert plan_push(0, footprints(near_rim, PARAMS), PARAMS, 0.0, 0.03) is None
    # and a pellet alone is not pushed to the rim either
    alone = [sleeping(half - 0.045, 0.0, 0.0)]
    assert plan_push(0, footprints(alone, PARAMS), PARAMS, 0.0, 0.03) is None


def test_a_packed_tray_with_no_room_for_the_pusher_is_truly_stuck() -> None:
    obs = lattice(5, 7, 0.05, 0.034)
    evaluations = evaluate_all(obs, PARAMS)
    assert not any(ev.pickable for ev in evaluations)  # every pellet case 5 or at the rim
    assert plan_nudge(obs, evaluations, PARAMS) is None


def test_a_gap_in_the_clutter_is_used_and_the_nudge_frees_what_it_says() -> None:
    obs = lattice(5, 7, 0.05, 0.034, drop=(17,))  # the middle pellet is missing
    evaluations = evaluate_all(obs, PARAMS)
    assert not any(ev.pickable for ev in evaluations)
    nudge = plan_nudge(obs, evaluations, PARAMS)
    assert nudge is not None and nudge.frees and nudge.length in LENGTHS
    shapes = footprints(obs, PARAMS)
    push = plan_push(nudge.index, shapes, PARAMS, nudge.heading, nudge.length, nudge.in_line)
    assert push is not None and push.start == nudge.start and push.end == nudge.end
    assert set(push.moves) == {nudge.index, *nudge.carried}
    # the pusher comes down in the gap, clear of every pellet and the rim
    down = pusher(PARAMS, nudge.heading, nudge.start, nudge.in_line)
    assert not hits_wall(down, PARAMS)
    assert not any(overlaps(down, s, PARAMS.safety_margin) for s in shapes)
    # once moved as planned, the planner picks one of the pellets the nudge frees
    after = pushed(obs, push.moves)
    pick, _ = plan_next_pick(after, PARAMS)
    assert pick is not None and pick.index in nudge.frees
    assert nudge.pusher_yaw == pytest.approx(
        (nudge.heading + (math.pi / 2 if nudge.in_line else 0.0)) % math.pi)
    assert f"nudge pellet {nudge.index} " in nudge.reason()
    names = [100 + i for i in range(len(obs))]  # the controller names pellets by track
    assert f"nudge pellet {100 + nudge.index} " in nudge.reason(names)
    assert str([100 + i for i in nudge.frees]) in nudge.reason(names)


def test_pellets_given_up_may_be_pushed_but_are_not_counted_freed() -> None:
    obs = lattice(5, 7, 0.05, 0.034, drop=(17,))
    evaluations = evaluate_all(obs, PARAMS)
    first = plan_nudge(obs, evaluations, PARAMS)
    assert first is not None
    again = plan_nudge(obs, evaluations, PARAMS, exclude=first.frees)
    assert again is not None and not set(again.frees) & set(first.frees)


def test_no_slant_pellet_and_none_it_leans_on_is_pushed() -> None:
    # a slant pellet leaning on a sleeping one, alone in the tray: both would be pickable
    # later, but a push of either would drop the slant one
    base = sleeping(0.0, 0.0, 0.0)
    leaning = slant(0.0, 0.025, math.pi / 2, math.radians(40), rise_yaw=3 * math.pi / 2)
    obs = [base, leaning]
    evaluations = evaluate_all(obs, PARAMS)
    assert plan_nudge(obs, evaluations, PARAMS) is None
    # with a free standing pellet beside them, that one is the one pushed
    obs.append(standing(0.08, 0.08))
    nudge = plan_nudge(obs, evaluate_all(obs, PARAMS), PARAMS)
    assert nudge is not None and nudge.index == 2 and not nudge.carried
