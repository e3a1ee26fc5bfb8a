"""The controller's bus side: what it receives is validated; a bad sample never kills it."""

from __future__ import annotations

import json

from cell.bus import keys
from cell.bus.codec import JSON
from cell.config import CellConfig
from tests.trees.conftest import HOME, Bus, wait_for
from trees.control import Controller

GOOD = {"stamp": 12.5, "q": HOME, "qd": [0.0] * 7, "tcp": [0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0],
        "gripper": {"width": 0.02, "holding": False}, "mode": "idle"}
BAD = [b'{"stamp": "garbage"}', b"[1, 2, 3]", b"not json", json.dumps({**GOOD, "q": ["1"] * 7}),
       json.dumps({**GOOD, "mode": "estop", "stamp": float("nan")}).encode(),
       json.dumps({**GOOD, "mode": "estop", "tcp": [0.0] * 6})]


def test_malformed_robot_states_are_dropped_and_counted(bus: Bus, cfg: CellConfig) -> None:
    controller = Controller(cfg, bus.control)
    try:
        put = lambda body: bus.driver.put(  # noqa: E731
            keys.key(cfg.cell.id, keys.ROBOT_STATE), body, encoding=JSON)
        # again and again until the controller's subscription has reached the other peer
        wait_for(lambda: put(json.dumps(GOOD)) or controller._state is not None)
        for body in BAD:
            put(body)
        wait_for(lambda: controller.bad_states == len(BAD))
        # the last good state stands; none of the bad ones (two said "estop") halts the tree
        assert controller._state is not None and controller._state["stamp"] == 12.5
        assert controller._estop is False
        put(json.dumps({**GOOD, "stamp": 13.0, "mode": "estop"}))
        wait_for(lambda: controller._estop)
    finally:
        controller.close()
