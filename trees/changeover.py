"""Change-over (paper §3.3.1): set a lying pellet down standing, look, re-grasp it upright.

A sleeping pellet is held across its diameter with its axis along the TCP's x axis.
Turning the tool a quarter turn about the closing axis (TCP y) stands the axis up; the
tool then points sideways (`tree.changeover_tool_yaw_deg`) over the change-over
pedestal. A slant pellet is held at its inclination θ, and the turn that stands it
up is π/2 − θ, the way its raised end rises (`rise_yaw`). The estimate's error goes
into the standing pellet, but a pellet 40 mm tall and 20 mm wide only tips over past
26°, and the worker's θ is within 5° of the truth (2.1° mean over 17 slant picks of
the bench), its rising end right 136 times in 136. So it is stood up at the first
set-down. (Laying every slant pellet flat first, as the paper lays an inclined one down
"horizontally like a Sleeping pellet", made every third set-down of a hole run one
that lay down, and cost each slant pellet a second set-down, look and re-grasp.) Only
a slant pellet whose rising end was not seen is still laid flat first, so that the
second attempt stands it up as a sleeping one.

A slant pellet stood up this way comes down with the tool tilted (θ below horizontal,
not level as for a sleeping one), and let go 2 mm over the pedestal it can hang on one
opened pad (the pad's friction holds its 15 g) and leave with the retreat: 2 of 18 in
the sim, and 4 of 18 over a 3 mm wider gap. So it is set down on contact: from the
usual release point a slow guarded line (robot/move `stop_force`) goes down until its
foot meets the pedestal, whatever its length, and only then do the fingers open (18 of
18 stood).

A pellet stood up is let go where the TCP is. The fingers had centred it across their
closing axis, to a tenth of a millimetre; along the tool axis (horizontal at the
pedestal) it sits where the lying grasp left it, and it stands off the pedestal centre
that way (in the sim, 0.2-4.8 mm out along the tool over 8 seeded set-downs, 2.2 mm
median). It is gripped again there from above without a look, the fingers closing along
that tool direction (`blind_grip_yaw`): they centre it where it is uncertain, and the
direction it is already centred in lies along the pads. Gripped with the pads nearly along
the tool direction instead (the yaw a free turn picked), it stayed in the fingers about as
far off as it stood (0.4-4.3 mm along the pads over the 8; 0.0-1.5 mm over 6 closing along
the tool), and a pellet held off the TCP axis aims its foot off the pipe by as much.
Closing at the height of its top either holds it (it stands) or meets nothing (it fell
over: a lying pellet is below the fingers). Only then, and after a slant pellet was laid flat, a
capture of the pedestal tells (Hough circles of the top face) whether it stands or
lies; a standing one is gripped upright (and centred both ways), a lying one as it
lies, and the change-over is tried again (bounded). A grip there that closed on nothing,
or a look that found nothing, ends it at once: the fingers hold no pellet to set down
again (a bench run set down nothing twice more, 12 s, after a pellet fell off).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import py_trees
from scipy.spatial.transform import Rotation

from cell.bus.messages import Grasp, HeldPellet
from cell.config import CellConfig
from cell.geometry import view_tcp
from cell.pellet import SLANT_MIN
from cell.stations import Stations
from trees import board
from trees.bus_action import Failure
from trees.common import (
    APPROACH_DZ,
    DESCENT_SPEED,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Condition,
    Emit,
    base_yaw,
    blended,
    move,
    one_pellet_width,
    release_width,
    view,
)
from trees.motion import Gripper, Moves
from trees.perceive import Capture, Detect

RETREAT = 0.075  # m back along the tool axis after release
PLACE_GAP = 0.002  # m above the pedestal when the pellet is let go
SET_DOWN_REACH = 0.006  # m below the release point a set-down on contact may go at most
SET_DOWN_FORCE = 30.0  # N: its guard: the foot pressed on the pedestal, not just touching it
SET_DOWN_SPEED = 0.3
ATTEMPTS = 3
# m: the blind grip's reach along its closing axis, either way of the TCP, beyond a pellet's
# radius. A pellet stands off the pedestal centre along the tool direction as far as it sat
# off the TCP in the lying grasp (0.2-6.7 mm in the test's set-downs, 8.2 mm for one 4 %
# slimmer of a bench run); with the fingers open only `release_width` a finger came down on
# the top of one 8 mm off, tipped it against the pedestal and closed on it leaning, 70
# degrees over
BLIND_REACH = 0.012
PEDESTAL_GATE = 0.07  # m: a pellet seen this near the pedestal centre is the one set down


LAY_DOWN_ABOVE = SLANT_MIN  # held inclinations above this (slant pellets) are laid flat first


def lays_down(held: HeldPellet) -> bool:
    """A slant pellet whose rising end is not known is laid flat before it is stood up."""
    return held.inclination > LAY_DOWN_ABOVE and not held.sign_known


def place_orientation(held: HeldPellet, transport_yaw: float) -> np.ndarray:
    """TCP rotation at the pedestal: the turn that stands the held pellet's axis up (a
    quarter turn for a sleeping one, π/2 − θ for one held at θ); none lays one flat."""
    phi = 0.0 if lays_down(held) else held.sign * (math.pi / 2 - held.inclination)
    R_down = Rotation.from_euler("z", transport_yaw) * Rotation.from_euler("x", math.pi)
    return (R_down * Rotation.from_euler("y", phi)).as_matrix()


def sets_down_on_contact(held: HeldPellet) -> bool:
    """A slant pellet stood up at once is lowered onto the pedestal before it is let go."""
    return not held.upright and held.inclination > LAY_DOWN_ABOVE and not lays_down(held)


def _pedestal(cfg: CellConfig) -> tuple[tuple[float, float], float]:
    """Centre and top z of the change-over pedestal."""
    ped = Stations.from_config(cfg).pedestal
    return ped.centre, ped.top_z


def place_point(cfg: CellConfig, held: HeldPellet) -> np.ndarray:
    """Where the TCP lets go: the pellet's lower end (or side) just above the pedestal (a
    pellet gripped `shift` towards the end that goes up hangs that much lower)."""
    (cx, cy), top = _pedestal(cfg)
    L, d = cfg.pellet.length, cfg.pellet.diameter
    if lays_down(held):
        incl = held.inclination
        return np.array([cx, cy, top + L / 2 * math.sin(incl) + d / 2 * math.cos(incl) + PLACE_GAP])
    return np.array([cx, cy, top + L / 2 + held.shift + PLACE_GAP])


def _transport_yaw(cfg: CellConfig, held: HeldPellet) -> float:
    """TCP yaw while carrying, so the tool ends up pointing along `changeover_tool_yaw_deg`."""
    return math.radians(cfg.tree.changeover_tool_yaw_deg)


def _pose(p: np.ndarray, R: np.ndarray, speed: float = 1.0) -> dict[str, Any]:
    """A robot/move body to a TCP at `p` turned `R`."""
    return move([*p.tolist(), *Rotation.from_matrix(R).as_quat().tolist()], speed=speed)


def make_targets(cfg: CellConfig) -> dict[str, Any]:
    """The target functions of the change-over moves, closed over the config."""
    (cx, cy), top = _pedestal(cfg)

    def to_pedestal(bb: Any) -> list[dict[str, Any]]:
        held = board.HELD.read(bb)
        yaw = _transport_yaw(cfg, held)
        R = place_orientation(held, yaw)
        tool = R[:, 2]
        place = place_point(cfg, held)
        above = place + np.array([0, 0, APPROACH_DZ]) - tool * (0.0 if lays_down(held) else 0.02)
        # from transit height, turning on the way, in the arm configuration nearest home:
        # one carried over from the pick (1 in 40 of them, sampled) led the retreat's
        # straight line into self-collision
        return blended(
            {**_pose(above, R), "near_home": True},
            _pose(place, R),  # a short joint move (no wrist singularity), to rest at the place
        )

    def set_down(bb: Any) -> list[dict[str, Any]]:
        held = board.HELD.read(bb)
        if not sets_down_on_contact(held):
            return []
        R = place_orientation(held, _transport_yaw(cfg, held))
        low = place_point(cfg, held) - [0.0, 0.0, SET_DOWN_REACH]
        return [{**_pose(low, R, speed=SET_DOWN_SPEED), "linear": True,
                 "stop_force": SET_DOWN_FORCE}]

    def retreat(bb: Any) -> list[dict[str, Any]]:
        held = board.HELD.read(bb)
        yaw = _transport_yaw(cfg, held)
        R = place_orientation(held, yaw)
        place = place_point(cfg, held)
        if lays_down(held):  # the tool points down: straight up
            return [_pose(place + [0, 0, 0.10], R, speed=DESCENT_SPEED)]
        # back along the tool and up in one line: the pellet leaves the open fingers
        # through their lower side (a line followed to the sample: full speed touches
        # nothing the slow one would not)
        back = place - R[:, 2] * RETREAT + [0, 0, 0.08]
        # and on, without a stop, over the pellet and down to its top: the blind grip's
        # own move (`grip_blind`) is then of no length
        return blended(move([*back.tolist(), *Rotation.from_matrix(R).as_quat().tolist()],
                            linear=True),
                       *approach_and_descend(blind_grasp(cfg), False, 1.0))

    def look(bb: Any) -> list[dict[str, Any]]:
        return [view(view_tcp(cfg, cx, cy, top + cfg.camera.capture_height - 0.05))]

    def approach_and_descend(g: Grasp, free: bool, speed: float) -> list[dict[str, Any]]:
        return blended(move(g.pose(z=g.z + APPROACH_DZ), free_yaw=free),
                       move(g.pose(), linear=True, speed=speed, free_yaw=free))

    def regrasp(bb: Any) -> list[dict[str, Any]]:
        return approach_and_descend(board.REGRASP.read(bb), board.HELD.read(bb).upright,
                                    DESCENT_SPEED)

    def regrasp_standing(bb: Any) -> list[dict[str, Any]]:
        # where it was let go, to a few millimetres: the descent needs no care; the yaw is
        # the blind grip's own (not free): the fingers close along the uncertain direction.
        # The retreat ran on to it: a move of no length, unless the arm is elsewhere
        return [move(board.REGRASP.read(bb).pose(), linear=True)]

    def lift(bb: Any) -> list[dict[str, Any]]:
        g, free = board.REGRASP.read(bb), board.HELD.read(bb).upright
        return [move(g.pose(z=max(SAFE_Z, top + 0.12)), linear=True, free_yaw=free)]

    return {
        "to_pedestal": to_pedestal,
        "set_down": set_down,
        "retreat": retreat,
        "look": look,
        "regrasp": regrasp,
        "regrasp_standing": regrasp_standing,
        "lift": lift,
    }


def quarter_turn_joints(cfg: CellConfig, q: list[float]) -> list[float]:
    """The arm where it is, its last joint turned a quarter turn, the way that stays nearer
    the middle of that joint's range."""
    lo, hi = cfg.robot.min_position[6], cfg.robot.max_position[6]
    turns = [v for v in (q[6] + math.pi / 2, q[6] - math.pi / 2) if lo <= v <= hi]
    return [*q[:6], min(turns, key=lambda v: abs(v - (lo + hi) / 2))]


def quarter_turn(cfg: CellConfig) -> Any:
    """The TCP where it is, turned 90 degrees about the tool axis (to centre an upright
    pellet): the last joint alone, whose axis the TCP lies on. (A straight-line move of the
    TCP turning as far took 2.9 s under the angular limits; this takes under a second.)"""

    def fn(bb: Any) -> list[dict[str, Any]]:
        q = [float(v) for v in board.ROBOT_STATE.read(bb)["q"]]
        return [{"joints": quarter_turn_joints(cfg, q)}]

    return fn


def centre_upright(cfg: CellConfig, skip: Condition | None = None) -> py_trees.behaviour.Behaviour:
    """Close, open, turn a quarter, close again: the fingers centre the pellet both ways.

    One parallel grip centres a pellet only across the fingers; the pedestal's detection
    can be a few mm off along them, too much for a pocket or a pipe. `skip` (default: the
    pellet is held lying) succeeds where no centring is needed.
    """
    force = cfg.robot.gripper_default_force
    if skip is None:
        skip = Condition("Lying", lambda bb: not board.HELD.read(bb).upright, reads=(board.HELD,))
    return py_trees.composites.Selector(
        "CentreIfUpright",
        memory=True,
        children=[
            skip,
            py_trees.composites.Sequence(
                "Centre",
                memory=True,
                children=[
                    Gripper("OpenToTurn", "open", width=release_width(cfg)),
                    Moves("QuarterTurn", quarter_turn(cfg), reads=(board.ROBOT_STATE,)),
                    Gripper("CloseCentred", "close", force=force, expect_holding=True),
                ],
            ),
        ],
    )


def standing_grip(cfg: CellConfig, x: float, y: float) -> tuple[Grasp, HeldPellet]:
    """The grasp of a pellet standing on the pedestal at (x, y), and how it is then held."""
    (cx, cy), top = _pedestal(cfg)
    grasp = Grasp.down(x, y, top + cfg.pellet.length - STANDING_GRIP_DOWN, base_yaw(cfg, cx, cy))
    return grasp, HeldPellet(upright=True, inclination=math.pi / 2)


def decide_regrasp(cfg: CellConfig) -> Any:
    """From the pedestal detections: grip upright (standing) or as it lies (lying)."""
    (cx, cy), top = _pedestal(cfg)
    d = cfg.pellet.diameter

    def fn(bb: Any) -> str | None:
        dets = [
            p
            for p in board.DETECTIONS.get(bb, [])
            if np.hypot(p.position[0] - cx, p.position[1] - cy) < PEDESTAL_GATE
        ]
        if not dets:
            return "changeover_lost: no pellet seen on the change-over pedestal"
        p = min(dets, key=lambda q: np.hypot(q.position[0] - cx, q.position[1] - cy))
        x, y = p.position[:2]
        if p.state == "standing":
            grasp, held = standing_grip(cfg, x, y)
        else:
            grasp = Grasp.down(x, y, top + d / 2, p.yaw or 0.0)
            held = HeldPellet(upright=False)
        board.REGRASP.write(bb, grasp)
        board.HELD.write(bb, held)
        board.CENTRED.write(bb, held.upright)  # `centre_upright` follows
        return None

    return fn


def blind_open_width(cfg: CellConfig) -> float:
    """How far the fingers open to let go on the pedestal: wide enough for the blind grip
    that follows to come down round a pellet standing up to BLIND_REACH off along them."""
    return cfg.pellet.diameter * (1 + cfg.pellet.tolerance) + 2 * BLIND_REACH


def blind_grip_yaw(cfg: CellConfig) -> float:
    """TCP yaw (its x axis, along the pads) of the grip of a pellet stood up on the pedestal.

    The pads lie along the set-down's closing axis (its TCP y: horizontal, across the
    tool, at the transport yaw less a quarter turn), so the fingers close along the tool
    direction, the way the pellet stands off the centre. Of the two such yaws, the one a
    quarter turn less: from the retreat the arm reaches it in the time a free turn took
    (1.19 s against 1.18 s in the sim; the other one 1.68 s).
    """
    yaw = math.radians(cfg.tree.changeover_tool_yaw_deg) - math.pi / 2
    return math.atan2(math.sin(yaw), math.cos(yaw))


def blind_grasp(cfg: CellConfig) -> Grasp:
    """The grip of a pellet stood up on the pedestal where the TCP let it go, closing
    along the tool direction of the set-down (`blind_grip_yaw`)."""
    grasp, _ = standing_grip(cfg, *_pedestal(cfg)[0])
    return Grasp.down(grasp.x, grasp.y, grasp.z, blind_grip_yaw(cfg))


def stood_up(cfg: CellConfig) -> Any:
    """The pellet let go standing is where the TCP let it go: grip it there, as standing
    (to be centred both ways, `CENTRED`, if it was let go leaning)."""
    _, held = standing_grip(cfg, *_pedestal(cfg)[0])
    grasp = blind_grasp(cfg)

    def fn(bb: Any) -> str | None:
        board.CENTRED.write(bb, sets_down_on_contact(board.HELD.read(bb)))
        board.REGRASP.write(bb, grasp)
        board.HELD.write(bb, held)
        return None

    return fn


class GripIfStanding(Gripper):
    """A close at a standing pellet's top: one pellet's width across says it stands; nothing,
    or wider, is an answer too.

    A pellet that fell over lies below the fingers: they close on nothing. One that fell
    leaning on the pedestal's side is caught across its slope, wider than it is across (32
    mm for a 19 mm pellet tipped 72 degrees, in the sim), and carried so it jams at the pipe.
    """

    def __init__(self, name: str, cfg: CellConfig) -> None:
        super().__init__(name, "close", force=cfg.robot.gripper_default_force,
                         expect_holding=True, max_width=one_pellet_width(cfg))

    def reports(self, failure: Failure) -> bool:
        """Not standing: the look that follows finds how it lies."""
        return failure.code not in ("grasp_failed", "crowded_grasp")


def grip_blind(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Grip a pellet stood up where it was let go, without a look (a slant one laid flat: no).

    A sleeping pellet is let go level and stands where the TCP let it go, off only along
    the tool; the grip's closing centres it that way. A slant one is let go leaning by
    the error of its inclination's estimate (10 degrees in a bench run) and rights itself
    on its foot, its top going sideways as far (4.6 mm along the set-down's closing axis
    there): the blind grip held it 4 mm off along its pads, 6.5 mm by the pipe, and its
    insertion jammed. So one let go leaning is centred both ways before it is carried.
    """
    t = make_targets(cfg)
    return py_trees.composites.Sequence("GripWhereLetGo", memory=True, children=[
        Condition("StoodUp", lambda bb: not lays_down(board.HELD.read(bb)), reads=(board.HELD,)),
        Compute("AsStanding", stood_up(cfg), reads=(board.HELD,),
                writes=(board.REGRASP, board.HELD, board.CENTRED)),
        Moves("RegraspStanding", t["regrasp_standing"], reads=(board.REGRASP,)),
        GripIfStanding("CloseOnStanding", cfg),
        centre_upright(cfg, Condition("LetGoLevel", lambda bb: not board.CENTRED.get(bb, False),
                                      reads=(board.CENTRED,))),
    ])


def look_and_grip(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Look at the pedestal and grip the pellet as it is seen: upright (centred) or lying."""
    t = make_targets(cfg)
    force = cfg.robot.gripper_default_force
    top = Stations.from_config(cfg).pedestal.top_z
    return py_trees.composites.Sequence("LookAndGrip", memory=True, children=[
        Gripper("OpenToLook", "open", width=release_width(cfg)),
        Moves("LookAtPedestal", t["look"]),
        Capture("CapturePedestal", view="changeover"),
        Detect("DetectPedestal", plane_z=top),
        Compute(
            "DecideRegrasp",
            decide_regrasp(cfg),
            reads=(board.DETECTIONS,),
            writes=(board.REGRASP, board.HELD, board.CENTRED),
        ),
        Moves("Regrasp", t["regrasp"], reads=(board.REGRASP, board.HELD)),
        Gripper("CloseOnPedestal", "close", force=force, expect_holding=True),
        centre_upright(cfg),
    ])


def _upright(bb: Any) -> str | None:
    held = board.HELD.read(bb)
    return (
        None
        if held.upright
        else "changeover_lying: the pellet lay down on the pedestal; trying again"
    )


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """ChangeOver: skipped for pellets already held upright."""
    t = make_targets(cfg)
    attempt = py_trees.composites.Sequence(
        "ChangeOverAttempt",
        memory=True,
        children=[
            # a try again sets down what the fingers hold: after a grip that closed on
            # nothing there is none (the pellet fell off the pedestal, or was not where
            # the look saw it), and the failure that said so stands
            Condition("InHand", lambda bb: board.HOLDING.get(bb, True), reads=(board.HOLDING,)),
            Moves("ToPedestal", t["to_pedestal"], reads=(board.HELD,)),
            Moves("SetDownOnContact", t["set_down"], reads=(board.HELD,)),
            Gripper("Release", "open", width=blind_open_width(cfg)),
            Moves("Retreat", t["retreat"], reads=(board.HELD,)),
            py_trees.composites.Selector("Regrip", memory=True, children=[
                grip_blind(cfg),
                look_and_grip(cfg),
            ]),
            Moves("LiftFromPedestal", t["lift"], reads=(board.REGRASP, board.HELD)),
            Compute("HeldUpright", _upright, reads=(board.HELD,)),
            Emit("ChangeoverEvent", "changeover", lambda bb: {"upright": True}),
        ],
    )
    def marked(changed_over: bool) -> Compute:
        return Compute("ChangedOver" if changed_over else "PickedUpright",
                       lambda bb: board.CHANGED_OVER.write(bb, changed_over),
                       writes=(board.CHANGED_OVER,))

    return py_trees.composites.Selector(
        "ChangeOver",
        memory=True,
        children=[
            py_trees.composites.Sequence("AlreadyUprightHeld", memory=True, children=[
                Condition(
                    "AlreadyUpright",
                    lambda bb: board.HELD.read(bb).upright,
                    reads=(board.HELD,),
                ),
                marked(False),
            ]),
            py_trees.composites.Sequence("StoodUp", memory=True, children=[
                py_trees.decorators.Retry("ChangeOverRetry", attempt, ATTEMPTS),
                marked(True),
            ]),
        ],
    )
