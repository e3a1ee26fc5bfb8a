"""The next-pick policy: standing grasp yaw, pick order, waiting, case 5, JSON."""

from __future__ import annotations

import json
import math
import random
from dataclasses import replace
from typing import Any

import pytest

from cell.bus.messages import PickPlan
from cell.geometry import fold_yaw, tool_down
from cell.planning import (
    Case,
    Obs,
    PlanParams,
    evaluate_pellet,
    pick_order_report,
    plan_next_pick,
)
from tests.planning.scene import CU, CV, PARAMS, at, slant, sleeping, standing


def _closing_deg(closing_yaw: float) -> float:
    return round(math.degrees(closing_yaw)) % 180


@pytest.mark.parametrize(("neighbour", "closing"), [((0.035, 0.0), 90), ((0.0, 0.035), 0),
                                                     ((-0.0247, 0.0247), 45)])
def test_standing_grasp_turns_its_fingers_away_from_a_close_neighbour(
        neighbour: tuple[float, float], closing: int) -> None:
    scene = [standing(0.0, 0.0), standing(*neighbour)]
    ev = evaluate_pellet(0, scene, PARAMS)
    assert _closing_deg(ev.frame.closing_yaw) == closing
    assert ev.case is Case.C2A and ev.hurdles == ()  # the neighbour is beyond an end


def test_standing_grasp_with_room_is_case_1_and_keeps_clear() -> None:
    scene = [standing(0.0, 0.0), standing(0.06, 0.0)]
    ev = evaluate_pellet(0, scene, PARAMS)
    assert ev.case is Case.C1 and _closing_deg(ev.frame.closing_yaw) == 90


@pytest.mark.parametrize("yaw", [0.0, math.radians(37), math.radians(120)])
def test_lying_grasp_closes_across_the_axis_and_path_rotates(yaw: float) -> None:
    p = (0.02, 0.01)
    scene = [sleeping(*p, yaw), standing(*at(p, yaw, CU, 0.0), score=0.5)]  # blocks end 1
    plan, reasons = plan_next_pick(scene, PARAMS)
    assert plan is not None and plan.index == 0 and plan.case == "2a"
    assert plan.grasp.yaw == pytest.approx(fold_yaw(yaw))  # of yaw and yaw + pi, nearer 0
    assert plan.grasp.quat == pytest.approx(tool_down(0, 0, 0, fold_yaw(yaw))[3:])
    assert plan.grasp.closing_yaw == pytest.approx((yaw + math.pi / 2) % math.pi)
    assert plan.grasp.z == pytest.approx(PARAMS.min_grasp_z)
    assert [w.section for w in plan.path] == [3]
    assert (plan.path[0].x, plan.path[0].y) == pytest.approx(at(p, yaw, -CU, 0.0))
    assert plan.waypoints[-1].section == 0
    assert (plan.waypoints[-1].x, plan.waypoints[-1].y) == pytest.approx(p)
    assert reasons == []  # the other one is pickable, only later


def _scene() -> list[Obs]:
    return [
        sleeping(-0.05, 0.055, 0.0, score=0.90),  # 0: isolated, case 1
        standing(0.055, 0.055, score=0.92),  # 1: isolated, case 1, standing
        sleeping(0.04, -0.055, 0.0, score=0.99),  # 2: touching 3 side by side: 2b, 1 push
        sleeping(0.04, -0.035, 0.0, score=0.99),  # 3
        sleeping(-0.06, -0.045, math.pi / 2, score=0.99),  # 4: slant 5 leans on it
        slant(-0.035, -0.045, 0.0, 0.4, score=0.95, rise_yaw=math.pi),  # 5: case 2a
    ]


def test_pick_order_on_a_small_scene() -> None:
    report = pick_order_report(_scene(), PARAMS)
    order = [r.index for r in report if r.rank is not None]
    # no pushes first (standing before lying at equal score, direct before a slide),
    # then the pushing ones; the pellet under the slant one waits
    assert order == [1, 0, 5, 3, 2]
    by_index = {r.index: r for r in report}
    assert by_index[4].rank is None and by_index[4].waiting_for == (5,)
    assert by_index[4].pickable and "waits" in by_index[4].reason
    assert by_index[2].case == "2b" and by_index[2].hurdles == (3,)
    assert by_index[5].case == "2a" and by_index[5].hurdles == ()
    assert by_index[0].case == "1" and by_index[1].case == "1"
    json.dumps([r.to_json() for r in report])
    plan, reasons = plan_next_pick(_scene(), PARAMS)
    assert plan is not None and plan.index == 1 and plan.path == []
    assert plan.grasp.z == pytest.approx(PARAMS.length / 2)
    assert len(reasons) == 1 and "pellet 4" in reasons[0]


def test_a_pellet_whose_pick_failed_goes_after_the_others_and_can_be_given_up() -> None:
    # order without failures: [1, 0, 5, 3, 2]
    plan, _ = plan_next_pick(_scene(), PARAMS, failed={1: 1})
    assert plan is not None and plan.index == 0  # the next in rank, not the failed one
    plan, _ = plan_next_pick(_scene(), PARAMS, failed={1: 2, 0: 1, 5: 1, 3: 1, 2: 1})
    assert plan is not None and plan.index == 0  # fewest failures first, rank within them
    plan, reasons = plan_next_pick(_scene(), PARAMS, exclude={1, 0, 5, 3, 2})
    assert plan is None
    assert sum("given up after failed picks" in r for r in reasons) == 5
    # an excluded pellet still occupies its place: pellet 3 stays the hurdle of pellet 2
    plan, _ = plan_next_pick(_scene(), PARAMS, exclude={1, 0, 5, 3})
    assert plan is not None and plan.index == 2 and plan.case == "2b" and plan.hurdles == [3]


def test_a_doubtful_pellet_goes_after_the_others_with_as_many_failed_picks() -> None:
    # order without either: [1, 0, 5, 3, 2]
    plan, _ = plan_next_pick(_scene(), PARAMS, doubtful={1, 0})
    assert plan is not None and plan.index == 5
    plan, _ = plan_next_pick(_scene(), PARAMS, doubtful={1, 0, 5, 3, 2})
    assert plan is not None and plan.index == 1  # all doubtful: the rank decides
    # a failed pick weighs more than a doubt
    plan, _ = plan_next_pick(_scene(), PARAMS, failed={5: 1, 3: 1, 2: 1}, doubtful={1, 0})
    assert plan is not None and plan.index == 1


def test_pellet_is_picked_once_the_slant_one_is_gone() -> None:
    scene = _scene()[4:5]  # the pellet that was under the slant one, alone
    plan, _ = plan_next_pick(scene, PARAMS)
    assert plan is not None and plan.index == 0 and plan.case == "1"


def test_only_case_5_left_returns_none_with_reasons() -> None:
    # a centre pellet boxed in on all four sides by its neighbours ...
    cross = [sleeping(0.0, 0.0, 0.0), sleeping(0.045, 0.0, 0.0), sleeping(-0.045, 0.0, 0.0),
             sleeping(0.0, 0.025, 0.0), sleeping(0.0, -0.025, 0.0)]
    report = {r.index: r for r in pick_order_report(cross, PARAMS)}
    assert report[0].case == "5" and report[0].rank is None and not report[0].pickable
    plan, _ = plan_next_pick(cross, PARAMS)
    assert plan is not None and plan.index != 0
    # ... and a tray so small that every section of every pellet is in the rim
    tight = PlanParams(tray_size=0.05)
    plan, reasons = plan_next_pick([sleeping(0.0, 0.0, 0.0), standing(0.012, 0.012)], tight)
    assert plan is None
    assert len(reasons) == 2 and all("case 5" in r and "must not be picked" in r for r in reasons)
    assert plan_next_pick([], PARAMS) == (None, [])


def test_bus_json_goes_straight_in_and_the_plan_goes_straight_out() -> None:
    pellets: list[dict[str, Any]] = [
        {"state": "sleeping", "pixel": [1, 2], "position": [0.01, 0.0, 0.01], "yaw": 3.0,
         "inclination": 0.0, "in_cluster": False, "method": "pca_svr", "score": 0.9},
        {"state": "standing", "pixel": [5, 6], "position": [-0.08, 0.05, 0.02], "yaw": None,
         "inclination": 1.5708, "in_cluster": False, "method": "hough", "score": 0.97},
    ]
    msg = {"frame_id": 3, "pellets": pellets}
    plan, reasons = plan_next_pick(pellets, PARAMS)
    assert plan is not None and reasons == []
    assert plan_next_pick(msg, PARAMS)[0] == plan
    out = json.loads(json.dumps(plan.model_dump(mode="json")))
    assert out["index"] == 1 and out["case"] == "1" and out["path"] == []
    assert set(out["grasp"]) == {"x", "y", "z", "yaw", "quat"}
    assert out["hurdles"] == [] and out["push_z"] == PARAMS.push_height
    assert PickPlan.model_validate(out) == plan  # what goes on the bus comes back the same


def test_bad_detection_names_the_field() -> None:
    with pytest.raises(ValueError, match="state"):
        plan_next_pick([{"state": "flying", "position": [0, 0, 0]}], PARAMS)
    with pytest.raises(ValueError, match="yaw"):
        plan_next_pick([{"state": "sleeping", "position": [0, 0, 0.01], "yaw": None}], PARAMS)


def test_random_clutter_plans_are_consistent() -> None:
    rng = random.Random(7)
    half = PARAMS.tray_size / 2 - 0.02
    for _ in range(5):
        scene: list[Obs] = []
        for _ in range(25):
            x, y = rng.uniform(-half, half), rng.uniform(-half, half)
            kind = rng.random()
            if kind < 0.3:
                scene.append(standing(x, y, score=rng.random()))
            elif kind < 0.75:
                scene.append(sleeping(x, y, rng.uniform(0, math.pi), score=rng.random()))
            else:
                scene.append(slant(x, y, rng.uniform(0, math.pi), rng.uniform(0.2, 1.2),
                                   score=rng.random()))
        plan, reasons = plan_next_pick(scene, PARAMS)
        report = pick_order_report(scene, PARAMS)
        assert len(report) == len(scene)
        if plan is None:
            assert len(reasons) == len(scene)
            continue
        assert report[0].index == plan.index and report[0].rank == 1
        assert plan.case != "5" and plan.index not in plan.hurdles
        assert len(reasons) == sum(r.rank is None for r in report)
        for w in plan.waypoints:
            assert abs(w.x) < PARAMS.tray_size / 2 and abs(w.y) < PARAMS.tray_size / 2


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_a_path_that_would_push_a_hurdle_into_the_rim_is_refused(side: float) -> None:
    # the path comes in along the pellet's axis towards the rim and sweeps the standing
    # pellet beside it along: 6 cm from the rim that is fine, 2.6 cm from it is not
    free = evaluate_pellet(0, [sleeping(side * 0.07, 0.0, 0.0), standing(side * 0.07, 0.032)],
                           PARAMS)
    assert free.pickable and free.hurdles == (1,)
    near = evaluate_pellet(0, [sleeping(side * 0.104, 0.0, 0.0),
                               standing(side * 0.104, 0.032)], PARAMS)
    assert not near.pickable and near.blocked == "the path would push pellets [1] into the tray rim"
    assert "into the tray rim" in near.summary()


@pytest.mark.parametrize("x", [0.075, 0.085])
def test_a_leg_across_the_axis_pushes_a_hurdle_as_far_as_its_leading_finger(x: float) -> None:
    """Case 4b's leg from the corner to the end runs across the pellet's axis: its leading
    finger, not the gripper's centre, ends a finger's offset ahead (dense seed 0: a
    sleeping pellet between a standing one and the rim went over it in three runs)."""
    from cell.planning.algorithm3 import Case, Path
    from cell.planning.evaluate import pushed_into_rim
    from cell.planning.occupancy import footprints
    from cell.planning.sections import section_frame

    scene = [standing(x, 0.0), sleeping(x + 0.023, 0.022, math.pi / 2)]
    frame = section_frame(scene[0], PARAMS, axis_yaw=math.pi / 2)  # -v is +x: the rim
    path = Path(Case.C4B, (2, 7, 1, 0))
    obstacles = [(1, footprints(scene, PARAMS)[1])]
    # the leading finger ends 29.5 mm out from the pellet, the hurdle 20 mm wide beyond it
    edge = x + PARAMS.open_span / 2 + PARAMS.finger_width + PARAMS.diameter
    assert (edge > PARAMS.tray_size / 2) == (x == 0.085)
    assert pushed_into_rim(path, frame, obstacles, PARAMS) == ([1] if x == 0.085 else [])


def test_the_pellet_a_lying_one_rests_on_waits_for_it() -> None:
    from tests.planning.test_occupancy import SEEN_LYING, SUPPORT

    # the recorded pair, moved to the tray centre (clear of the rim)
    dx, dy = -0.065, 0.077
    support, leaner = (sleeping(o.position[0] + dx, o.position[1] + dy, o.yaw or 0.0)
                       for o in (SUPPORT, SEEN_LYING))
    plan, reasons = plan_next_pick([support, leaner], PARAMS)
    assert "pellet 0 (sleeping): waits, slant pellets [1] lean on it" in reasons
    assert plan is not None and plan.index == 1


# grid seed 1, before a stir: a slant pellet leaning on a sleeping one, by the rim
LEANS_BY_THE_RIM = [
    Obs("sleeping", (-0.002527, 0.06352, 0.01), 0.394607, 0.0, True, 0.9861),
    Obs("slant", (-0.014953, 0.079608, 0.019868), 2.449274, 0.630448, True, 0.9986),
]


def test_a_slant_pellet_is_gripped_straight_down_over_the_lying_ones_round_it() -> None:
    plan, reasons = plan_next_pick(LEANS_BY_THE_RIM, PARAMS)
    assert plan is not None and plan.index == 1 and plan.state == "slant"
    assert plan.path == [] and plan.hurdles == []  # straight down, pushing nothing
    assert "pellet 0 (sleeping): waits, slant pellets [1] lean on it" in reasons


def test_a_standing_pellet_beside_a_slant_one_still_blocks_its_fingers() -> None:
    slant_one = LEANS_BY_THE_RIM[1]
    sx, sy = at(slant_one.position[:2], slant_one.yaw or 0.0, 0.0, CV)  # a finger's place
    plan, _ = plan_next_pick([*LEANS_BY_THE_RIM, standing(sx, sy)], PARAMS)
    assert plan is None or plan.index != 1


def test_a_low_slant_pellet_is_not_gripped_over_its_neighbours() -> None:
    low = Obs("slant", (-0.014953, 0.079608, 0.014), 2.449274, 0.25, True, 0.9986)
    plan, _ = plan_next_pick([LEANS_BY_THE_RIM[0], low], PARAMS)
    assert plan is None or plan.index != 1


# bin seed 0 of a quick bench, before its one stir: two slant pellets, each leaning on a
# sleeping one, a finger of each coming down on the other
CROSSED_SLANT = [
    Obs("slant", (0.049504, -0.009152, 0.020688), 0.456975, 0.717958, True, 0.9923, 0.456975),
    Obs("sleeping", (0.067029, -0.001051, 0.01), 1.670043, 0.0, True, 0.975),
    Obs("slant", (0.012864, -0.00162, 0.019988), 0.986624, 0.642258, True, 0.9901, 4.128216),
    Obs("sleeping", (-0.00005, -0.01978, 0.01), 1.959465, 0.0, True, 0.9867),
]


def test_a_slant_pellet_is_gripped_off_centre_where_its_centred_fingers_meet_another() -> None:
    centred = evaluate_pellet(0, CROSSED_SLANT, PARAMS, under=(1,))
    assert centred.shift > 0.0 and centred.pickable
    plan, _ = plan_next_pick(CROSSED_SLANT, PARAMS)
    assert plan is not None and plan.index == 0 and plan.grip_shift == centred.shift
    o = CROSSED_SLANT[0]
    # the grip is that far along the axis towards the raised end: out and up
    run = math.hypot(plan.grasp.x - o.position[0], plan.grasp.y - o.position[1])
    assert run == pytest.approx(plan.grip_shift * math.cos(o.inclination), abs=1e-9)
    assert math.atan2(plan.grasp.y - o.position[1], plan.grasp.x - o.position[0]) == \
        pytest.approx(o.rise_yaw)
    assert plan.grasp.z == pytest.approx(o.position[2] + plan.grip_shift * math.sin(o.inclination))
    # with its rising end unknown it is not gripped off centre, and the clutter is stuck
    unknown = [replace(o, rise_yaw=None), *CROSSED_SLANT[1:]]
    plan, _ = plan_next_pick(unknown, PARAMS)
    assert plan is None


# hole seed 2 of a quick bench: a slant pellet leaning on a sleeping one, which its path
# pushed; the fingers closed on both and both came up
LEANS_ON_ITS_HURDLE = [
    Obs("sleeping", (-0.024381, 0.00403, 0.01), 1.857707, 0.0, True, 0.9832),
    Obs("slant", (-0.038491, -0.008437, 0.021123), 0.729875, 0.772875, True, 0.9847, 0.729875),
]


def test_a_slant_pellet_path_never_pushes_the_pellet_it_leans_on() -> None:
    ev = evaluate_pellet(1, LEANS_ON_ITS_HURDLE, PARAMS)
    assert ev.pickable and ev.over_lying and ev.hurdles == ()
    plan, reasons = plan_next_pick(LEANS_ON_ITS_HURDLE, PARAMS)
    assert plan is not None and plan.index == 1
    assert plan.path == [] and plan.hurdles == []  # straight down, pushing nothing
    assert "gripped straight down over the lying pellets round it" in plan.reason
    assert "pellet 0 (sleeping): waits, slant pellets [1] lean on it" in reasons
    # with a standing pellet where its fingers come down, it is not picked at all
    sx, sy = at(LEANS_ON_ITS_HURDLE[1].position[:2], 0.729875, 0.0, -CV)
    blocked = evaluate_pellet(1, [*LEANS_ON_ITS_HURDLE, standing(sx, sy)], PARAMS)
    assert not blocked.pickable
    assert blocked.blocked == "the path would push pellets [0] it leans on"


@pytest.mark.parametrize("room", [True, False], ids=["room", "no-room"])
def test_a_standing_pellet_in_case_4b_is_come_down_beside_clear_of_its_rim(room: bool) -> None:
    """Case 4b comes down beside the pellet: `end_gap` farther out than the section that
    decides its case, where the gripper has room there (evaluate.py, `_clear_descent`)."""
    scene = [standing(0.0, 0.0), sleeping(0.031, 0.0, math.pi / 2),
             sleeping(-0.031, 0.0, math.pi / 2), sleeping(0.0, -0.021, 0.0)]
    if not room:  # just beyond the section: in the gripper's way 4 mm farther out
        scene.append(standing(0.0, 0.081))
    ev = evaluate_pellet(0, scene, PARAMS)
    assert ev.case == "4b" and ev.pickable and ev.occupancy.occupied_set() == {1, 3, 4}
    side = PARAMS.diameter / 2 + (PARAMS.open_span + 2 * PARAMS.finger_width) / 2
    down = side + (PARAMS.end_gap if room else 0.0)
    (first, (x, y)), (corner, (_, cy)) = ev.waypoints()[:2]
    assert (first, corner) == (2, 7)
    assert (x, y) == pytest.approx((0.0, down), abs=1e-9) and cy == pytest.approx(down)
