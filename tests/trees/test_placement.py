"""Placement subtrees from config (bin, grid, hole, custom), built and run against a peer."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import py_trees
import pytest
import zenoh
from py_trees.common import Status
from pydantic import ValidationError

from cell.bus import keys
from cell.bus.codec import JSON, decode_object, encode
from cell.config import CellConfig
from cell.stations import grid_tray, hole_plate
from tests.trees.conftest import (
    FRAME_H,
    FRAME_W,
    Bus,
    FakeDriver,
    bb_get,
    last_error,
    make_tree,
    tick_until_done,
)
from trees import board, placement
from trees.bus_action import Context
from trees.motion import Gripper
from trees.placement.hole import plate_pipes
from trees.placement.insert import INSERT_SLOW, INSERT_SPEED, STOP_FORCE
from trees.tracks import Track, Tracks

CUSTOM = "tests.trees.custom_placement:create"


@pytest.fixture()
def cfg(cfg: CellConfig) -> CellConfig:
    """The test's config with a hole plate of one row of 4 pipes, 6 cm apart."""
    data = cfg.model_dump()
    data["layout"].update(hole_count=4, hole_pitch=0.06)
    return CellConfig.model_validate(data)


def with_placement(cfg: CellConfig, **placement_fields: Any) -> CellConfig:
    """The test's config with other `placement.*` values."""
    data = cfg.model_dump()
    data["placement"].update(placement_fields)
    return CellConfig.model_validate(data)


def grippers(root: py_trees.behaviour.Behaviour) -> list[Gripper]:
    """The Gripper stages of a tree, in tick order."""
    return [b for b in root.iterate() if isinstance(b, Gripper)]


@pytest.mark.parametrize("mode", ["bin", "grid", "hole"])
def test_each_mode_builds_a_tree_that_ends_with_the_gripper_open(
    cfg: CellConfig, mode: str
) -> None:
    root = placement.create(with_placement(cfg, mode=mode))
    assert isinstance(root, py_trees.behaviour.Behaviour)
    assert grippers(root) and grippers(root)[-1].command == "open"
    assert root is not placement.create(with_placement(cfg, mode=mode))  # a fresh tree each time


def test_the_modes_build_different_subtrees(cfg: CellConfig) -> None:
    names = {placement.create(with_placement(cfg, mode=m)).name for m in ("bin", "grid", "hole")}
    assert len(names) == 3


def test_custom_loads_a_factory_from_a_module(cfg: CellConfig) -> None:
    root = placement.create(with_placement(cfg, mode="grid", custom=CUSTOM))
    assert root.name == "LowerIntoBin"  # custom wins over mode


@pytest.mark.parametrize(
    "spec",
    [
        "tests.trees.no_such_module:create",
        "tests.trees.custom_placement:no_such_factory",
        "tests.trees.custom_placement:NOT_CALLABLE",
    ],
)
def test_a_bad_custom_spec_raises_naming_the_field(cfg: CellConfig, spec: str) -> None:
    with pytest.raises(ValueError, match=r"^placement\.custom: "):
        placement.create(with_placement(cfg, custom=spec))


@pytest.mark.parametrize(
    "spec", ["tests.trees.custom_placement", ":create", "tests.trees.custom_placement:"]
)
def test_a_malformed_custom_spec_is_refused_by_the_config(cfg: CellConfig, spec: str) -> None:
    with pytest.raises(ValidationError, match=r"placement\.custom"):
        with_placement(cfg, custom=spec)


@pytest.fixture()
def seat(bus: Bus, cfg: CellConfig) -> Iterator[dict[str, Any]]:
    """A perception/seat queryable answering `seated` as the test sets it; the requests."""
    state: dict[str, Any] = {"seated": True, "asked": []}

    def on_seat(query: zenoh.Query) -> None:
        header = decode_object(query.attachment.to_bytes()) if query.attachment else {}
        size = len(query.payload.to_bytes()) if query.payload is not None else 0
        state["asked"].append({"at": header.get("at"), "filled": header.get("filled"),
                               "reference": header.get("reference"), "bytes": size})
        dark = 0.0 if state["seated"] else 800.0
        body = {"frame_id": 0, "seated": state["seated"], "dark_mm2": dark}
        query.reply(query.key_expr, encode(body), encoding=JSON)
        query.drop()

    q = bus.driver.declare_queryable(keys.key(cfg.cell.id, keys.PERCEPTION_SEAT), on_seat)
    yield state
    q.undeclare()


@pytest.fixture()
def holes_worker(bus: Bus, cfg: CellConfig, request: pytest.FixtureRequest,
                 seat: dict[str, Any]) -> Iterator[list[list[float]]]:
    """A perception/holes queryable answering two openings of the hole plate.

    At x ± 0.03 of its centre (5 mm off two of the layout's pipes), or at the x offset
    the test's parameter gives. Beside it, perception/seat (`seat`): seated.
    """
    plate = hole_plate(cfg)
    (hx, hy), top = plate.centre, plate.top_z
    dx = getattr(request, "param", 0.03)
    found = [[hx + dx, hy, top], [hx - dx, hy, top]]

    def on_holes(query: zenoh.Query) -> None:
        holes = [{"pixel": [4, 3], "radius_px": 2.0, "position": p} for p in found]
        body = {"frame_id": 0, "holes": holes, "timing_ms": 1.0}
        query.reply(query.key_expr, encode(body), encoding=JSON)
        query.drop()

    q = bus.driver.declare_queryable(keys.key(cfg.cell.id, keys.PERCEPTION_HOLES), on_holes)
    yield found
    q.undeclare()


def test_bin_placement_runs_through(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    driver.holding = True
    tree = make_tree(placement.create(ctx.cfg), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.moves and all("pose" in m for m in driver.moves)
    assert driver.grips[-1]["command"] == "open" and not driver.holding
    assert events == [{"kind": "place.done", "mode": "bin"}]


def test_grid_placement_fills_the_next_free_slot(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]], seat: dict[str, Any]
) -> None:
    cfg = with_placement(ctx.cfg, mode="grid")
    tree = make_tree(placement.create(cfg), ctx)
    for _ in range(2):
        assert tick_until_done(tree) == Status.SUCCESS
    assert bb_get("/place/filled") == [0, 1]
    # the tray looked at once before the first pellet, then after each: the check's frames
    assert driver.captures == 3
    tray = grid_tray(cfg)
    assert [a["at"] for a in seat["asked"]] == [list(tray.slot_xy(0)), list(tray.slot_xy(1))]
    assert [a["filled"] for a in seat["asked"]] == [[], [list(tray.slot_xy(0))]]
    # the second check's frame before is the first one's frame after
    assert [a["reference"]["frame_id"] for a in seat["asked"]] == [0, 1]
    assert [(e["kind"], e["mode"], e["slot"]) for e in events] == [
        ("place.done", "grid", 0),
        ("place.done", "grid", 1),
    ]
    assert driver.grips[-1]["command"] == "open"


def test_each_placement_says_whether_it_has_room(cfg: CellConfig) -> None:
    bb = py_trees.blackboard.Client(name="test-room")
    grid = with_placement(cfg, mode="grid")
    room, keys_ = placement.has_room(grid)
    board.register(bb, writes=keys_)
    assert room(bb)
    py_trees.blackboard.Blackboard.set("/place/filled", list(range(11)))
    assert room(bb)
    py_trees.blackboard.Blackboard.set("/place/filled", list(range(12)))
    assert not room(bb)
    hole = with_placement(cfg, mode="hole")
    room, keys_ = placement.has_room(hole)
    board.register(bb, writes=keys_)
    used = [[0.0, 0.0, 0.0]] * hole_plate(hole).count
    py_trees.blackboard.Blackboard.set("/place/holes_used", used[:-1])
    assert room(bb)
    py_trees.blackboard.Blackboard.set("/place/holes_used", used)
    assert not room(bb)
    assert placement.has_room(with_placement(cfg, mode="bin"))[0](bb)


def test_grid_placement_fails_grid_full(driver: FakeDriver, ctx: Context) -> None:
    cfg = with_placement(ctx.cfg, mode="grid")
    py_trees.blackboard.Blackboard.set("/place/filled", list(range(12)))
    tree = make_tree(placement.create(cfg), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "grid_full"
    assert driver.moves == []


def test_hole_placement_uses_each_hole_once(
    driver: FakeDriver,
    holes_worker: list[list[float]],
    ctx: Context,
    events: list[dict[str, Any]],
) -> None:
    tree = make_tree(placement.create(with_placement(ctx.cfg, mode="hole")), ctx)
    for _ in range(2):
        assert tick_until_done(tree) == Status.SUCCESS
    # the plate once, then a close look at the chosen pipe before each insertion and after
    assert driver.captures == 5
    # each insertion is one motion: over the pipe, fast to just above it, slowly in
    inserts = [m for m in driver.moves if m.get("then") and not m.get("linear")]
    assert len(inserts) == 2
    for m in inserts:
        fast, slow = m["then"]
        assert fast["linear"] and "speed" not in fast and slow["speed"] == INSERT_SPEED
        assert m["stop_force"] == STOP_FORCE  # guarded: it stops on the rim
        assert fast["pose"][2] - slow["pose"][2] == pytest.approx(INSERT_SLOW)
        assert m["pose"][:2] == fast["pose"][:2] == slow["pose"][:2]
    used = sorted(holes_worker)  # the lowest (x, y) first
    assert [e["hole"] for e in events if e["kind"] == "place.done"] == used
    assert bb_get("/place/holes_used") == used
    # the worker sees no third opening: the two it saw are where the layout has pipes,
    # so the layout's next pipe is trusted though the close look sees nothing there
    assert tick_until_done(tree) == Status.SUCCESS
    third = [e["hole"] for e in events if e["kind"] == "place.done"][2]
    free = [q for q in plate_pipes(ctx.cfg)
            if all(math.dist(q[:2], u[:2]) > 0.01 for u in used)]
    assert third == min(free, key=lambda q: (q[0], q[1]))
    assert not [e for e in events if e["kind"] == "error"]


def test_the_next_pipe_is_located_from_over_the_plate_while_pellets_are_left(
    driver: FakeDriver,
    holes_worker: list[list[float]],
    ctx: Context,
    events: list[dict[str, Any]],
) -> None:
    """A seated pellet leaves the arm over the plate: the next free pipe is located from
    there, and the next placement inserts without a look of its own before; with no
    pellet left in play, no look is taken for a pellet that will not come."""
    tracks = Tracks([Track(0, (0.01, 0.02)), Track(1, (-0.02, 0.0))], current=0, held=True)
    py_trees.blackboard.Blackboard.set(board.TRACKS.path, tracks)
    tree = make_tree(placement.create(with_placement(ctx.cfg, mode="hole")), ctx)
    first, second = sorted(holes_worker)
    assert tick_until_done(tree) == Status.SUCCESS
    # the plate, the close look, the seat check, and the next pipe's close look
    assert driver.captures == 4
    assert bb_get("/place/hole") == second and bb_get("/place/hole_ready") is True
    tracks.start(1)
    tracks.lifted()
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.captures == 5  # only the seat check: nothing left in play to look for
    assert [e["hole"] for e in events if e["kind"] == "place.done"] == [first, second]
    assert bb_get("/place/hole_ready") is False
    assert not [e for e in events if e["kind"] == "error"]


def _not_seated(ctx: Context, seat: dict[str, Any], events: list[dict[str, Any]],
                mode: str, driver: FakeDriver) -> py_trees.trees.BehaviourTree:
    """A placement whose seat check says the pellet did not go in (and the fingers, felt,
    are empty): it fails, nothing placed."""
    seat["seated"] = False
    driver.hold_on_close = False
    tree = make_tree(placement.create(with_placement(ctx.cfg, mode=mode)), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "not_seated"
    assert not [e for e in events if e["kind"] == "place.done"]
    return tree


def test_a_pellet_tipped_out_of_its_pocket_is_no_placement(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]], seat: dict[str, Any]
) -> None:
    tree = _not_seated(ctx, seat, events, "grid", driver)
    assert bb_get("/place/filled") == [0]  # its pocket is taken: the next goes to 1
    # the tipped pellet may still roll: the next placement looks at the tray anew first
    captures = driver.captures
    seat["seated"] = True
    assert tick_until_done(tree) == Status.SUCCESS
    assert driver.captures == captures + 2 and bb_get("/place/filled") == [0, 1]


def test_a_pellet_not_seated_is_no_placement_and_its_pipe_is_taken(
    driver: FakeDriver, holes_worker: list[list[float]], seat: dict[str, Any], ctx: Context,
    events: list[dict[str, Any]],
) -> None:
    _not_seated(ctx, seat, events, "hole", driver)
    # it was let go, the fingers felt and opened again: nothing to set down
    assert [g["command"] for g in driver.grips[-3:]] == ["open", "close", "open"]
    chosen = min(holes_worker)
    assert bb_get("/place/holes_used") == [chosen]  # the jammed pipe is not tried again
    # the close look's frame went with the frame after, from the same view
    (asked,) = seat["asked"]
    assert asked["at"] == chosen[:2] and asked["filled"] == [] and asked["reference"] is not None
    assert asked["bytes"] == 2 * FRAME_W * FRAME_H * 3
    up = driver.moves[-1]  # straight up out of the pipe, then the close look again
    assert up["linear"] and up["then"][-1]["pose"] == driver.moves[-3]["pose"]


@pytest.mark.parametrize("mode", ["grid", "hole"])
def test_a_pellet_that_never_left_the_fingers_is_in_hand_and_its_place_free(
    driver: FakeDriver, holes_worker: list[list[float]], seat: dict[str, Any], ctx: Context,
    events: list[dict[str, Any]], mode: str,
) -> None:
    """Seat check failed, and the fingers, closed to feel, close on the pellet (wedged in
    them when let go): it is the pellet in hand again, for the next cycle to set down, and
    its pipe or pocket is the next one tried; nothing is reported placed or not seated."""
    seat["seated"] = False
    tracks = Tracks([Track(0, (0.01, 0.02))], current=0, held=True)
    py_trees.blackboard.Blackboard.set(board.TRACKS.path, tracks)
    tree = make_tree(placement.create(with_placement(ctx.cfg, mode=mode)), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "still_holding"
    assert driver.grips[-1]["command"] == "close" and driver.holding  # held, not dropped
    assert tracks.current == 0 and tracks.held and tracks.tracks[0].in_play
    assert bb_get("/place/filled" if mode == "grid" else "/place/holes_used") == []
    codes = [e.get("code") for e in events if e["kind"] in ("error", "place.done")]
    assert codes == ["still_holding"], codes
    seat["seated"] = True  # set down, picked again, and in: the same place
    assert tick_until_done(tree) == Status.SUCCESS
    assert bb_get("/place/filled" if mode == "grid" else "/place/holes_used") == (
        [0] if mode == "grid" else [min(holes_worker)])


@pytest.mark.parametrize("holes_worker", [0.05], indirect=True)
def test_unseen_layout_pipes_of_a_plate_not_registered_are_each_tried_then_full(
    driver: FakeDriver, holes_worker: list[list[float]], ctx: Context,
    events: list[dict[str, Any]],
) -> None:
    # the two openings seen lie between the layout's pipes: nothing says the plate is
    # where the layout has it, so a pipe only the layout knows must be seen up close
    cfg = with_placement(ctx.cfg, mode="hole")
    tree = make_tree(placement.create(cfg), ctx)
    for _ in range(2):
        assert tick_until_done(tree) == Status.SUCCESS
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "holes_full"
    codes = [e["code"] for e in events if e["kind"] == "error"]
    assert codes == ["no_holes"] * hole_plate(cfg).count + ["holes_full"]


def test_openings_off_the_plate_are_ignored(cfg: CellConfig) -> None:
    from trees.placement.hole import on_plate

    hx, hy = cfg.layout.holes
    assert on_plate(cfg, [hx + 0.09, hy + 0.01, 0.04])
    assert not on_plate(cfg, [hx + 0.13, hy, 0.04])  # beyond the last pipe's half pitch
    assert not on_plate(cfg, [hx, hy - 0.07, 0.04])  # a row that is not there


def test_a_custom_placement_runs_through(
    driver: FakeDriver, ctx: Context, events: list[dict[str, Any]]
) -> None:
    tree = make_tree(placement.create(with_placement(ctx.cfg, custom=CUSTOM)), ctx)
    assert tick_until_done(tree) == Status.SUCCESS
    assert len(driver.moves) == 3
    assert driver.grips == [{"command": "open"}]
    assert events == [{"kind": "place.done", "mode": "lowered_into_bin"}]


def test_openings_seen_where_the_layout_has_pipes_register_the_plate() -> None:
    from cell.config import CellConfig
    from trees.placement.hole import plate_pipes, registered

    cfg = CellConfig()
    pipes = plate_pipes(cfg)
    assert registered(cfg, [[pipes[2][0] + 0.003, pipes[2][1] - 0.002, pipes[2][2]]])
    # nothing seen, or openings only where the layout has none: no evidence of the plate
    assert not registered(cfg, [])
    far = [pipes[0][0] + 0.025, pipes[0][1] + 0.025, pipes[0][2]]  # between four pipes
    assert not registered(cfg, [far])


@pytest.mark.parametrize("mode", ["bin", "grid", "hole"])
def test_a_pellet_that_fell_on_the_way_is_no_placement(
    driver: FakeDriver, holes_worker: list[list[float]], ctx: Context,
    events: list[dict[str, Any]], mode: str,
) -> None:
    # the last robot/state: the fingers closed on nothing (the pellet slipped out)
    py_trees.blackboard.Blackboard.set(board.ROBOT_STATE.path, {
        "gripper": {"width": 0.0, "holding": False}})
    tree = make_tree(placement.create(with_placement(ctx.cfg, mode=mode)), ctx)
    assert tick_until_done(tree) == Status.FAILURE
    assert last_error("code") == "dropped"
    assert not [e for e in events if e["kind"] == "place.done"]
    assert not [g for g in driver.grips if g["command"] == "open"]  # nothing let go
