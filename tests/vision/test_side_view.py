"""The second view's check on clustered detections: the controller's test, and what it sorts.

`side_view_agreement` is the test `trees.tracks` applies to a pellet seen from the pick view
and from the side view; the perception bench's dense section runs it on real renders.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from cell.bench.perception import run_perception_bench, side_view_agreement
from cell.config import CellConfig
from cell.vision.pose import Detection
from trees.tracks import CONFIRM_AXIS_DEG, CONFIRM_GATE_M


def _det(x: float, y: float, state: str = "sleeping", yaw: float | None = 0.5) -> Detection:
    incl = {"sleeping": 0.0, "slant": 0.6, "standing": math.pi / 2}[state]
    return Detection(state, (0.0, 0.0), (x, y, 0.01), None if state == "standing" else yaw,
                     incl, True, "heuristic", 0.9)


def test_two_views_agree_on_the_same_pellet_seen_alike() -> None:
    main = [_det(0.0, 0.0), _det(0.05, 0.0, "standing"), _det(0.1, 0.0, "slant", 3.1)]
    side = [_det(0.101, 0.001, "slant", 0.02), _det(0.001, 0.0, yaw=0.52),
            _det(0.05, 0.002, "standing")]
    assert side_view_agreement(main, side) == [True, True, True]


@pytest.mark.parametrize("other", [
    _det(0.0, 0.0, "slant"),  # another state
    _det(CONFIRM_GATE_M + 0.001, 0.0),  # another place
    _det(0.0, 0.0, yaw=0.5 + math.radians(CONFIRM_AXIS_DEG + 1)),  # another axis
])
def test_a_pellet_seen_otherwise_from_the_side_is_not_agreed_on(other: Detection) -> None:
    assert side_view_agreement([_det(0.0, 0.0)], [other]) == [False]


def test_a_pellet_the_side_view_does_not_see_is_not_agreed_on() -> None:
    assert side_view_agreement([_det(0.0, 0.0)], []) == [False]
    assert side_view_agreement([_det(0.0, 0.0)], [_det(0.06, 0.0)]) == [False]
    assert side_view_agreement([], [_det(0.0, 0.0)]) == []


@pytest.fixture(scope="module")
def dense(cfg: CellConfig) -> dict[str, Any]:
    """The perception bench's dense section on two 40-pellet scenes."""
    result = run_perception_bench(cfg, scenes=1, seed=0, dense_scenes=2, holes=False)
    assert result["dense"] is not None
    return result["dense"]


def test_the_side_view_doubts_the_wrong_clustered_detections_more_than_the_right(
    dense: dict[str, Any],
) -> None:
    sv = dense["side_view"]
    n, share = sv["detections"], sv["doubted_share"]
    # the clustered detections that are no pellet are those of the pose figures
    assert n["false"] == dense["pose"][sv["config"]]["false_in_cluster"]
    assert n["right"] > 20 and n["wrong"] >= 1
    assert share["wrong"] > 2 * share["right"]
    assert sv["state_accuracy"]["confirmed"] >= sv["state_accuracy"]["all"]


def test_the_second_side_view_sorts_what_the_two_views_disagree_on(
    dense: dict[str, Any],
) -> None:
    sv = dense["side_view"]
    ss = sv["second_side"]
    doubted = sum(sv["doubted"].values())
    # every doubted detection is taken on once, as one side look and as two do
    assert sum(ss["side"].values()) == doubted
    assert sum(sum(ss[how].values()) for how in ("confirms", "doubts", "unseen")) == doubted
    # the second side view sees them: it confirms some and judges each detection it went on
    assert sum(ss["confirms"].values()) >= 1
    assert set(ss["confirms"]) | set(ss["doubts"]) <= {"right", "wrong", "false"}
    assert set(ss["unseen"]) <= {"unseen"}
    # (whether it picks the right ones more often than one side look takes more frames
    # than a test renders: BENCHMARKS.md, the perception bench's dense section)
