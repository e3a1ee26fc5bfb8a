"""Look once, pick several: a look stays good for the pellets no motion has touched since.

A pellet on the table moves only when something touches it. A pick that pushed no hurdle
(its fingers came down and travelled through free sections only), of a pellet that
touched no other (not in a cluster) and leaned on none (not slant), leaves every other
pellet where the look saw it; and a placement works away from the pick area. So the
rest of that look is still what a new look would show, and the next cycle can plan from
it without going back to the view pose, capturing and waiting for perception: about a
second and a half of every such cycle.

`tree.picks_per_look` bounds how many picks one look serves (1: look before every pick,
the paper's way). Anything else — a push, a nudge, a failed stage, a retry, a look that
would be empty (only a new look may say the tray is clear) — ends the kept look, and the
next cycle looks again.

A second view, for the pellets of a cluster (`tree.confirm_clustered`): in a dense tray
the cluster search explains a blob of touching pellets in ways that change with the
viewpoint, and a wrong explanation (a slant pellet where two lie crossed) sends the
fingers down on nothing. When the next pick's target is doubtful (`Tracks.doubtful`: no
look from another view saw it alike), the cycle looks again from the side view, 3 cm
away along +x, and plans again from that look; the planner then takes a confirmed pellet
where it has one. Where the target is doubtful still (the two views disagreed on it), a
look from the second side view (3 cm along +y) decides, and the plan is made again; the
doubtful one is picked only when nothing else is left. At most `tree.side_looks` side
looks per cycle: each costs a short move, a capture and perception (about a second on a
dense tray), a wrong pick a whole cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import py_trees
from py_trees.common import Status

from cell.bus.messages import Pellet, PickPlan
from cell.config import CellConfig
from trees import board
from trees.common import Condition, Emit, Stage, pick_view
from trees.motion import Moves
from trees.perceive import Capture, Detect
from trees.plan import CANDIDATE, LOOK, SIDE_LOOK
from trees.tracks import PICK_VIEW, SIDE_AXES, SIDE_VIEW, VIEW_NAMES


@dataclass(frozen=True)
class KeptLook:
    """The pick-area pellets of a look that no motion has touched since, and its picks."""

    pellets: list[Pellet]
    picks: int


KEPT: board.Key[KeptLook | None] = board.Key("/perception/kept")  # for the next cycle


def untouched_by(plan: PickPlan) -> bool:
    """Whether the pick of this plan left every other pellet where the look saw it."""
    target = plan.target
    return (target is not None and not plan.hurdles and not plan.is_nudge
            and not target.in_cluster and target.state != "slant")


def kept_after(plan: PickPlan, look: list[Pellet], picks: int, limit: int) -> KeptLook | None:
    """The look for the next cycle after this pick was placed, or None: look again."""
    rest = [p for i, p in enumerate(look) if i != plan.index]
    if not untouched_by(plan) or picks >= limit or not rest:
        return None
    return KeptLook(rest, picks)


class UseKeptLook(Stage):
    """The last look still holds: its pellets are the detections (else FAILURE: look)."""

    writes = (KEPT, board.LOOK_PICKS, board.DETECTIONS)

    def run(self) -> Status:
        kept = KEPT.get(self.bb, None)
        KEPT.write(self.bb, None)  # one cycle only: a failure on the way means a new look
        if kept is None:
            board.LOOK_PICKS.write(self.bb, 0)
            return Status.FAILURE
        board.DETECTIONS.write(self.bb, kept.pellets)
        board.LOOK_PICKS.write(self.bb, kept.picks)
        self.feedback_message = f"the last look, after {kept.picks} picks"
        self.emit("look.kept", picks=kept.picks, pellets=len(kept.pellets))
        return Status.SUCCESS


class KeepLook(Stage):
    """After a placed pellet: keep the look for the next cycle if the pick touched no other."""

    reads = (board.PICK, LOOK, board.LOOK_PICKS)
    writes = (KEPT,)

    def run(self) -> Status:
        picks = board.LOOK_PICKS.get(self.bb, 0) + 1
        kept = kept_after(board.PICK.read(self.bb), LOOK.read(self.bb), picks,
                          self.cfg.tree.picks_per_look)
        KEPT.write(self.bb, kept)
        return Status.SUCCESS


class ForgetKeptLook(Stage):
    """The look that follows is a new one: no kept look, and no picks served by it.

    A side look after a kept one is a new capture: it is a sighting (it confirms, it
    counts tracks missing), and the arm comes to the pick from the view, not a station.
    """

    writes = (KEPT, board.LOOK_PICKS)

    def run(self) -> Status:
        KEPT.write(self.bb, None)
        board.LOOK_PICKS.write(self.bb, 0)
        return Status.SUCCESS


def fresh_look(cfg: CellConfig, view: int = PICK_VIEW) -> py_trees.behaviour.Behaviour:
    """To the pick view (or a side view, `trees.tracks.VIEW_NAMES`), a capture and
    perception."""
    side = SIDE_AXES.get(view, (0.0, 0.0))
    return py_trees.composites.Sequence("LookAgain", memory=True, children=[
        Moves("ToPickView" if view == PICK_VIEW else "ToSideView",
              lambda bb: [pick_view(cfg, side)]),
        Capture("Capture", view=VIEW_NAMES[view]),
        Detect("Detect"),
    ])


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The look of a cycle: the kept one, or the pick view, a capture and perception."""
    return py_trees.composites.Selector("Look", memory=True, children=[
        UseKeptLook("UseKeptLook", cfg),
        fresh_look(cfg),
    ])


def confirm(cfg: CellConfig, plan: Callable[[], py_trees.behaviour.Behaviour],
            view: int = SIDE_VIEW) -> py_trees.behaviour.Behaviour:
    """After the plan: a doubtful target first gets a look from the side `view` and a new
    `plan()`; still doubtful, one from the next side view, up to `tree.side_looks` (see the
    module docstring)."""
    def why(bb: py_trees.blackboard.Client) -> dict[str, object]:
        p = CANDIDATE.read(bb)
        return {"track": None if p is None else p.track,
                "state": None if p is None else p.state, "view": VIEW_NAMES[view]}

    again = [confirm(cfg, plan, view + 1)] if view < cfg.tree.side_looks else []
    suffix = "" if view == SIDE_VIEW else "Again"
    look_and_plan = py_trees.composites.Sequence(f"LookFromTheSide{suffix}", memory=True,
                                                 children=[
        Emit("SayWhy", "look.side", why, reads=(CANDIDATE,)),
        ForgetKeptLook("NewLook", cfg),
        fresh_look(cfg, view),
        plan(),
        *again,
    ])
    return py_trees.composites.Selector(f"ConfirmedOrLookFromTheSide{suffix}", memory=True,
                                        children=[
        Condition("NothingToConfirm", lambda bb: not SIDE_LOOK.get(bb, False),
                  reads=(SIDE_LOOK,)),
        look_and_plan,
    ])
