"""Sections around a pellet: footprint, numbering, rotation with the pellet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.bus.messages import Grasp
from cell.config import CellConfig
from cell.geometry import tool_down
from cell.planning import PlanParams, gripper_footprint, section_frame
from cell.planning.sections import ALL_SECTIONS, candidate_axis_yaws
from cell.planning.shapes import Rect
from drivers.transforms import quat_to_matrix
from tests.planning.scene import CU, CV, PARAMS, at, slant, sleeping, standing

YAWS = [0.0, math.radians(37), math.radians(120)]


def test_footprint_is_the_open_gripper() -> None:
    fp = gripper_footprint(PARAMS)
    assert fp.along == pytest.approx(0.016)
    assert fp.open_span == pytest.approx(0.036)
    assert fp.across == pytest.approx(0.058)


def test_params_from_config_match_defaults() -> None:
    assert PlanParams.from_config(CellConfig()) == PARAMS


@pytest.mark.parametrize("yaw", YAWS)
def test_sections_are_numbered_as_fig15_and_rotate_with_the_pellet(yaw: float) -> None:
    p = (0.01, -0.015)
    frame = section_frame(sleeping(*p, yaw), PARAMS)
    expected = {0: (0, 0), 1: (CU, 0), 3: (-CU, 0), 2: (0, CV), 4: (0, -CV),
                5: (-CU, CV), 6: (-CU, -CV), 7: (CU, CV), 8: (CU, -CV)}
    for section, (u, v) in expected.items():
        assert frame.centre_of(section) == pytest.approx(at(p, yaw, u, v), abs=1e-12)
    for section in ALL_SECTIONS:
        rect = frame.rect(section)
        assert rect.angle == pytest.approx(yaw)
        assert (2 * rect.hx, 2 * rect.hy) == pytest.approx((0.016, 0.058))


def test_ends_sit_past_the_projected_length_of_a_slant_pellet() -> None:
    incl = math.radians(70)  # steep: the shadow (32.5 mm) is shorter than the pellet
    frame = section_frame(slant(0, 0, 0, incl), PARAMS)
    half = (PARAMS.length * math.cos(incl) + PARAMS.diameter * math.sin(incl)) / 2
    assert frame.offset(1)[0] == pytest.approx(half + PARAMS.end_gap + 0.008)
    assert frame.offset(1)[0] < CU


def test_grasp_fingers_lie_inside_sections_2_and_4() -> None:
    frame = section_frame(sleeping(0, 0, 0.3), PARAMS)
    left, right = frame.fingers_at(0, 0)
    for finger, section in ((left, 2), (right, 4)):
        s = frame.rect(section)
        for x, y in finger.corners():
            u, v = s.to_local(x, y)
            assert abs(u) <= s.hx + 1e-12 and abs(v) <= s.hy + 1e-12


def test_standing_needs_a_candidate_axis() -> None:
    with pytest.raises(ValueError, match="axis_yaw"):
        section_frame(standing(0, 0), PARAMS)
    frame = section_frame(standing(0, 0), PARAMS, axis_yaw=0.5)
    assert frame.offset(1)[0] == pytest.approx(PARAMS.diameter / 2 + 0.004 + 0.008)
    yaws = candidate_axis_yaws(PARAMS)
    assert len(yaws) == 12 and yaws[1] == pytest.approx(math.radians(15))


@pytest.mark.parametrize("yaw", YAWS)
def test_tool_quat_points_down_and_closes_across_the_axis(yaw: float) -> None:
    q = Grasp.down(0, 0, 0, yaw).quat
    assert list(q) == pytest.approx(tool_down(0, 0, 0, yaw)[3:])
    R = quat_to_matrix(np.array(q))
    assert R[:, 2] == pytest.approx([0, 0, -1], abs=1e-12)
    assert R[:, 0] == pytest.approx([math.cos(yaw), math.sin(yaw), 0], abs=1e-12)
    closing = section_frame(sleeping(0, 0, yaw), PARAMS).closing_yaw
    assert abs(float(R[:, 1] @ [math.cos(closing), math.sin(closing), 0])) == pytest.approx(1)


def test_swept_box_is_exact_along_its_axes() -> None:
    r = Rect(0, 0, math.pi / 2, 0.01, 0.002)
    s = r.swept(0, 0.03)
    assert (s.cx, s.cy, s.hx, s.hy) == pytest.approx((0, 0.015, 0.025, 0.002))
