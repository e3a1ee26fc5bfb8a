"""Gated matching of two point sets (tracking and scoring share it)."""

from __future__ import annotations

from cell.geometry import match_gated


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
