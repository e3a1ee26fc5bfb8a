"""The pick's close: one pellet in the fingers goes on, two are let go where they lie."""

from __future__ import annotations

from typing import Any

import py_trees
import pytest
from py_trees.common import Status

from cell.bus.messages import PickPlan
from cell.config import CellConfig, ConfigError, load_config
from cell.planning import plan_next_pick
from cell.planning.model import PlanParams
from tests.trees.conftest import FakeDriver, bb_get, last_error, make_tree, tick_until_done
from tests.trees.test_plan import pellet
from trees import board, pick
from trees.bus_action import Context
from trees.common import grasp_width, one_pellet_length, one_pellet_width
from trees.motion import Gripper


def _plan(state: str = "sleeping") -> PickPlan:
    incl = 0.7 if state == "slant" else 0.0
    plan, _ = plan_next_pick([pellet(0.05, 0.02, state, yaw=0.3, inclination=incl)])
    assert plan is not None
    writer = py_trees.blackboard.Client(name="test-pick")
    board.register(writer, writes=(board.PICK,))
    board.PICK.write(writer, plan)
    return plan


def test_one_pellet_width_covers_the_size_tolerance(cfg: CellConfig) -> None:
    widest = cfg.pellet.diameter * (1 + cfg.sim.size_spread)
    assert widest < one_pellet_width(cfg) < cfg.pellet.diameter * 1.07


def test_a_close_wider_than_one_pellet_is_crowded_grasp(
    driver: FakeDriver, ctx: Context, cfg: CellConfig, events: list[dict[str, Any]]
) -> None:
    driver.held_width = 0.022  # measured: a slant pellet leaning on the sleeping target
    tree = make_tree(Gripper("Close", "close", expect_holding=True,
                             max_width=one_pellet_width(cfg)), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "crowded_grasp"
    assert "22.0 mm" in last_error("message")
    assert events[-1]["kind"] == "error" and events[-1]["code"] == "crowded_grasp"


@pytest.mark.parametrize("width", [0.0196, 0.0204])
def test_a_close_on_one_pellet_within_its_tolerance_holds(
    driver: FakeDriver, ctx: Context, cfg: CellConfig, width: float
) -> None:
    driver.held_width = width
    tree = make_tree(Gripper("Close", "close", expect_holding=True,
                             max_width=one_pellet_width(cfg)), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert bb_get("/robot/holding") is True


def test_a_crowded_close_lets_go_there_backs_off_and_fails_the_pick(
    driver: FakeDriver, ctx: Context, cfg: CellConfig
) -> None:
    plan = _plan()
    driver.held_width = 0.0352  # measured: two slant pellets caught instead of one
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "crowded_grasp"
    # closed twice, then opened right there (no move between), then straight up
    assert [g["command"] for g in driver.grips][-4:] == ["close", "open", "close", "open"]
    assert driver.grips[-1]["width"] == pytest.approx(grasp_width(cfg))
    assert driver.moves[-1]["pose"] == pick.lift_targets(plan)[0]["pose"]
    assert bb_get("/robot/holding") is False


def test_a_close_wider_than_one_pellet_once_closes_again_and_picks(
    driver: FakeDriver, ctx: Context, cfg: CellConfig, events: list[dict[str, Any]]
) -> None:
    _plan()
    # measured: a lone pellet met 8 deg off its axis, then square once it has turned
    driver.close_widths = [0.02156, 0.01993]
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert [g["command"] for g in driver.grips] == ["open", "close", "open", "close", "close"]
    assert driver.grips[2]["width"] == pytest.approx(grasp_width(cfg))  # no wider than before
    assert bb_get("/robot/holding") is True
    assert not [e for e in events if e["kind"] == "error"]  # nothing failed


def test_a_close_on_nothing_fails_without_letting_go(
    driver: FakeDriver, ctx: Context, cfg: CellConfig
) -> None:
    _plan()
    driver.hold_on_close = False
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "grasp_failed"
    assert driver.grips[-1]["command"] == "close"


def test_a_size_spread_over_the_tolerance_is_refused_naming_the_field() -> None:
    with pytest.raises(ConfigError, match="sim.size_spread"):
        load_config(sets=["sim.size_spread=0.08"])
    assert load_config(sets=["sim.size_spread=0.08", "pellet.tolerance=0.1"])


def test_a_slant_pick_allows_a_slant_pellets_own_width(
    driver: FakeDriver, ctx: Context, cfg: CellConfig
) -> None:
    _plan("slant")
    driver.held_width = 0.0215  # measured: a lone slant pellet met at a slant
    assert driver.held_width > one_pellet_width(cfg)
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert [g["command"] for g in driver.grips] == ["open", "close", "close"]


def test_two_pellets_in_a_slant_pick_are_let_go(
    driver: FakeDriver, ctx: Context, cfg: CellConfig
) -> None:
    _plan("slant")
    driver.held_width = 0.0267  # measured: a standing pellet and the slant leaning on it
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "crowded_grasp"
    assert [g["command"] for g in driver.grips][-2:] == ["close", "open"]


def _end_grip_plan() -> PickPlan:
    """A sleeping pellet along the rim: the planner grips it by its end faces."""
    half = CellConfig().layout.pick_area_size / 2
    plan, _ = plan_next_pick([pellet(-0.03, half - 0.013)])
    assert plan is not None and plan.end_grip
    writer = py_trees.blackboard.Client(name="test-pick")
    board.register(writer, writes=(board.PICK,))
    board.PICK.write(writer, plan)
    return plan


def test_an_end_grip_opens_over_the_length_and_holds_one_pellet_there(
    driver: FakeDriver, ctx: Context, cfg: CellConfig
) -> None:
    _end_grip_plan()
    driver.held_width = cfg.pellet.length * 1.02  # the longest of a +-2 % spread
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert [g["command"] for g in driver.grips] == ["open", "close", "close"]
    span = PlanParams.from_config(cfg).end_span
    assert driver.grips[0]["width"] == pytest.approx(span) and span > cfg.pellet.length + 0.01
    assert one_pellet_length(cfg) < span


def test_an_end_grip_closed_on_two_lets_go_over_the_length(
    driver: FakeDriver, ctx: Context, cfg: CellConfig
) -> None:
    _end_grip_plan()
    driver.held_width = cfg.pellet.length + cfg.pellet.diameter  # one caught at an end
    tree = make_tree(pick.create(cfg), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "crowded_grasp"
    assert driver.grips[-1]["command"] == "open"
    assert driver.grips[-1]["width"] == pytest.approx(PlanParams.from_config(cfg).end_span)
