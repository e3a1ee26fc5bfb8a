"""Push hurdles and pick: follow the planned path at push height, close, lift (paper §3.3)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import py_trees
from py_trees.blackboard import Client
from py_trees.common import Status

from cell.bus.messages import PickPlan, Waypoint
from cell.config import CellConfig
from cell.planning.nudge import NUDGE_GAP
from trees import board
from trees.bus_action import Failure, Reply, Request
from trees.common import (
    APPROACH_DZ,
    DESCENT_SPEED,
    SAFE_Z,
    Condition,
    Stage,
    blended,
    move,
    one_pellet_length,
    one_pellet_width,
    open_width,
    pick_view,
)
from trees.motion import Gripper, Moves, TryMoves
from trees.plan import tracks_of

logger = logging.getLogger(__name__)
MIN_APPROACH_Z = 0.08  # m: the TCP comes down to at least this before the straight descent


def approach_targets(plan: PickPlan, from_station: bool = False) -> list[dict[str, Any]]:
    """Above the first point of the path (or the grasp): a joint move, then straight down.

    From the pick view, high above the tray, the move ends a little over the pellets.
    From a station (a kept look: no view between) it ends at transit height: a joint
    move between two low poses may sag into the tray on its way (one from the bin to
    8 cm over the tray dipped to the table), one to transit height stays well above the
    pellets; the straight descent is then longer.
    """
    g = plan.grasp
    first = plan.path[0] if plan.path else Waypoint(section=0, x=g.x, y=g.y)
    if from_station:
        # in the arm configuration nearest home, as it would be coming from the view: one
        # carried over from the station leads later moves (the change-over's retreat) into
        # self-collision
        return [{**move(g.pose(first.x, first.y, SAFE_Z)), "near_home": True}]
    return [move(g.pose(first.x, first.y, max(sweep_z(plan) + APPROACH_DZ, MIN_APPROACH_Z)))]


def _from_station(bb: Client) -> bool:
    return board.LOOK_PICKS.get(bb, 0) > 0


def _approach(cfg: CellConfig, name: str) -> py_trees.behaviour.Behaviour:
    """Over the pellet and down to the sweep (or the grasp) in one motion: from a station
    by transit height, or (refused) by the pick view; from the view, straight there."""
    hover = _planned(lambda plan: blended(*approach_targets(plan, from_station=True),
                                          push_targets(plan)[0]))

    def by_view(bb: Client) -> list[dict[str, Any]]:
        plan = board.PICK.read(bb)
        transit = [pick_view(cfg)] if _from_station(bb) else []
        return blended(*transit, *approach_targets(plan), push_targets(plan)[0])

    return py_trees.composites.Selector(f"{name}Approach", memory=True, children=[
        py_trees.composites.Sequence(f"{name}FromStation", memory=True, children=[
            Condition(f"{name}KeptLook", _from_station, reads=(board.LOOK_PICKS,)),
            TryMoves(f"{name}Hover", hover, reads=(board.PICK,)),
        ]),
        Moves(f"{name}Down", by_view, reads=(board.PICK, board.LOOK_PICKS)),
    ])


def pushes(plan: PickPlan) -> bool:
    """Whether the sweep of the plan pushes pellets (hurdles, or a nudge)."""
    return bool(plan.hurdles) or plan.is_nudge


def sweep_z(plan: PickPlan) -> float:
    """TCP height of the sweep: the push height where it pushes, else the grasp's own."""
    return plan.push_z if pushes(plan) else plan.grasp.z


# A nudge's pusher comes down STIR_HOVER over its first point and then slowly, guarded at
# STIR_GUARD: it stops on a pellet it meets, and sweeps from there, STIR_DIP lower
STIR_HOVER = 0.03  # m
STIR_GUARD = 10.0  # N
STIR_DIP = 0.004  # m
# m a sweep that pushed hurdles goes on past the grasp along its last leg, and comes back
SWEEP_OVERSHOOT = 0.006


def push_targets(plan: PickPlan) -> list[dict[str, Any]]:
    """Descend at the first point, sweep the path, end at the grasp.

    A nudge (`plan.is_nudge`) comes down over its first point, then slowly and guarded
    (`StirSweep`): a stir comes down behind the pellet farthest out, clipped inside the
    rim, and so often on a pellet. Pressed into at push height, a pellet standing or
    lying against the rim went into the table or the rim (2 of the 4 dense scenes of one
    run, each then 3 picks closing on nothing and the pellet left). Stopped on it, the
    sweep pushes it at its top instead, towards the centre.

    A sweep that pushes pellets (hurdles, a nudge) runs at the plan's push height and at
    the descent speed, so that they slide rather than fly, and then goes down to the
    grasp; the way down to the sweep and the last step to the grasp push nothing and go
    at full speed. A path through free sections, or a straight descent, touches nothing
    until the fingers close: it runs at the grasp's height and at full speed, and ends
    there.
    """
    g = plan.grasp
    sweep_speed = DESCENT_SPEED if pushes(plan) else 1.0
    z = sweep_z(plan)
    if plan.is_nudge and plan.path:
        first = plan.path[0]
        return [move(g.pose(first.x, first.y, z + STIR_HOVER), linear=True),
                {**move(g.pose(first.x, first.y, z), linear=True, speed=DESCENT_SPEED),
                 "stop_force": STIR_GUARD},
                move(g.pose(z=z), linear=True, speed=DESCENT_SPEED)]
    sweep = [*plan.path, Waypoint(section=0, x=g.x, y=g.y)] if plan.path else []
    moves = [move(g.pose(w.x, w.y, z), linear=True, speed=sweep_speed if i else 1.0)
             for i, w in enumerate(sweep)]
    if plan.hurdles and len(sweep) > 1 and (past := _past_grasp(plan, sweep[-2], z)):
        moves[-1:] = [past, moves[-1]]  # on past the grasp, and back over it
    if z != g.z or not moves:
        moves.append(move(g.pose(), linear=True))
    return moves


def _past_grasp(plan: PickPlan, last: Waypoint, z: float) -> dict[str, Any] | None:
    """The sweep's last leg carried on `SWEEP_OVERSHOOT` past the grasp (None: no leg).

    The hurdles a sweep pushes end against the fingers' leading edges; a finger closing
    from there can drag the one it touches in with it, between the finger and the pellet.
    Of the 353 sweeps of six dense runs, each replayed from its recorded start, 10 closed
    on two so; come back 6 mm before closing, 3 of them still did (and one on a sleeping
    pellet seen as a standing one held 11 mm of something), and none of the others did.
    """
    g = plan.grasp
    dx, dy = g.x - last.x, g.y - last.y
    n = math.hypot(dx, dy)
    if n < 1e-9:
        return None
    k = SWEEP_OVERSHOOT / n
    return move(g.pose(g.x + k * dx, g.y + k * dy, z), linear=True, speed=DESCENT_SPEED)


def lift_targets(plan: PickPlan) -> list[dict[str, Any]]:
    """Straight up to transit height."""
    return [move(plan.grasp.pose(z=SAFE_Z), linear=True)]


def _planned(fn: Callable[[PickPlan], list[dict[str, Any]]]) -> Callable[[Client], Any]:
    """A target function of the plan on the blackboard."""
    return lambda bb: fn(board.PICK.read(bb))


class StirSweep(Moves):
    """A nudge's guarded descent and its sweep: stopped on a pellet, it sweeps from there.

    The sweep runs `STIR_DIP` below where the pusher touched (never below push height):
    at a lying pellet's top it rolls it, at a standing one's it tips it over.
    """

    def on_reply(self, reply: Reply) -> Request | None:
        contact = (reply.body or {}).get("contact")
        if contact is not None and self._queue:
            plan = board.PICK.read(self.bb)
            z = max(plan.push_z, float(contact["tcp"][2]) - STIR_DIP)
            self._queue = [move(plan.grasp.pose(z=z), linear=True, speed=DESCENT_SPEED)]
            logger.info("nudge: the pusher met a pellet %.1f mm over push height; swept at "
                        "%.1f mm", 1e3 * (float(contact["tcp"][2]) - plan.push_z),
                        1e3 * (z - plan.push_z))
        return super().on_reply(reply)


class PushEvent(Stage):
    """The sweep starts: a `push` event, and the target's track counts the push."""

    reads = (board.PICK,)
    writes = (board.TRACKS,)

    def run(self) -> Status:
        plan = board.PICK.read(self.bb)
        if plan.path and not plan.is_nudge:
            tracks_of(self.bb).pushed(plan.track)
        self.emit("push", case=plan.case, path=[[w.x, w.y] for w in plan.path],
                  track=plan.track, hurdles=plan.hurdles)
        return Status.SUCCESS


class Lifted(Stage):
    """The pellet is in the gripper: the track knows, and `pick.done` says so."""

    reads = (board.PICK,)
    writes = (board.TRACKS,)

    def run(self) -> Status:
        tracks_of(self.bb).lifted()
        self.emit("pick.done", track=board.PICK.read(self.bb).track)
        return Status.SUCCESS


def _nudging(bb: Client) -> bool:
    return board.PICK.read(bb).is_nudge


def _tool_for_sweep(cfg: CellConfig, name: str) -> py_trees.behaviour.Behaviour:
    """Fingers open to straddle the pellet; nearly closed for a nudge (no pellet fits between)."""
    return py_trees.composites.Selector(
        f"{name}Tool",
        memory=True,
        children=[
            py_trees.composites.Sequence(
                f"{name}Nudge",
                memory=True,
                children=[
                    Condition(f"{name}IsNudge", _nudging, reads=(board.PICK,)),
                    Gripper(f"{name}Narrow", "open", width=NUDGE_GAP),
                ],
            ),
            Gripper(f"{name}Open", "open", width=open_width(cfg), reads=(board.PICK,)),
        ],
    )


def _sweep(cfg: CellConfig, name: str) -> py_trees.behaviour.Behaviour:
    return py_trees.composites.Sequence(
        name,
        memory=True,
        children=[
            _tool_for_sweep(cfg, name),
            _approach(cfg, name),
            PushEvent(f"{name}Event", cfg),
            StirSweep(f"{name}Path", _planned(lambda plan: push_targets(plan)[1:]),
                      reads=(board.PICK,)),
        ],
    )


def create_push_only(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """PushHurdles and back up: the next cycle looks again before it picks."""
    return py_trees.composites.Sequence(
        "PushThenLook",
        memory=True,
        children=[
            Condition("PushFirst", lambda bb: board.PICK.read(bb).push_only, reads=(board.PICK,)),
            _sweep(cfg, "PushHurdles"),
            Moves("BackUp", _planned(lift_targets), reads=(board.PICK,)),
        ],
    )


def _crowded(bb: Client) -> bool:
    err = board.ERROR.get(bb, None)
    return err is not None and err.code == "crowded_grasp"


# m: how much wider than across a diameter the fingers may stop on one slant pellet
SLANT_GIVE = 0.002


def _one_pellet_limit(cfg: CellConfig) -> Callable[[Client], float]:
    """The widest close on one pellet of this pick, a slant one's `SLANT_GIVE` wider.

    The fingers close across a standing or sleeping pellet's diameter and stop there. A
    slant one (40 deg up) they meet at a slant, up to 1.2 mm wider than its diameter alone
    (21.5 mm on a 20.4 mm pellet, grid seed 2): as wide as a lying one with another caught,
    so a slant pick allows that much more. A grip on the end faces stops at the pellet's
    length (`one_pellet_length`). Two pellets caught in a slant pick are wider
    still: a standing pellet taken for a slant one, with the slant leaning on it, held the
    fingers at 26.7 mm (dense seed 2), and both rode along to the bin and fell off on the way.
    """
    limit, ends = one_pellet_width(cfg), one_pellet_length(cfg)

    def fn(bb: Client) -> float:
        plan = board.PICK.read(bb)
        if plan.end_grip:
            return ends
        return limit + (SLANT_GIVE if plan.state == "slant" else 0.0)

    return fn


class _FirstClose(Gripper):
    """The pick's first close: held wider than one pellet, the fingers close again (no error)."""

    def reports(self, failure: Failure) -> bool:
        """A crowded close is answered by the close again; it is reported if that one is too."""
        return failure.code != "crowded_grasp" and super().reports(failure)


def _close_on_one(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Close on the pellet; fingers held wider than one pellet twice let go there and back off.

    A pellet that leans on the target but was seen lying (a slant one taken for a sleeping
    one, so the planner did not make the target wait) is caught between a finger and the
    target: lifted, it rides along and falls off on the way, out of the tray. Let go where
    it lies, both stay in the tray; the cycle fails (a failed pick of the target, which
    goes after the others) and the next one looks again.
    But a lone pellet the fingers meet 6 to 9 degrees off its axis (turned by the push
    before the pick) holds them as wide (21.6 mm on a 20 mm pellet, in the sim) until it
    turns between them: so the fingers open and close once more first. A lone pellet is
    then met square (19.9 mm), a caught neighbour still holds them wide (21.8, 21.7 mm).
    """
    force, limit = cfg.robot.gripper_default_force, _one_pellet_limit(cfg)
    return py_trees.composites.Selector("CloseOnOne", memory=True, children=[
        _FirstClose("Close", "close", force=force, expect_holding=True,
                    max_width=limit, reads=(board.PICK,)),
        py_trees.composites.Sequence("CloseAgain", memory=True, children=[
            Condition("Crowded", _crowded, reads=(board.ERROR,)),
            Gripper("Reopen", "open", width=open_width(cfg), reads=(board.PICK,)),
            Gripper("CloseAgain", "close", force=force, expect_holding=True,
                    max_width=limit, reads=(board.PICK,)),
        ]),
        py_trees.composites.Sequence("LetGoOfTwo", memory=True, children=[
            Condition("Crowded", _crowded, reads=(board.ERROR,)),
            Gripper("LetGo", "open", width=open_width(cfg), reads=(board.PICK,)),
            Moves("BackOff", _planned(lift_targets), reads=(board.PICK,)),
            py_trees.behaviours.Failure("PickFailed"),
        ]),
    ])


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Pick: straight down (or along the path, when pushing first did not clear it), close, lift."""
    force = cfg.robot.gripper_default_force
    return py_trees.composites.Sequence(
        "Pick",
        memory=True,
        children=[
            _sweep(cfg, "Descend"),
            _close_on_one(cfg),
            Moves("Lift", _planned(lift_targets), reads=(board.PICK,)),
            Gripper("StillHolding", "close", force=force, expect_holding=True),
            Lifted("PickedEvent", cfg),
        ],
    )
