"""Into the pipe without a jam: a guarded descent, re-centred on contact, or taken out.

A pipe's bore is 2 mm wider than a nominal pellet (0.6 mm a side for one 4 % larger),
and its rim has no chamfer. A pellet whose foot lands on the rim does not slide off it:
pushed on by a stiff arm it turns in the fingers (17-19 degrees for an aim 4-6 mm off,
in the sim), and let go it leans over the rim or wedges across the bore, half in. So the
descent into the pipe is a guarded motion (robot/move's `stop_force`): the arm stops
where the force on the tool, from its joint torques, first passes STOP_FORCE — on the
rim, before the pellet has turned (under 1 degree). Held still there, the arm's static
wrench says where the pellet touches: the push is the rim's and the moment about the TCP
is that push times its arm, so the contact point sits `lever` below the TCP at (-(m_y +
lever f_x) / f_z, (m_x - lever f_y) / f_z). The pipe's centre lies the other way (with
no push up, the pellet's side leans on the rim's edge, and the way the rim pushes it is
the way to go). Peg-in-hole practice, then: back off the rim, move RECENTRE_STEP away
from the contact (where the push at rest is under GUIDING_PUSH, too weak to guide, to
the next point of a spiral round the first aim), and go down again, guarded, at most
ATTEMPTS times in all (a search begun at the aims kept, below, begins again at the opening
after RESTART_AT). A stop with the foot already ENTERED into the bore is the pellet
rubbing the wall on its way in: the bore guides it, and it goes on down to depth under a
looser guard (IN_BORE_FORCE), which only a pellet wedged across the bore trips. The aim
that went in is kept: the cell's aim errs the same way from one pipe to the next, so each
insertion starts from the mean of the aims that went in before (`AIMS`), and most go in at
the first descent. It errs one way for a pellet stood up on the change-over pedestal,
another for one centred there both ways (its pads a quarter turn round) and another for
one picked upright, so each kind keeps its own (`provenance`): a pellet held upright
creeps along the pads while the arm carries it (in the sim, 2.3-2.6 mm on the way from
the pedestal to the plate, the same way every time, from a blind grip of one yaw; the
fingers hold it across), and the hole's close look errs a few tenths of a millimetre the
way the light falls. (Centred slant pellets started from the blind grips' mean, 2.6-4.4
mm off the way their own pads did not creep, and two of a bench run's jammed.) A pellet
that still does not go in is never let go half in: it is lifted out still held, the
insertion fails `jammed` (an error event, and the report says so), the pipe is the last
to be tried again, and the next cycle sets the pellet down in the pick area to be picked
again (`trees/setdown.py`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import py_trees
from py_trees.blackboard import Client

from cell.config import CellConfig
from trees import board
from trees.bus_action import Failure, Reply, Request
from trees.common import (
    APPROACH_DZ,
    SAFE_Z,
    STANDING_GRIP_DOWN,
    Compute,
    Condition,
    base_yaw,
    blended,
    down,
)
from trees.loop import RetryOnCode, failed_with
from trees.motion import Moves

logger = logging.getLogger(__name__)

INSERT_DEPTH = 0.012  # m of the pellet inside the pipe when it is let go
INSERT_SPEED = 0.5  # the last 2 cm: slow at the pipe (jerk-limited: about 0.05 m/s at most)
INSERT_SLOW = 0.02  # m of the way down at INSERT_SPEED: from 8 mm over the pipe into it
# N: the descent's guard. A moving arm's estimate of the force on its tool strays up to
# 6 N (unmodelled dynamics); a foot landing on the rim pushes 20-70 N within a step
STOP_FORCE = 10.0
BACK_OFF = 0.003  # m up off the rim after a contact, before moving over
RECENTRE_STEP = 0.0015  # m: each re-centring moves the pellet this far from where it touched
MAX_OFFSET = 0.006  # m: the search stays this near the opening seen
ATTEMPTS = 10  # guarded descents into one pipe, the first one included
MIN_PUSH = 2.0  # N: a static push up weaker than this tells no contact point
# N: a static push weaker than this is no guide (on the bench, steps from such pushes
# wandered off, 4-6 mm from the aim): the search goes round the first aim instead
GUIDING_PUSH = 2.0
SPIRAL_STEP = 0.0008  # m: the k-th point round the first aim is this times sqrt(k) off it
MIN_SIDE = 0.5  # N: a static push sideways weaker than this tells no direction either
# m: a foot this far inside the bore when the guard stops it is in: the bore guides it
ENTERED = 0.003
IN_BORE_FORCE = 30.0  # N: the guard of the rest of the way down once it is in
RESTART_AT = 5  # contacts from a kept aim before the search starts again at the opening
RESTART_OFF = 0.001  # m: ... when that aim is this far from the opening
GOLDEN = math.pi * (3.0 - math.sqrt(5.0))  # rad: the spiral's turn from one point to the next

HoleFn = Callable[[Client], list[float]]  # the opening [x, y, z] aimed at

OFFSET: board.Key[list[float]] = board.Key("/place/insert_offset")  # [dx, dy] from the opening
CONTACTS: board.Key[list[dict[str, Any]]] = board.Key("/place/insert_contacts")  # this pipe's
# offsets that went in, by how the pellet came (`provenance`)
AIMS: board.Key[dict[str, list[list[float]]]] = board.Key("/place/insert_aims")


def provenance(bb: Client) -> str:
    """How the pellet in hand came: `changed_over` (stood up on the pedestal and gripped
    blind), `centred` (stood up and centred both ways: its pads a quarter turn from a blind
    grip's) or `picked`."""
    if not board.CHANGED_OVER.get(bb, False):
        return "picked"
    return "centred" if board.CENTRED.get(bb, False) else "changed_over"


def grip_to_foot(cfg: CellConfig) -> float:
    """How far below the TCP the foot of an upright held pellet is (m)."""
    return cfg.pellet.length - STANDING_GRIP_DOWN


def contact_point(wrench: Sequence[float], lever: float) -> tuple[float, float] | None:
    """Where (x, y from the TCP axis, m) a held pellet touches, from the static wrench at
    the TCP; None when the push is too weak to tell (or pulls)."""
    fx, fy, fz, mx, my, _ = (float(v) for v in wrench)
    if fz < MIN_PUSH:
        return None
    return -(my + lever * fx) / fz, (mx - lever * fy) / fz


def spiral_point(centre: Sequence[float], k: int) -> list[float]:
    """The k-th point (k >= 1) of a golden-angle spiral round `centre`: points spread
    evenly over a disc of radius SPIRAL_STEP * sqrt(k)."""
    r = SPIRAL_STEP * math.sqrt(k)
    return [centre[0] + r * math.cos(k * GOLDEN), centre[1] + r * math.sin(k * GOLDEN)]


def next_offset(offset: Sequence[float], wrench: Sequence[float] | None, lever: float,
                attempt: int) -> list[float]:
    """The re-centred aim: RECENTRE_STEP away from the contact, within MAX_OFFSET.

    With no push up, the step goes the way the rim pushes the pellet's side; with no
    push at all, along a golden-angle spiral (the attempt-th turn), so that no two tries
    go the same way.
    """
    point = contact_point(wrench, lever) if wrench is not None else None
    if point is not None and math.hypot(*point) > 1e-4:
        away = math.atan2(-point[1], -point[0])
    elif wrench is not None and math.hypot(wrench[0], wrench[1]) >= MIN_SIDE:
        # no push up: the pellet's side leans on the rim's edge, which pushes it sideways,
        # towards the bore
        away = math.atan2(wrench[1], wrench[0])
    else:
        away = attempt * GOLDEN
    dx = offset[0] + RECENTRE_STEP * math.cos(away)
    dy = offset[1] + RECENTRE_STEP * math.sin(away)
    r = math.hypot(dx, dy)
    if r > MAX_OFFSET:
        dx, dy = dx * MAX_OFFSET / r, dy * MAX_OFFSET / r
    return [dx, dy]


def search_aim(offsets: Sequence[Sequence[float]], wrench: Sequence[float] | None,
               lever: float) -> list[float]:
    """The next aim of a search whose descents, aimed at `offsets`, all met the rim, the
    last with the static `wrench`.

    Re-centred from the wrench where it guides (GUIDING_PUSH), else the next point of a
    spiral round the search's centre. The centre is the first aim, the kept aims' mean;
    after RESTART_AT contacts from a mean further than RESTART_OFF from the opening, the
    search starts again at the opening (and spirals round it): one pellet held 3 mm off
    the other way pulls the mean of two aims 1.5 mm wrong, and a bench run's next pellet,
    searched 10 times round that mean, jammed.
    """
    k = len(offsets)
    restarts = math.hypot(*offsets[0]) > RESTART_OFF
    if restarts and k == RESTART_AT:
        return [0.0, 0.0]
    if wrench is not None and math.hypot(*wrench[:3]) >= GUIDING_PUSH:
        return next_offset(offsets[-1], wrench, lever, k)
    if restarts and k > RESTART_AT:
        return spiral_point([0.0, 0.0], k - RESTART_AT)
    return spiral_point(offsets[0], k)


def start_aim(aims: Sequence[Sequence[float]]) -> list[float]:
    """Where an insertion aims first, off the opening seen: the mean of the aims that went
    in (none yet: the opening itself)."""
    if not aims:
        return [0.0, 0.0]
    return [sum(a[0] for a in aims) / len(aims), sum(a[1] for a in aims) / len(aims)]


class GuardedInsert(Moves):
    """Down into the pipe with robot/move's guard; a contact fails it `contact` (expected:
    no error event) with the next aim written, for `RetryOnCode` to try again.

    The first descent is the whole way from transit, fast to over the pipe and slowly in,
    one motion; after a contact it backs off the rim, moves over to the new aim and goes
    down again. Each contact is an `insert.contact` event.
    """

    def __init__(self, name: str, cfg: CellConfig, hole: HoleFn,
                 reads: Sequence[board.KeyLike] = ()) -> None:
        self.cfg = cfg
        self.hole = hole
        super().__init__(name, self._targets, (*reads, OFFSET, CONTACTS, AIMS,
                                                board.CHANGED_OVER, board.CENTRED))
        board.register(self.bb, (), (OFFSET, CONTACTS, AIMS))
        self._in_bore = False  # this descent's foot is in the bore: on to depth

    def first_request(self) -> Request | None:
        self._in_bore = False
        return super().first_request()

    def _depth(self) -> float:
        """The TCP height of the insertion's end (the foot INSERT_DEPTH into the pipe)."""
        return self.hole(self.bb)[2] - INSERT_DEPTH + grip_to_foot(self.cfg)

    def _targets(self, bb: Client) -> list[dict[str, Any]]:
        x, y, top = self.hole(bb)
        ox, oy = OFFSET.get(bb, [0.0, 0.0])
        ax, ay = x + ox, y + oy
        yaw = base_yaw(self.cfg, x, y)
        z = self._depth()
        contacts = CONTACTS.get(bb, [])
        slow = down(ax, ay, z, yaw, linear=True, speed=INSERT_SPEED, free_yaw=True)
        if not contacts:  # fast down to just over the pipe, then slowly in: no stop
            return blended(
                {**down(ax, ay, z + APPROACH_DZ, yaw, free_yaw=True), "stop_force": STOP_FORCE},
                down(ax, ay, z + INSERT_SLOW, yaw, linear=True, free_yaw=True),
                slow,
            )
        cx, cy, cz = contacts[-1]["tcp"][:3]
        # off the rim, the foot out of the bore if it was in
        over = max(cz, top + grip_to_foot(self.cfg)) + BACK_OFF
        return [
            down(cx, cy, over, yaw, linear=True, free_yaw=True),  # off the rim, unguarded
            # over at the slow speed too: a quick sidestep's jolt reads as a push
            *blended({**down(ax, ay, over, yaw, linear=True, speed=INSERT_SPEED, free_yaw=True),
                      "stop_force": STOP_FORCE}, slow),
        ]

    def on_reply(self, reply: Reply) -> Request | None:
        nxt = super().on_reply(reply)
        body = reply.body or {}
        contact = body.get("contact")
        if contact is None:
            if nxt is None:  # down at depth untouched: this aim went in
                aims = dict(AIMS.get(self.bb, {}))
                kind = provenance(self.bb)
                aims[kind] = [*aims.get(kind, []), list(OFFSET.get(self.bb, [0.0, 0.0]))]
                AIMS.write(self.bb, aims)
            return nxt
        x, y, top = self.hole(self.bb)
        tcp = list(contact["tcp"])
        static = (body.get("state") or {}).get("tcp_wrench")
        contacts = CONTACTS.get(self.bb, [])
        offset = OFFSET.get(self.bb, [0.0, 0.0])
        lever = grip_to_foot(self.cfg)
        # the foot's height where it stopped, over the pipe's opening (0: on the rim)
        foot_over_rim = tcp[2] - lever - top
        if foot_over_rim < -ENTERED and not self._in_bore:
            # in the bore, rubbing its wall: the bore guides it the rest of the way
            self._in_bore = True
            if self.ctx is not None:
                self.ctx.emit("insert.contact", hole=[x, y, top], attempt=len(contacts),
                              offset=[round(v, 5) for v in offset],
                              foot_over_rim=round(foot_over_rim, 4), wrench=static,
                              trip_wrench=contact.get("wrench"), in_bore=True)
            yaw = base_yaw(self.cfg, x, y)
            self._queue = [{**down(tcp[0], tcp[1], self._depth(), yaw, linear=True,
                                   speed=INSERT_SPEED, free_yaw=True),
                            "stop_force": IN_BORE_FORCE}]
            return self._next()
        contacts = [*contacts, {"tcp": tcp, "wrench": static, "offset": offset}]
        CONTACTS.write(self.bb, contacts)
        aim = search_aim([c["offset"] for c in contacts], static, lever)
        OFFSET.write(self.bb, aim)
        if self.ctx is not None:
            self.ctx.emit("insert.contact", hole=[x, y, top], attempt=len(contacts),
                          offset=[round(v, 5) for v in offset],
                          foot_over_rim=round(foot_over_rim, 4), wrench=static,
                          trip_wrench=contact.get("wrench"),
                          next_offset=[round(v, 5) for v in aim])
        raise Failure("contact", f"the pellet touched {1000 * foot_over_rim:+.1f} mm from the "
                                 f"rim at {1000 * math.hypot(*offset):.1f} mm off the opening")

    def reports(self, failure: Failure) -> bool:
        """A contact is the search's business: only other failures are errors to report."""
        return failure.code != "contact"


def _fresh(bb: Client) -> str | None:
    OFFSET.write(bb, start_aim(AIMS.get(bb, {}).get(provenance(bb), [])))
    CONTACTS.write(bb, [])
    return None


def _jammed(on_jam: Callable[[Client], None]) -> Callable[[Client], str | None]:
    def fn(bb: Client) -> str | None:
        on_jam(bb)
        tries = len(CONTACTS.get(bb, []))
        return (f"jammed: the pellet did not go in after {tries} guarded descents: taken "
                "out still held, to be set down and picked again")

    return fn


def guarded_insertion(cfg: CellConfig, hole: HoleFn, on_jam: Callable[[Client], None],
                      reads: Sequence[board.KeyLike] = (),
                      jam_writes: Sequence[board.KeyLike] = ()) -> py_trees.behaviour.Behaviour:
    """The pellet in hand down into the opening `hole(bb)`: in, or lifted out `jammed`.

    `on_jam(bb)` records the jam (the placement's memory of its pipes: `jam_writes`).
    """
    insert = GuardedInsert("Insert", cfg, hole, reads)

    def out(bb: Client) -> list[dict[str, Any]]:
        contacts = CONTACTS.get(bb, [])
        x, y, z = contacts[-1]["tcp"][:3] if contacts else hole(bb)
        return [down(x, y, SAFE_Z, base_yaw(cfg, x, y), linear=True, free_yaw=True)]

    return py_trees.composites.Sequence("GuardedInsertion", memory=True, children=[
        Compute("FreshInsertion", _fresh, reads=(AIMS, board.CHANGED_OVER, board.CENTRED),
                writes=(OFFSET, CONTACTS)),
        py_trees.composites.Selector("InOrTakenOut", memory=True, children=[
            RetryOnCode("UntilItGoesIn", insert, code="contact", attempts=ATTEMPTS),
            py_trees.composites.Sequence("TakeOut", memory=True, children=[
                # only a search that ran out: any other failure is the cycle's to retry
                Condition("SearchRanOut", lambda bb: failed_with(bb, "contact"),
                          reads=(board.ERROR,)),
                Moves("LiftOut", out, reads=(*reads, CONTACTS)),
                Compute("InsertJammed", _jammed(on_jam), reads=(CONTACTS, *reads),
                        writes=tuple(jam_writes)),
            ]),
        ]),
    ])
