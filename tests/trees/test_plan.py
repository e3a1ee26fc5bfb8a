"""Plan → motion: the planner's decision reaches the moves unchanged; tracks, retries, nudges."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import py_trees
import pytest
from py_trees.common import Status
from scipy.spatial.transform import Rotation

from cell.bus.messages import HeldPellet, Pellet, PickPlan
from cell.config import CellConfig
from cell.planning import PlanParams, plan_next_pick
from cell.stations import Stations
from tests.trees.conftest import Answer, FakeDriver, make_tree, tick_until_done
from trees import board, plan
from trees.bus_action import Context
from trees.changeover import LAY_DOWN_ABOVE, place_orientation, place_point
from trees.common import APPROACH_DZ, SAFE_Z
from trees.pick import (
    MIN_APPROACH_Z,
    SWEEP_OVERSHOOT,
    approach_targets,
    lift_targets,
    push_targets,
)
from trees.plan import MAX_NUDGES, nudge_plan

DIAM = 0.020


def pellet(x: float, y: float, state: str = "sleeping", yaw: float | None = 0.0,
           inclination: float = 0.0) -> Pellet:
    """A detection as perception/detect gives it (world frame)."""
    z = DIAM / 2 if state != "standing" else 0.02
    return Pellet(state=state, pixel=[0.0, 0.0], position=[x, y, z],  # type: ignore[arg-type]
                  yaw=None if state == "standing" else yaw, inclination=inclination,
                  score=0.9)


def hurdle_scene() -> list[Pellet]:
    """Two sleeping pellets side by side: whichever goes first pushes the other (case 2b)."""
    return [pellet(0.04, -0.055), pellet(0.04, -0.035)]


def run_plan(cfg: CellConfig, ctx: Context, look: list[Pellet]) -> PickPlan | None:
    """The Plan subtree over one look, as the cycle runs it; the plan it wrote, if any."""
    writer = py_trees.blackboard.Client(name="test-look")
    board.register(writer, writes=(board.DETECTIONS, board.PICK))
    board.DETECTIONS.write(writer, look)
    tree = make_tree(plan.create(cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    return board.PICK.get(writer, None)


@pytest.mark.parametrize("push_height", [0.012, 0.02])
def test_the_sweep_runs_at_the_planned_push_height_with_the_planned_grasp(
    push_height: float
) -> None:
    cfg = CellConfig.model_validate({"planning": {"push_height": push_height}})
    pick, _ = plan_next_pick(hurdle_scene(), PlanParams.from_config(cfg))
    assert pick is not None and pick.path and pick.push_z == push_height
    moves = push_targets(pick)
    # every sweep move at push height, then the grasp itself; one orientation throughout
    assert [m["pose"][2] for m in moves[:-1]] == [push_height] * (len(moves) - 1)
    # the last leg goes on SWEEP_OVERSHOOT past the grasp and comes back over it
    *path, past, back = [m["pose"][:2] for m in moves[:-1]]
    assert [*path, back] == [[w.x, w.y] for w in pick.waypoints]
    (x0, y0), (x1, y1) = path[-1], back
    leg = math.hypot(x1 - x0, y1 - y0)
    assert past == pytest.approx([x1 + (x1 - x0) / leg * SWEEP_OVERSHOOT,
                                  y1 + (y1 - y0) / leg * SWEEP_OVERSHOOT])
    assert moves[-1]["pose"] == pick.grasp.pose()
    assert all(m["pose"][3:] == pick.grasp.quat for m in moves)
    assert all(m["linear"] for m in moves)
    # it pushes hurdles: the sweep goes at the descent speed; the way down to it and the
    # last step to the grasp push nothing: full speed; with no hurdles, all at full speed
    assert pick.hurdles and all(m["speed"] == 0.5 for m in moves[1:-1])
    assert "speed" not in moves[0] and "speed" not in moves[-1]
    # with none to push, the same path at the grasp's height, no overshoot, no last step down
    free_plan = pick.model_copy(update={"hurdles": []})
    free = push_targets(free_plan)
    assert [m["pose"][:2] for m in free] == [*path, back]
    assert all(m["pose"][2] == pick.grasp.z for m in free) and free[-1]["pose"] == moves[-1]["pose"]
    assert all("speed" not in m for m in free)
    assert approach_targets(free_plan)[0]["pose"][2] == max(pick.grasp.z + APPROACH_DZ,
                                                            MIN_APPROACH_Z)
    (approach,) = approach_targets(pick)
    assert approach["pose"][:3] == [pick.path[0].x, pick.path[0].y,
                                    max(push_height + APPROACH_DZ, MIN_APPROACH_Z)]
    (lift,) = lift_targets(pick)
    assert lift["pose"] == pick.grasp.pose(z=SAFE_Z)


def test_a_straight_pick_descends_at_the_grasp_at_full_speed() -> None:
    pick, _ = plan_next_pick([pellet(0.05, 0.05, "standing")])
    assert pick is not None and not pick.path
    assert push_targets(pick) == [{"pose": pick.grasp.pose(), "linear": True}]
    assert approach_targets(pick)[0]["pose"][:2] == [pick.grasp.x, pick.grasp.y]


def test_plan_takes_a_pick_and_its_event_counts_the_hurdles(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]]
) -> None:
    pick = run_plan(cfg, ctx, hurdle_scene())
    assert pick is not None and pick.target is not None and pick.hurdles
    assert pick.track == pick.index and pick.target == hurdle_scene()[pick.index]
    started = [e for e in events if e["kind"] == "pick.started"]
    assert len(started) == 1 and started[0]["pushes"] == len(pick.hurdles) > 0
    assert started[0]["hurdles"] == pick.hurdles
    assert PickPlan.model_validate(started[0]["plan"]).grasp == pick.grasp
    perceived = [e for e in events if e["kind"] == "perceived"]
    assert perceived[0]["tracks"] == [0, 1]
    assert perceived[0]["view"] == "pick_area"  # the view it was captured from


def test_tracks_follow_pellets_and_a_failed_pick_turns_the_wrist(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]]
) -> None:
    first = run_plan(cfg, ctx, [pellet(0.05, 0.0, "standing"), pellet(-0.05, 0.04)])
    assert first is not None
    reader = py_trees.blackboard.Client(name="test-tracks")
    board.register(reader, reads=(board.TRACKS,))
    tracks = board.TRACKS.read(reader)
    tracks.pick_failed()  # what UntilClear does when the cycle fails before the lift
    # the same two pellets, moved a few mm and seen in the other order
    again = run_plan(cfg, ctx, [pellet(-0.048, 0.041), pellet(0.052, 0.0, "standing")])
    assert again is not None
    # the failed pellet goes after the other; picked again later, its wrist turns half a turn
    assert again.track != first.track
    assert [e["tracks"] for e in events if e["kind"] == "perceived"][-1] == [1, 0]
    assert tracks.get(first.track).failed_picks == 1  # type: ignore[union-attr]


def test_the_wrist_turns_half_a_turn_after_one_failed_pick(
    cfg: CellConfig, ctx: Context
) -> None:
    only = [pellet(0.02, 0.01, yaw=0.3)]
    first = run_plan(cfg, ctx, only)
    reader = py_trees.blackboard.Client(name="test-tracks")
    board.register(reader, reads=(board.TRACKS,))
    board.TRACKS.read(reader).pick_failed()
    second = run_plan(cfg, ctx, only)
    assert first is not None and second is not None
    assert abs(abs(second.grasp.yaw - first.grasp.yaw) - math.pi) < 1e-9
    assert second.grasp == first.grasp.turned_half()


def test_given_up_pellets_are_nudged_then_reported_stuck(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]]
) -> None:
    only = [pellet(0.06, 0.03, yaw=0.3)]
    run_plan(cfg, ctx, only)
    reader = py_trees.blackboard.Client(name="test-tracks")
    board.register(reader, reads=(board.TRACKS, board.STUCK))
    tracks = board.TRACKS.read(reader)
    for _ in range(cfg.tree.retries):
        tracks.pick_failed()
    for attempt in range(1, MAX_NUDGES + 1):
        nudge = run_plan(cfg, ctx, only)
        assert nudge is not None and nudge.is_nudge and nudge.push_only
        assert events[-1]["kind"] == "nudge" and events[-1]["attempt"] == attempt
    run_plan(cfg, ctx, only)
    assert board.STUCK.read(reader)
    assert events[-1]["kind"] == "stuck" and events[-1]["given_up"] == [0]


def test_a_given_up_pellet_the_nudge_moved_is_picked_again(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]]
) -> None:
    # three failed picks where it leaned; nudged, it is seen standing at the tray centre
    run_plan(cfg, ctx, [pellet(-0.005, -0.075, yaw=2.4)])
    reader = py_trees.blackboard.Client(name="test-tracks")
    board.register(reader, reads=(board.TRACKS,))
    tracks = board.TRACKS.read(reader)
    for _ in range(cfg.tree.retries):
        tracks.pick_failed()
    nudge = run_plan(cfg, ctx, [pellet(-0.005, -0.074, yaw=2.4)])
    assert nudge is not None and nudge.is_nudge
    again = run_plan(cfg, ctx, [pellet(-0.004, 0.001, "standing")])
    assert again is not None and not again.is_nudge and again.track == 0
    assert [e["track"] for e in events if e["kind"] == "readmitted"] == [0]
    assert events[-1]["kind"] == "pick.started"


@pytest.mark.parametrize("left", [2, 7])
def test_every_pellet_left_is_nudged_once_before_the_clutter_is_stuck(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]], left: int
) -> None:
    # pellets far apart, every one given up: at least MAX_NUDGES nudges in a row, and
    # one for each pellet where more are left, before they are reported stuck
    look = [pellet(0.1 * math.cos(k * 0.9), 0.1 * math.sin(k * 0.9), yaw=0.3)
            for k in range(left)]
    run_plan(cfg, ctx, look)
    reader = py_trees.blackboard.Client(name="test-tracks")
    board.register(reader, reads=(board.TRACKS, board.STUCK))
    tracks = board.TRACKS.read(reader)
    for t in tracks.tracks:
        t.failed_picks = cfg.tree.retries
    for attempt in range(1, max(MAX_NUDGES, left) + 1):
        nudge = run_plan(cfg, ctx, look)
        assert nudge is not None and nudge.is_nudge
        assert events[-1]["kind"] == "nudge" and events[-1]["attempt"] == attempt
    run_plan(cfg, ctx, look)
    assert board.STUCK.read(reader) and events[-1]["kind"] == "stuck"
    assert events[-1]["nudges"] == max(MAX_NUDGES, left)


def test_an_empty_pick_area_is_clear(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]]
) -> None:
    run_plan(cfg, ctx, [pellet(0.5, 0.5)])  # outside the tray: a station, not the pick area
    assert [e["kind"] for e in events] == ["perceived", "clear"]


def test_a_blocked_clutter_is_nudged_apart_where_a_push_frees_pellets(
    cfg: CellConfig, ctx: Context, events: list[dict[str, Any]]
) -> None:
    # sleeping pellets 50 x 34 mm apart over the tray, the middle one missing: every one is
    # blocked (case 5 or the rim), and the gap is the one place the pusher fits
    look = [pellet((i - 2) * 0.05, (j - 3) * 0.034) for i in range(5) for j in range(7)]
    del look[17]
    nudge = run_plan(cfg, ctx, look)
    assert nudge is not None and nudge.is_nudge and nudge.push_only
    event = events[-1]
    assert event["kind"] == "nudge" and event["method"] == "apart" and event["frees"]
    assert event["path"] == [[nudge.path[0].x, nudge.path[0].y]]
    assert event["end"] == [nudge.grasp.x, nudge.grasp.y]
    assert f"nudge pellet {event['pellet']} " in event["reason"] == nudge.reason
    # the sweep comes down in the gap and runs at push height
    start = np.array([nudge.path[0].x, nudge.path[0].y])
    assert float(np.linalg.norm(start)) < 0.03
    assert nudge.push_z == cfg.planning.push_height


def test_each_nudge_pushes_one_pellet_towards_the_centre() -> None:
    cfg = CellConfig()
    dets = [pellet(0.08, 0.05), pellet(-0.10, 0.06), pellet(0.0, -0.11)]
    by_distance = sorted((np.array(d.position[:2]) for d in dets),
                         key=lambda q: -float(np.linalg.norm(q)))
    for attempt in range(1, MAX_NUDGES + 1):
        nudge = nudge_plan(cfg, dets, attempt)
        target = by_distance[(attempt - 1) % len(dets)]
        start = np.array([nudge.path[0].x, nudge.path[0].y])
        end = np.array([nudge.grasp.x, nudge.grasp.y])
        u = (end - start) / np.linalg.norm(end - start)
        # the sweep runs through its pellet, and (clipped to the tray at most a little
        # askew) towards the centre
        d = target - start
        off_line = abs(float(u[0] * d[1] - u[1] * d[0]))
        assert off_line < 0.006
        assert float(u @ target) / float(np.linalg.norm(target)) < -0.95
        half = cfg.layout.pick_area_size / 2
        assert np.all(np.abs(start) < half) and np.all(np.abs(end) < half)
        assert nudge.push_only and nudge.is_nudge and nudge.push_z == cfg.planning.push_height


def _push_only_plan(case: str) -> PickPlan:
    pick, _ = plan_next_pick(hurdle_scene())
    assert pick is not None
    return pick.model_copy(update={"case": case, "push_only": True})


def test_a_nudge_sweeps_with_nearly_closed_fingers_a_push_with_open_ones(
    driver: FakeDriver, ctx: Context
) -> None:
    from trees.common import grasp_width
    from trees.pick import NUDGE_GAP, create_push_only

    writer = py_trees.blackboard.Client(name="test-plan")
    board.register(writer, writes=(board.PICK,))
    for case, width in (("nudge", NUDGE_GAP), ("2b", grasp_width(ctx.cfg))):
        board.PICK.write(writer, _push_only_plan(case))
        driver.grips.clear()
        driver.moves.clear()
        tree = make_tree(create_push_only(ctx.cfg), ctx)
        assert tick_until_done(tree) == Status.SUCCESS
        assert driver.grips == [{"command": "open", "width": width}]
        assert len(driver.moves) >= 3  # approach, the sweep, back up
        assert {m["pose"][2] for m in driver.moves[1:-1]} <= {board.PICK.read(writer).push_z,
                                                             board.PICK.read(writer).grasp.z}


@pytest.mark.parametrize("contact_z", [None, 0.0278])
def test_a_nudge_comes_down_guarded_and_sweeps_from_the_pellet_it_meets(
    driver: FakeDriver, ctx: Context, contact_z: float | None
) -> None:
    """The stir's pusher pressed pellets standing or lying against the rim into the table
    (dense seeds 0 and 1): it comes down guarded, and sweeps from where it stopped."""
    from trees.pick import STIR_DIP, STIR_GUARD, create_push_only

    writer = py_trees.blackboard.Client(name="test-plan")
    board.register(writer, writes=(board.PICK,))
    plan = nudge_plan(ctx.cfg, [pellet(-0.046, 0.116, yaw=0.23), pellet(0.0, 0.0)], 1)
    assert plan is not None
    board.PICK.write(writer, plan)
    driver.script("robot/move", Answer(), Answer(contact_z=contact_z))
    tree = make_tree(create_push_only(ctx.cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    _, descent, sweep, _ = driver.moves
    assert descent["stop_force"] == STIR_GUARD and descent["pose"][2] == plan.push_z
    assert descent["pose"][:2] == [plan.path[0].x, plan.path[0].y]
    assert sweep["pose"][:2] == [plan.grasp.x, plan.grasp.y] and "stop_force" not in sweep
    z = plan.push_z if contact_z is None else contact_z - STIR_DIP
    assert sweep["pose"][2] == pytest.approx(z)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_sleeping_pellet_is_stood_up_on_the_pedestal(sign: float) -> None:
    cfg = CellConfig()
    held = HeldPellet(upright=False, inclination=0.0, sign=sign)
    R = place_orientation(held, math.radians(cfg.tree.changeover_tool_yaw_deg))
    # the pellet's axis lies along the TCP's x axis: the quarter turn stands it up
    assert abs(abs(float(R[:, 0] @ [0, 0, 1])) - 1) < 1e-9
    assert abs(float(R[:, 2] @ [0, 0, 1])) < 1e-9  # the tool points sideways
    top = Stations.from_config(cfg).pedestal.top_z
    p = place_point(cfg, held)
    assert p[2] == pytest.approx(top + cfg.pellet.length / 2 + 0.002)
    assert p[:2] == pytest.approx(cfg.layout.changeover)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_slant_pellet_whose_rising_end_is_seen_is_stood_up_at_once(sign: float) -> None:
    """Held at θ with its axis rising along ±TCP x: the turn π/2 − θ stands the axis up."""
    cfg = CellConfig()
    incl = math.radians(35)
    held = HeldPellet(upright=False, inclination=incl, sign=sign)
    grasp_yaw = 0.4
    # the axis as the pick holds it: rising at `incl` along +x of the tool (-x for sign -1)
    rise = grasp_yaw if sign > 0 else grasp_yaw + math.pi
    world_axis = [math.cos(incl) * math.cos(rise), math.cos(incl) * math.sin(rise),
                  math.sin(incl)]
    tool_down = (Rotation.from_euler("z", grasp_yaw) * Rotation.from_euler("x", math.pi))
    in_tool = tool_down.inv().apply(world_axis)
    R = place_orientation(held, math.radians(cfg.tree.changeover_tool_yaw_deg))
    assert abs(float((R @ in_tool)[2])) == pytest.approx(1.0, abs=1e-9)
    top = Stations.from_config(cfg).pedestal.top_z  # let go as a sleeping one stood up
    assert place_point(cfg, held)[2] == pytest.approx(top + cfg.pellet.length / 2 + 0.002)
    # gripped 9 mm towards its raised end (as the plan says), it hangs 9 mm lower
    slant = Pellet(state="slant", pixel=[0, 0], position=[0, 0, 0.02], yaw=rise % math.pi,
                   inclination=incl, rise_yaw=rise % (2 * math.pi))
    shifted = plan.held_from(slant, grasp_yaw, 0.009)
    assert (shifted.sign, shifted.shift) == (sign, 0.009)
    assert place_point(cfg, shifted)[2] == pytest.approx(top + cfg.pellet.length / 2 + 0.011)


def test_a_slant_pellet_whose_rising_end_is_not_seen_is_laid_flat_first() -> None:
    cfg = CellConfig()
    incl = LAY_DOWN_ABOVE + math.radians(20)
    held = HeldPellet(upright=False, inclination=incl, sign_known=False)
    R = place_orientation(held, 0.0)
    assert R[:, 2] == pytest.approx([0, 0, -1])  # the tool straight down: no quarter turn
    top = Stations.from_config(cfg).pedestal.top_z
    L, d = cfg.pellet.length, cfg.pellet.diameter
    # its lower end just above the pedestal
    expected = top + L / 2 * math.sin(incl) + d / 2 * math.cos(incl) + 0.002
    assert place_point(cfg, held)[2] == pytest.approx(expected)
