"""BusAction's lifecycle through py_trees ticking, against real queryables on loopback."""

from __future__ import annotations

from typing import Any

import py_trees
import pytest
from py_trees.common import Status

from cell.bus import keys
from tests.trees.conftest import (
    Answer,
    Bus,
    FakeDriver,
    bb_get,
    flush,
    last_error,
    make_tree,
    tick_until,
    tick_until_done,
)
from trees import board, motion
from trees.bus_action import Context
from trees.common import down
from trees.motion import Gripper, Moves

TARGETS = [
    down(0.10, 0.00, 0.20, 0.0),
    down(0.10, 0.05, 0.15, 0.0, linear=True, speed=0.5),
    {"joints": [0.0, 0.35, 0.0, -1.6, 0.0, 1.2, 0.0]},
]


def three_moves(name: str = "ThreeMoves") -> Moves:
    """A Moves stage over the three TARGETS."""
    return Moves(name, lambda bb: TARGETS)


def test_moves_chains_its_requests_in_order(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    tree = make_tree(three_moves(), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.moves == TARGETS
    assert bb_get("/robot/last_move_s") == pytest.approx(3 * driver.move_s)
    assert tree.root.feedback_message == "done"
    assert events == []


def test_an_error_reply_fails_the_stage_and_records_it(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    driver.script(
        keys.ROBOT_MOVE, Answer(), Answer(error="unreachable", message="no IK solution here")
    )
    tree = make_tree(three_moves("Reach"), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert driver.moves == TARGETS[:2]  # the second was refused, the third never sent
    assert last_error("code") == "unreachable"
    assert last_error("message") == "no IK solution here"
    assert last_error("stage") == "Reach"
    assert events == [
        {"kind": "error", "stage": "Reach", "code": "unreachable", "message": "no IK solution here"}
    ]


def test_a_request_the_driver_refuses_is_a_failure_with_its_code(
    driver: FakeDriver, ctx: Context
) -> None:
    bad = Moves("Bad", lambda bb: [{"joints": [0.0] * 7, "linear": True}])
    assert tick_until_done(make_tree(bad, ctx)) == Status.FAILURE
    assert last_error("code") == "invalid"
    assert "linear" in last_error("message")


def test_nobody_serving_fails_no_reply_not_timeout(ctx: Context) -> None:
    # no queryable: the query ends without a reply at once, long before its 60 s timeout
    assert tick_until_done(make_tree(three_moves(), ctx)) == Status.FAILURE
    assert last_error("code") == "no_reply"
    assert keys.ROBOT_MOVE in last_error("message")


def test_a_silent_peer_fails_timeout(
    driver: FakeDriver, ctx: Context, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(motion, "MOVE_TIMEOUT_S", 0.3)
    driver.script(keys.ROBOT_MOVE, Answer(silent=True))
    tree = make_tree(three_moves(), ctx)
    tree.tick()
    assert tree.root.status == Status.RUNNING  # sent; silence is not a failure yet
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "timeout"
    assert keys.ROBOT_MOVE in last_error("message")
    assert driver.moves == TARGETS[:1]


def test_update_never_blocks_while_a_reply_is_pending(driver: FakeDriver, ctx: Context) -> None:
    driver.script(keys.ROBOT_MOVE, Answer(silent=True))  # held until released
    tree = make_tree(Moves("Slow", lambda bb: TARGETS[:1]), ctx)
    tick_until(tree, lambda: len(driver.moves) == 1)
    for _ in range(20):  # a blocking update would not return RUNNING with the reply held
        tree.tick()
        assert tree.root.status == Status.RUNNING
    assert keys.ROBOT_MOVE in tree.root.feedback_message
    assert driver.release() == 1
    assert tick_until_done(tree) == Status.SUCCESS
    assert tree.root.feedback_message == "done"


def test_terminate_invalid_drops_the_request_in_flight(
    bus: Bus, driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    # the first reply comes after the stop and would fail the stage if it were read
    driver.script(keys.ROBOT_MOVE, Answer(silent=True, error="late_reply"), Answer(duration=0.5))
    tree = make_tree(Moves("Interrupted", lambda bb: TARGETS[:1]), ctx)
    tick_until(tree, lambda: len(driver.moves) == 1)
    assert tree.root.status == Status.RUNNING
    tree.root.stop(Status.INVALID)  # what a higher-priority branch or a halt does
    assert driver.release() == 1
    flush(bus.control, ctx.cfg)  # the late reply has reached the controller's session
    assert tick_until_done(tree) == Status.SUCCESS
    assert len(driver.moves) == 2
    assert bb_get("/robot/last_move_s") == pytest.approx(0.5)
    assert last_error("code") is None
    assert events == []


def test_an_empty_target_list_succeeds_without_a_request(driver: FakeDriver, ctx: Context) -> None:
    tree = make_tree(Moves("Nothing", lambda bb: []), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.moves == []
    assert tree.root.feedback_message == "nothing to do"


def test_a_target_function_that_cannot_compute_fails_no_target(
    driver: FakeDriver, ctx: Context
) -> None:
    def unreachable(bb: Any) -> list[dict[str, Any]]:
        raise ValueError("no pose reaches that pellet")

    stage = Moves("NeedsPlan", unreachable)
    assert tick_until_done(make_tree(stage, ctx)) == Status.FAILURE
    assert last_error("code") == "no_target"
    assert driver.moves == []


def test_a_bug_in_a_target_function_is_not_hidden(driver: FakeDriver, ctx: Context) -> None:
    # a plan that was never written is a bug in the tree, not a retryable failure
    stage = Moves("NeedsPlan", lambda bb: [board.PICK.read(bb)], reads=(board.PICK,))
    with pytest.raises(KeyError):
        tick_until_done(make_tree(stage, ctx))
    assert driver.moves == []


def test_setup_without_a_context_fails_loudly() -> None:
    tree = py_trees.trees.BehaviourTree(three_moves())
    with pytest.raises(KeyError, match="context"):
        tree.setup(timeout=1.0)


def test_gripper_close_on_nothing_is_grasp_failed(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    driver.hold_on_close = False
    tree = make_tree(Gripper("Close", "close", force=30.0, expect_holding=True), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert driver.grips == [{"command": "close", "force": 30.0}]
    assert bb_get("/robot/holding") is False
    assert last_error("code") == "grasp_failed"
    assert events[-1]["kind"] == "error" and events[-1]["code"] == "grasp_failed"


def test_gripper_close_on_a_pellet_succeeds_and_records_holding(
    driver: FakeDriver, ctx: Context
) -> None:
    tree = make_tree(Gripper("Close", "close", expect_holding=True), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.grips == [{"command": "close"}]
    assert bb_get("/robot/holding") is True


def test_a_release_that_still_holds_is_still_holding(driver: FakeDriver, ctx: Context) -> None:
    # expect_holding=False on a command that leaves the pellet in the fingers
    tree = make_tree(Gripper("Release", "close", expect_holding=False), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "still_holding"
