"""Look once, pick several: which picks keep the look, and a kept look skips view and capture."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import py_trees
import pytest
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.codec import JSON, encode
from cell.bus.messages import Pellet, PickPlan
from cell.config import CellConfig
from cell.planning import PlanParams, plan_next_pick
from tests.trees.conftest import Bus, FakeDriver, bb_get, make_tree, tick_until, tick_until_done
from tests.trees.test_plan import hurdle_scene, pellet
from trees import board, look
from trees.bus_action import Context
from trees.common import SAFE_Z, Compute, pick_view
from trees.look import KEPT, KeptLook, kept_after, untouched_by
from trees.pick import approach_targets
from trees.plan import CANDIDATE, SIDE_LOOK, WantSideLook
from trees.tracks import (
    MISSES_TO_LOSE,
    PICK_VIEW,
    READMITS,
    SIDE_AXES,
    SIDE_VIEW,
    SIDE_VIEW_Y,
    STATE_CHANGE_M,
    TRACK_GATE_M,
    VIEW_NAMES,
    Tracks,
)


def apart() -> list[Pellet]:
    """Three sleeping pellets far apart: any pick touches only its own pellet."""
    return [pellet(-0.08, -0.08), pellet(0.0, 0.06, yaw=1.0), pellet(0.08, -0.05, yaw=2.0)]


def first_pick(scene: list[Pellet]) -> PickPlan:
    plan, _ = plan_next_pick(scene, PlanParams.from_config(CellConfig()))
    assert plan is not None
    return plan.model_copy(update={"target": scene[plan.index]})


def test_a_pick_that_touches_nothing_keeps_the_rest_of_the_look() -> None:
    scene = apart()
    plan = first_pick(scene)
    assert untouched_by(plan)
    kept = kept_after(plan, scene, picks=1, limit=3)
    assert kept is not None and kept.picks == 1
    assert kept.pellets == [p for i, p in enumerate(scene) if i != plan.index]


def test_a_push_a_cluster_a_slant_target_or_the_limit_end_the_look() -> None:
    scene = hurdle_scene()
    pushing = first_pick(scene)
    assert pushing.hurdles and not untouched_by(pushing)
    assert kept_after(pushing, scene, picks=1, limit=3) is None
    clean = first_pick(apart())
    for target in (clean.target.model_copy(update={"in_cluster": True}),  # type: ignore[union-attr]
                   clean.target.model_copy(update={"state": "slant"})):  # type: ignore[union-attr]
        assert not untouched_by(clean.model_copy(update={"target": target}))
    assert kept_after(clean, apart(), picks=3, limit=3) is None  # the look served its picks
    alone = [pellet(0.0, 0.0)]
    assert kept_after(first_pick(alone), alone, picks=1, limit=3) is None  # only a look says clear


def test_a_kept_look_counts_no_track_missing_again() -> None:
    tracks = Tracks()
    ids, _ = tracks.observe(apart())
    for _ in range(MISSES_TO_LOSE + 1):
        _, lost = tracks.observe(apart()[1:], fresh=False)
        assert lost == []
    # only new looks count: the track is lost at the MISSES_TO_LOSE-th new look without it
    for _ in range(MISSES_TO_LOSE - 1):
        assert tracks.observe(apart()[1:])[1] == []
    assert tracks.observe(apart()[1:])[1] == [ids[0]]


def clustered() -> list[Pellet]:
    """Two touching sleeping pellets and one apart."""
    pair = [pellet(0.0, 0.0, yaw=0.0), pellet(0.0, 0.022, yaw=0.0)]
    return [p.model_copy(update={"in_cluster": True}) for p in pair] + [pellet(0.08, -0.05)]


def moved(p: Pellet, dx: float = 0.0, dyaw: float = 0.0, state: str | None = None) -> Pellet:
    return p.model_copy(update={"position": (p.position[0] + dx, *p.position[1:]),
                                "yaw": (p.yaw or 0.0) + dyaw, "state": state or p.state})


def test_a_clustered_pellet_is_confirmed_when_the_side_view_sees_it_alike() -> None:
    tracks = Tracks()
    scene = clustered()
    ids, _ = tracks.observe(scene, view=PICK_VIEW)
    # one view: the pair is doubtful, the lone pellet is not (isolated, seen from the pick view)
    assert tracks.doubtful(ids, scene) == {0, 1}
    # the side view sees pellet 0 alike (within the gates), pellet 1 crosswise (20° off)
    side = [moved(scene[0], dx=0.003, dyaw=math.radians(8)),
            moved(scene[1], dyaw=math.radians(20)), scene[2]]
    ids2, _ = tracks.observe(side, view=SIDE_VIEW)
    assert ids2 == ids and tracks.doubtful(ids2, side) == {1}
    # a kept look is no sighting: nothing changes
    assert tracks.observe(side, fresh=False)[0] == ids and tracks.doubtful(ids, side) == {1}
    # the pick view again: compared with the side view's latest look
    again = [scene[0], moved(scene[1], dyaw=math.radians(20)), scene[2]]
    tracks.observe(again, view=PICK_VIEW)
    assert tracks.doubtful(ids, again) == set()


@pytest.mark.parametrize("change", ["state", "place", "axis"])
def test_two_views_that_disagree_leave_the_pellet_doubtful(change: str) -> None:
    tracks = Tracks()
    scene = clustered()
    ids, _ = tracks.observe(scene)
    other = {"state": moved(scene[0], state="slant"), "place": moved(scene[0], dx=0.007),
             "axis": moved(scene[0], dyaw=math.radians(12))}[change]
    side = [other, *scene[1:]]
    tracks.observe(side, view=SIDE_VIEW)
    assert tracks.doubtful(ids, side) == {0}


@pytest.mark.parametrize(("third", "doubtful"), [("pick", False), ("side", False),
                                                 ("neither", True)])
def test_the_second_side_view_decides_where_two_views_disagree(third: str,
                                                              doubtful: bool) -> None:
    tracks = Tracks()
    scene = clustered()
    ids, _ = tracks.observe(scene, view=PICK_VIEW)
    side = [moved(scene[0], state="slant"), *scene[1:]]
    tracks.observe(side, view=SIDE_VIEW)
    assert 0 in tracks.doubtful(ids, side)
    seen = {"pick": scene[0], "side": side[0],
            "neither": moved(scene[0], dyaw=math.radians(30))}[third]
    look = [moved(seen, dx=0.002), *scene[1:]]
    assert tracks.observe(look, view=SIDE_VIEW_Y)[0] == ids
    assert (0 in tracks.doubtful(ids, look)) is doubtful


def test_a_pellet_only_the_side_view_saw_is_doubtful_even_alone() -> None:
    tracks = Tracks()
    scene = clustered()
    tracks.observe(scene[:2])
    ids, _ = tracks.observe(scene, view=SIDE_VIEW)  # pellet 2 is new in the side look
    assert 2 in tracks.doubtful(ids, scene)


def test_a_doubtful_target_gets_a_look_from_the_side_view_first(
    cfg: CellConfig, ctx: Context, driver: FakeDriver, events: list[dict[str, Any]]
) -> None:
    writer = py_trees.blackboard.Client(name="test-confirm")
    board.register(writer, writes=(CANDIDATE, SIDE_LOOK, board.LOOK_PICKS))
    replanned: list[int] = []

    def replan() -> Compute:
        return Compute("Replan", lambda bb: replanned.append(1))

    CANDIDATE.write(writer, first_pick(clustered()).model_copy(
        update={"doubtful": True, "track": 7}))
    SIDE_LOOK.write(writer, False)
    tree = make_tree(look.confirm(cfg, replan), ctx)
    assert tick_until_done(tree) == Status.SUCCESS  # nothing to confirm
    assert driver.moves == [] and driver.captures == 0 and not replanned
    SIDE_LOOK.write(writer, True)
    board.LOOK_PICKS.write(writer, 2)  # the plan came from a look kept for two picks
    tree = make_tree(look.confirm(cfg, replan), ctx)
    tick_until(tree, lambda: bb_get(board.VIEW.path) == "pick_area_side")
    assert driver.captures == 1
    # the side look is a new one: a sighting, and the pick comes from the view
    assert bb_get(board.LOOK_PICKS.path) == 0
    main, side = pick_view(cfg)["pose"], pick_view(cfg, SIDE_AXES[SIDE_VIEW])["pose"]
    assert driver.moves[-1]["pose"] == pytest.approx(side)
    assert side[0] - main[0] == pytest.approx(cfg.camera.side_view_offset)
    assert side[1:] == pytest.approx(main[1:])
    # the tree may already have asked perception/detect, which nobody answers here: an
    # error event after the look's, on a slow machine; the look events are the test's
    looks = [e for e in events if e["kind"].startswith("look.")]
    assert [e["kind"] for e in looks] == ["look.side"]
    assert looks[0]["track"] == 7 and looks[0]["state"] == "sleeping"
    assert looks[0]["view"] == "pick_area_side"


@pytest.fixture
def perception(bus: Bus, cfg: CellConfig) -> Iterator[None]:
    """perception/detect answered at once: no pellets (the plan after a look is the test's)."""
    def serve(query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode({"frame_id": 0, "pellets": [], "timing_ms": 1.0}),
                    encoding=JSON)
        query.drop()

    q = bus.driver.declare_queryable(keys.key(cfg.cell.id, keys.PERCEPTION_DETECT), serve)
    yield
    q.undeclare()


@pytest.mark.usefixtures("perception")
@pytest.mark.parametrize("still_doubtful", [True, False])
def test_a_target_the_two_views_disagree_on_gets_the_second_side_view(
    cfg: CellConfig, ctx: Context, driver: FakeDriver, events: list[dict[str, Any]],
    still_doubtful: bool
) -> None:
    writer = py_trees.blackboard.Client(name="test-second-side")
    board.register(writer, writes=(CANDIDATE, SIDE_LOOK))
    plans: list[str] = []

    def replan() -> Compute:
        # the plan again from the look just taken: after the first side look the target is
        # still doubtful (the views disagreed) or not; after the second it is decided
        def fn(bb: py_trees.blackboard.Client) -> None:
            plans.append(bb_get(board.VIEW.path))
            SIDE_LOOK.write(writer, still_doubtful and len(plans) == 1)
        return Compute("Replan", fn)

    CANDIDATE.write(writer, first_pick(clustered()).model_copy(
        update={"doubtful": True, "track": 3}))
    SIDE_LOOK.write(writer, True)
    tree = make_tree(look.confirm(cfg, replan), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    looked = ["pick_area_side", "pick_area_side_y"] if still_doubtful else ["pick_area_side"]
    assert plans == looked and driver.captures == len(looked)
    assert [e["view"] for e in events if e["kind"] == "look.side"] == looked
    main, last = pick_view(cfg)["pose"], driver.moves[-1]["pose"]
    dx, dy = SIDE_AXES[VIEW_NAMES.index(looked[-1])]
    d = cfg.camera.side_view_offset
    assert [last[0] - main[0], last[1] - main[1]] == pytest.approx([dx * d, dy * d], abs=1e-6)
    assert last[2:] == pytest.approx(main[2:], abs=1e-6)


@pytest.mark.usefixtures("perception")
def test_one_side_look_per_cycle_when_the_config_says_so(
    ctx: Context, driver: FakeDriver, events: list[dict[str, Any]]
) -> None:
    cfg = CellConfig.model_validate({"tree": {"side_looks": 1}})
    writer = py_trees.blackboard.Client(name="test-one-side")
    board.register(writer, writes=(CANDIDATE, SIDE_LOOK))
    CANDIDATE.write(writer, first_pick(clustered()).model_copy(update={"doubtful": True}))
    SIDE_LOOK.write(writer, True)
    # the plan after the side look would ask again: there is no second side look to take
    tree = make_tree(look.confirm(cfg, lambda: Compute("Replan", lambda bb: None)), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.captures == 1 and [e["view"] for e in events] == ["pick_area_side"]


@pytest.mark.parametrize(("doubtful", "view", "wants"), [
    (True, "pick_area", True), (True, "pick_area_side", True), (True, "pick_area_side_y", False),
    (False, "pick_area", False), (False, "pick_area_side", False)])
def test_the_plan_wants_a_look_from_each_side_view_for_a_doubtful_target_once(
    cfg: CellConfig, ctx: Context, doubtful: bool, view: str, wants: bool
) -> None:
    writer = py_trees.blackboard.Client(name="test-want")
    board.register(writer, writes=(CANDIDATE, board.VIEW, SIDE_LOOK))
    CANDIDATE.write(writer, first_pick(clustered()).model_copy(update={"doubtful": doubtful}))
    board.VIEW.write(writer, view)
    SIDE_LOOK.write(writer, False)
    tree = make_tree(WantSideLook("WantSideLook", cfg), ctx)
    assert tick_until_done(tree) == (Status.SUCCESS if wants else Status.FAILURE)
    assert bb_get(SIDE_LOOK.path) is wants


def test_from_a_station_the_approach_ends_at_transit_height() -> None:
    plan = first_pick(apart())
    (view_path,) = approach_targets(plan)
    (station,) = approach_targets(plan, from_station=True)
    assert station["pose"][:2] == view_path["pose"][:2] and station["pose"][2] == SAFE_Z
    assert view_path["pose"][2] < SAFE_Z and not station.get("linear")
    # in the configuration it would have coming from the view, not the station's
    assert station["near_home"] is True and "near_home" not in view_path


def _keep(pellets: list[Pellet] | None, picks: int = 1) -> None:
    writer = py_trees.blackboard.Client(name="test-keep")
    writer.register_key(KEPT.path, access=py_trees.common.Access.WRITE)
    KEPT.write(writer, None if pellets is None else KeptLook(pellets, picks))


def test_a_kept_look_needs_no_view_move_and_no_capture(
    cfg: CellConfig, ctx: Context, driver: FakeDriver, events: list[dict[str, Any]]
) -> None:
    _keep(apart(), picks=2)
    tree = make_tree(look.create(cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.moves == [] and driver.captures == 0
    reader = py_trees.blackboard.Client(name="test-read")
    board.register(reader, reads=(board.DETECTIONS, board.LOOK_PICKS, KEPT))
    assert board.DETECTIONS.read(reader) == apart()
    assert board.LOOK_PICKS.read(reader) == 2
    assert KEPT.read(reader) is None  # used once: a failure on the way means a new look
    assert [e["kind"] for e in events] == ["look.kept"]


@pytest.mark.parametrize("kept", [None, "used"])
def test_without_a_kept_look_the_cycle_goes_to_the_view_and_captures(
    cfg: CellConfig, ctx: Context, driver: FakeDriver, kept: str | None
) -> None:
    tree = make_tree(look.create(cfg), ctx)
    if kept == "used":  # the look kept for the last cycle is not kept for this one too
        _keep(apart())
        assert tick_until_done(tree) == Status.SUCCESS
        tree = make_tree(look.create(cfg), ctx)
    tick_until(tree, lambda: driver.captures == 1)
    assert len(driver.moves) == 1 and "pose" in driver.moves[0]
    reader = py_trees.blackboard.Client(name="test-read")
    board.register(reader, reads=(board.LOOK_PICKS,))
    assert board.LOOK_PICKS.read(reader) == 0


@pytest.mark.parametrize("now_deg", [-170.0, -60.0, 0.0, 80.0, 175.0])
@pytest.mark.parametrize("grasp_deg", [-90.0, -30.0, 45.0, 120.0])
def test_from_a_station_the_grasp_turns_to_within_a_quarter_turn_of_the_tool(
    now_deg: float, grasp_deg: float
) -> None:
    from cell.bus.messages import Grasp
    from trees.plan import nearer_turn

    tcp = Grasp.down(0.1, 0.2, 0.15, math.radians(now_deg)).pose()
    grasp = Grasp.down(0.0, 0.0, 0.01, math.radians(grasp_deg))
    chosen = nearer_turn(grasp, tcp)
    turn = (chosen.yaw - math.radians(now_deg) + math.pi) % (2 * math.pi) - math.pi
    assert abs(turn) <= math.pi / 2 + 1e-9
    # the same grasp: the same point and the same line of the fingers
    assert chosen.pose()[:3] == grasp.pose()[:3]
    assert math.isclose(math.cos(2 * chosen.yaw), math.cos(2 * grasp.yaw), abs_tol=1e-9)
    assert nearer_turn(grasp, None) == grasp


def test_a_track_keeps_to_a_pellet_of_its_state() -> None:
    # a standing pellet and a sleeping one 24 mm apart; the sleeping one is pushed 15 mm
    # towards where the standing one stood, and the standing one is not seen: the nearer
    # track (the standing one's, 9 mm) must not take the sleeping detection from its own
    # (15 mm)
    stand, lie = pellet(0.0, 0.0, state="standing"), pellet(0.024, 0.0)
    tracks = Tracks()
    ids, _ = tracks.observe([stand, lie])
    pushed = moved(lie, dx=-0.015)
    assert STATE_CHANGE_M > 0.015 - 0.009 and TRACK_GATE_M > 0.015
    assert tracks.observe([pushed])[0] == [ids[1]]
    # a standing pellet toppled by a push is still itself when nothing else is near
    tracks = Tracks()
    ids, _ = tracks.observe([stand])
    assert tracks.observe([moved(pellet(0.0, 0.0), dx=0.008)])[0] == ids


@pytest.mark.parametrize(("beside", "same"), [(0.022, True), (0.08, False)])
def test_a_neighbour_lifted_with_a_pellet_is_itself_where_it_fell(beside: float,
                                                                  same: bool) -> None:
    # a pellet is picked; a neighbour touching it came up with it unseen and fell back
    # 12 cm away: the next look finds it there, and it is the neighbour's track still.
    # A pellet that was not beside the pick and is seen nowhere near is not that one.
    target, other = pellet(0.0, 0.0), pellet(0.0, beside)
    tracks = Tracks()
    ids, _ = tracks.observe([target, other])
    tracks.start(ids[0])
    tracks.lifted()
    tracks.placed()
    fell = pellet(0.0, beside + 0.12)
    got, _ = tracks.observe([fell])
    assert (got == [ids[1]]) is same


def test_a_pellet_given_up_where_it_lay_is_in_play_again_where_it_was_moved() -> None:
    retries = 3
    tracks = Tracks()
    leaning = pellet(0.0, -0.075)
    ids, _ = tracks.observe([leaning])
    for _ in range(retries):
        tracks.start(ids[0])
        tracks.pick_failed()
    # still where its picks failed (a millimetre off): given up
    assert tracks.observe([moved(leaning, dx=0.001)])[0] == ids
    assert tracks.readmit(ids, retries) == []
    # stood up 8 mm from there, or stirred 2 cm along: one pick more each time
    for seen in (pellet(0.0, -0.067, state="standing"), pellet(0.02, -0.067, state="standing")):
        assert tracks.observe([seen])[0] == ids
        assert tracks.readmit(ids, retries) == ids
        assert tracks.failed_picks(ids) == {0: retries - 1}
        assert tracks.readmit(ids, retries) == []  # not given up now
        tracks.start(ids[0])
        tracks.pick_failed()
    # READMITS times at most
    assert READMITS == 2
    assert tracks.observe([pellet(0.06, -0.06)])[0] == ids
    assert tracks.readmit(ids, retries) == [] and tracks.failed_picks(ids) == {0: retries}
