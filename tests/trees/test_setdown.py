"""Where and how low a held pellet is set back down in the pick area."""

from __future__ import annotations

import math

import pytest

from cell.bus.messages import HeldPellet, Pellet
from cell.config import CellConfig
from trees import board
from trees.common import STANDING_GRIP_DOWN
from trees.setdown import GAP, free_spot, set_down_height
from trees.tracks import Tracks


def test_an_empty_tray_takes_it_at_the_centre() -> None:
    assert free_spot([], 0.1) == pytest.approx((0.0, 0.0))


def test_the_spot_is_the_farthest_from_every_pellet() -> None:
    # pellets along the left and the middle: the free spots are on the right edge,
    # halfway between the middle row's pellets (0.04 from the centre line)
    seen = [(-0.08, y) for y in (-0.08, 0.0, 0.08)] + [(0.0, 0.0), (0.0, 0.08), (0.0, -0.08)]
    x, y = free_spot(seen, 0.1)
    assert x == pytest.approx(0.1) and abs(y) == pytest.approx(0.04)
    clearance = min(math.dist((x, y), p) for p in seen)
    # no point of a finer grid is farther from all of them
    finer = [(i / 1000, j / 1000) for i in range(-100, 101) for j in range(-100, 101)]
    assert clearance >= max(min(math.dist(q, p) for p in seen) for q in finer) - 1e-9
    assert free_spot(seen, 0.1) == (x, y)  # the same answer for the same look


def test_it_stays_inside_the_square() -> None:
    x, y = free_spot([(0.0, 0.0)], 0.05)
    assert max(abs(x), abs(y)) <= 0.05 + 1e-12


class Board:
    def __init__(self, values: dict[str, object]) -> None:
        self.values = values

    def get(self, key: str) -> object:
        return self.values[key]


def test_held_lying_it_goes_lower_than_upright_or_unknown() -> None:
    cfg = CellConfig()
    lying = Board({board.HELD.path: HeldPellet(upright=False)})
    upright = Board({board.HELD.path: HeldPellet(upright=True, inclination=math.pi / 2)})
    unknown = Board({})
    assert set_down_height(cfg, lying) == pytest.approx(cfg.pellet.diameter / 2 + GAP)  # type: ignore[arg-type]
    up = cfg.pellet.length - STANDING_GRIP_DOWN + GAP
    assert set_down_height(cfg, upright) == pytest.approx(up)  # type: ignore[arg-type]
    assert set_down_height(cfg, unknown) == pytest.approx(up)  # type: ignore[arg-type]


def test_the_pellet_set_down_keeps_its_track() -> None:
    tracks = Tracks()
    seen = [Pellet(state="sleeping", pixel=[0, 0], position=[0.05, 0.0, 0.01], yaw=0.0)]
    ids, _ = tracks.observe(seen)
    tracks.start(ids[0])
    tracks.lifted()
    tracks.set_down((-0.09, 0.09))
    assert tracks.current is None and not tracks.held
    again = [Pellet(state="standing", pixel=[0, 0], position=[-0.09, 0.09, 0.02], yaw=None)]
    assert tracks.observe(again)[0] == ids
