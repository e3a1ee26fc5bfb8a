"""The change-over tries again only with a pellet in the fingers to set down.

The driver and the pedestal look are answered over real Zenoh sessions: the blind grip
closes on nothing (the pellet did not stand where it was let go), and the look of the
pedestal finds it lying there, or finds nothing (it fell off).
"""

from __future__ import annotations

import py_trees
import pytest
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.codec import JSON, encode
from cell.bus.messages import HeldPellet
from cell.config import CellConfig
from cell.stations import Stations
from tests.trees.conftest import Bus, FakeDriver, bb_get, last_error, make_tree, tick_until_done
from trees import board, changeover
from trees.bus_action import Context


class Pedestal:
    """perception/detect of the pedestal: a lying pellet on it, or nothing; the pellet
    seen lying is then gripped (the fake driver's next closes hold)."""

    def __init__(self, bus: Bus, cfg: CellConfig, driver: FakeDriver, lying: bool) -> None:
        self.looks = 0
        pedestal = Stations.from_config(cfg).pedestal
        (x, y), top = pedestal.centre, pedestal.top_z
        seen = [{"state": "sleeping", "pixel": [4.0, 3.0], "yaw": 0.4,
                 "position": [x + 0.003, y - 0.002, top + cfg.pellet.diameter / 2]}]

        def serve(query: zenoh.Query) -> None:
            self.looks += 1
            driver.hold_on_close = lying
            body = {"frame_id": self.looks, "pellets": seen if lying else [], "timing_ms": 1.0}
            query.reply(query.key_expr, encode(body), encoding=JSON)
            query.drop()

        self.q = bus.driver.declare_queryable(keys.key(cfg.cell.id, keys.PERCEPTION_DETECT), serve)


@pytest.fixture
def held() -> None:
    writer = py_trees.blackboard.Client(name="test-changeover")
    board.register(writer, writes=(board.HELD, board.HOLDING))
    board.HELD.write(writer, HeldPellet(upright=False, inclination=0.0, sign=1.0))
    board.HOLDING.write(writer, True)  # the pick's close held it


def releases(driver: FakeDriver) -> int:
    """The set-downs: the opens wide enough for the blind grip that follows."""
    return sum(1 for g in driver.grips if g["command"] == "open"
               and g.get("width") == pytest.approx(changeover.blind_open_width(driver.cfg)))


@pytest.mark.usefixtures("held")
def test_a_pellet_that_fell_off_the_pedestal_is_not_set_down_again(
    bus: Bus, cfg: CellConfig, ctx: Context, driver: FakeDriver
) -> None:
    driver.hold_on_close = False  # the blind grip meets nothing: it did not stand
    look = Pedestal(bus, cfg, driver, lying=False)
    try:
        tree = make_tree(changeover.create(cfg), ctx)
        assert tick_until_done(tree, timeout=30.0) == Status.FAILURE
    finally:
        look.q.undeclare()
    assert releases(driver) == 1 and look.looks == 1  # set down once, looked at once
    assert last_error("code") == "changeover_lost"  # the look's answer is the failure
    assert bb_get(board.HOLDING.path) is False


@pytest.mark.usefixtures("held")
def test_a_pellet_that_lay_down_is_gripped_lying_and_set_down_again(
    bus: Bus, cfg: CellConfig, ctx: Context, driver: FakeDriver
) -> None:
    driver.hold_on_close = False
    look = Pedestal(bus, cfg, driver, lying=True)  # from the look on, the closes hold
    try:
        tree = make_tree(changeover.create(cfg), ctx)
        assert tick_until_done(tree, timeout=30.0) == Status.SUCCESS
    finally:
        look.q.undeclare()
    # the second set-down stood it up: gripped blind, it held
    assert releases(driver) == 2 and look.looks == 1
    assert bb_get(board.HELD.path).upright
    assert bb_get(board.CHANGED_OVER.path) is True
