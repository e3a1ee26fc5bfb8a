"""Gated matching of two point sets (tracking and scoring share it), the mean of two axes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.geometry import axis_mean, match_gated


@pytest.mark.parametrize(("a", "b", "mean"), [
    (0.2, 0.4, 0.3),
    (0.05, math.pi - 0.05, 0.0),  # either side of 0 (and of π): the same direction
    (math.pi - 0.1, math.pi - 0.3, math.pi - 0.2),
    (0.1, 0.1 + math.pi, 0.1),  # a pellet is symmetric: yaw and yaw + π are one axis
])
def test_the_mean_of_two_axes_is_taken_modulo_a_half_turn(a: float, b: float,
                                                           mean: float) -> None:
    got = axis_mean(a, b)
    assert 0.0 <= got < math.pi
    assert min(abs(got - mean), math.pi - abs(got - mean)) == pytest.approx(0.0, abs=1e-9)


def test_nearest_pairs_within_the_gate() -> None:
    a = [[0.0, 0.0], [0.10, 0.0], [0.5, 0.5]]
    b = [[0.101, 0.002, 0.02], [0.001, -0.001, 0.01]]  # z is ignored
    assert match_gated(a, b, 0.01) == [(0, 1), (1, 0)]


def test_nothing_beyond_the_gate() -> None:
    assert match_gated([[0.0, 0.0]], [[0.02, 0.0]], 0.015) == []
    assert match_gated([], [[0.0, 0.0]], 0.015) == []
    assert match_gated([[0.0, 0.0]], [], 0.015) == []


def test_a_far_pair_never_takes_a_point_from_a_near_one() -> None:
    # a false detection (a[1]) and a missed pellet (b[1]): an ungated assignment has the
    # smaller sum pairing a[0]-b[1] and a[1]-b[0] (0.06 < 0.08), both beyond the gate,
    # and so loses a[0]-b[0]
    a = [[0.0, 0.0], [0.03, 0.0]]
    b = [[0.01, 0.0], [-0.04, 0.0]]
    assert match_gated(a, b, 0.015) == [(0, 0)]


def test_each_point_in_one_pair_at_most() -> None:
    a = [[0.0, 0.0], [0.004, 0.0]]
    b = [[0.002, 0.0]]
    pairs = match_gated(a, b, 0.015)
    assert len(pairs) == 1 and pairs[0][1] == 0


def test_an_extra_cost_decides_between_pairs_but_never_widens_the_gate() -> None:
    a = [[0.0, 0.0]]
    b = [[0.005, 0.0], [0.012, 0.0]]
    assert match_gated(a, b, 0.015) == [(0, 0)]
    # the nearer point costs 2 cm more: the farther one is taken
    assert match_gated(a, b, 0.015, np.array([[0.02, 0.0]])) == [(0, 1)]
    # alone, a costly pair within the gate is still a pair; beyond it, none
    assert match_gated(a, b[:1], 0.015, np.array([[0.02]])) == [(0, 0)]
    assert match_gated(a, [[0.02, 0.0]], 0.015, np.array([[0.0]])) == []
    # the most pairs first: the extra cost never leaves a point out
    assert sorted(match_gated([[0.0, 0.0], [0.01, 0.0]], b, 0.015,
                              np.array([[0.0, 0.05], [0.0, 0.0]]))) == [(0, 0), (1, 1)]
