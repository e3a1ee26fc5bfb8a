"""Look once, pick several: which picks keep the look, and a kept look skips view and capture."""

from __future__ import annotations

import math
from typing import Any

import py_trees
import pytest
from py_trees.common import Status

from cell.bus.messages import Pellet, PickPlan
from cell.config import CellConfig
from cell.planning import PlanParams, plan_next_pick
from tests.trees.conftest import FakeDriver, make_tree, tick_until, tick_until_done
from tests.trees.test_plan import hurdle_scene, pellet
from trees import board, look
from trees.bus_action import Context
from trees.common import SAFE_Z
from trees.look import KEPT, KeptLook, kept_after, untouched_by
from trees.pick import approach_targets
from trees.tracks import MISSES_TO_LOSE, Tracks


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
