"""Plan: which pellet next and how (Algorithm 3), from one look at the pick area.

The planner (`cell.planning.policy`) is a pure function of the detections; what it needs
to remember between looks (which pellet is which, failed picks, pushes) is the
controller's `Tracks`. The stage is a sequence of small steps:

    TrackPellets → RunPlanner → one of: MarkClear | TakePick | Nudge | MarkStuck

A nudge moves a clutter in which every pellet is blocked (the paper's case 5) apart
before the cell gives up on it: the pellet whose push into free space frees the most
others is pushed (`cell.planning.nudge`), then the cell looks again. Where no pellet can
be pushed safely, or no such push frees one, the clutter is stirred instead (one blocked
pellet swept towards the tray centre). At most `MAX_NUDGES` in a row, or one for each
pellet left where more are left (`nudge_limit`): after that the pellets left are truly
stuck and reported skipped, with the reason.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import py_trees
from py_trees.common import Status
from scipy.spatial.transform import Rotation

from cell.bus.messages import Grasp, HeldPellet, Pellet, PickPlan, Waypoint
from cell.config import CellConfig
from cell.geometry import fold_yaw
from cell.planning import evaluate_all, policy
from cell.planning.model import PlanParams
from cell.planning.nudge import plan_nudge
from trees import board
from trees.common import Stage
from trees.tracks import VIEW_NAMES, Tracks, view_index

logger = logging.getLogger(__name__)

MAX_NUDGES = 4
NUDGE_BEHIND = 0.04  # m: a nudge comes down this far behind the pellet (rim side)
NUDGE_PAST = 0.03  # m: and sweeps this far past it towards the centre
RIM_KEEP = 0.015  # m: nudge points stay this far inside the tray's rim

LOOK: board.Key[list[Pellet]] = board.Key("/plan/look")  # the pick-area pellets of the look
LOOK_IDS: board.Key[list[int]] = board.Key("/plan/look_ids")  # their track ids
CANDIDATE: board.Key[PickPlan | None] = board.Key("/plan/candidate")  # the planner's choice
REASONS: board.Key[list[str]] = board.Key("/plan/reasons")  # why the others are not picked
# the candidate is doubtful and a side look is left this cycle: look from there first
SIDE_LOOK: board.Key[bool] = board.Key("/plan/side_look")


def in_pick_area(cfg: CellConfig, pellet: Pellet) -> bool:
    """A detection inside the tray (others are stations or the table)."""
    half = cfg.layout.pick_area_size / 2
    x, y = pellet.position[:2]
    return abs(x) < half and abs(y) < half


def held_from(pellet: Pellet, grasp_yaw: float, shift: float = 0.0) -> HeldPellet:
    """How the pellet sits in the gripper once closed: upright, or lying with a tilt (and
    gripped `shift` from its centre towards its raised end)."""
    if pellet.state == "standing":
        return HeldPellet(upright=True, inclination=math.pi / 2)
    incl = pellet.inclination if pellet.state == "slant" else 0.0
    rise = pellet.rise_yaw
    sign = 1.0 if rise is None or math.cos(rise - grasp_yaw) >= 0 else -1.0
    return HeldPellet(upright=False, inclination=incl, sign=sign,
                      sign_known=pellet.state != "slant" or rise is not None,
                      shift=shift if rise is not None else 0.0)


def tracks_of(bb: py_trees.blackboard.Client) -> Tracks:
    """The run's tracks (made on first use)."""
    tracks = board.TRACKS.get(bb, None)
    if tracks is None:
        tracks = Tracks()
        board.TRACKS.write(bb, tracks)
    return tracks


def out_of_play(bb: py_trees.blackboard.Client) -> str | None:
    """A pellet let go over its pipe or pocket leaves the pick area for good, seated or not
    (a `Compute` step)."""
    tracks_of(bb).placed()
    return None


class TrackPellets(Stage):
    """The look's pick-area pellets, matched to the tracks; emits `perceived` and `lost`."""

    reads = (board.DETECTIONS, board.LOOK_PICKS, board.VIEW)
    writes = (LOOK, LOOK_IDS, board.TRACKS, board.CLEAR, board.STUCK)

    def run(self) -> Status:
        seen = board.DETECTIONS.get(self.bb, [])
        look = [p for p in seen if in_pick_area(self.cfg, p)]
        logger.info("plan: %d detections, %d in the pick area", len(seen), len(look))
        fresh = board.LOOK_PICKS.get(self.bb, 0) == 0
        view = view_index(board.VIEW.get(self.bb, ""))
        ids, lost = tracks_of(self.bb).observe(look, fresh=fresh, view=view)
        LOOK.write(self.bb, look)
        LOOK_IDS.write(self.bb, ids)
        board.CLEAR.write(self.bb, False)
        board.STUCK.write(self.bb, False)
        self.emit("perceived", pellets=[p.model_dump(mode="json") for p in look], tracks=ids,
                  kept=not fresh, view=VIEW_NAMES[view])
        for track in lost:
            self.emit("lost", track=track, detail="no longer seen in the pick area")
        return Status.SUCCESS


class RunPlanner(Stage):
    """Algorithm 3 and the pick policy over the look: the candidate pick and the reasons."""

    reads = (LOOK, LOOK_IDS)
    writes = (board.TRACKS, CANDIDATE, REASONS, SIDE_LOOK)

    def __init__(self, name: str, cfg: CellConfig) -> None:
        super().__init__(name, cfg)
        self.params = PlanParams.from_config(cfg)

    def run(self) -> Status:
        look, ids = LOOK.read(self.bb), LOOK_IDS.read(self.bb)
        tracks = tracks_of(self.bb)
        for track in tracks.readmit(ids, self.cfg.tree.retries):
            self.emit("readmitted", track=track,
                      detail="given up where it lay; moved since, it gets one pick more")
        failed = tracks.failed_picks(ids)
        exclude = set(tracks.given_up(ids, self.cfg.tree.retries))
        doubtful = tracks.doubtful(ids, look) if self.cfg.tree.confirm_clustered else set()
        try:
            plan, reasons = policy.plan_next_pick(look, self.params, failed=failed,
                                                  exclude=exclude, doubtful=doubtful)
        except ValueError as exc:
            return self.fail("bad_detections", str(exc))
        if plan is not None:
            plan = plan.model_copy(update={"target": look[plan.index], "track": ids[plan.index],
                                           "doubtful": plan.index in doubtful})
            if failed.get(plan.index, 0) % 2:
                # the last pick of this pellet failed: come in with the wrist turned half a
                # turn (the same grasp for a symmetric gripper, another arm configuration)
                plan = plan.model_copy(update={"grasp": plan.grasp.turned_half()})
        CANDIDATE.write(self.bb, plan)
        REASONS.write(self.bb, reasons)
        SIDE_LOOK.write(self.bb, False)
        return Status.SUCCESS


def nearer_turn(grasp: Grasp, tcp: list[float] | None) -> Grasp:
    """Of the grasp and its half turn (the same grasp, the gripper is symmetric), the one
    whose yaw is within a quarter turn of the tool's now (`tcp` of robot/state, if known).

    From a station the arm comes to the pellet without the view between, turning the
    wrist on the way; the nearer yaw keeps that turn short and the last joint in reach.
    """
    if tcp is None or len(tcp) != 7:
        return grasp
    R = Rotation.from_quat(tcp[3:7]).as_matrix()
    now = math.atan2(R[1, 0], R[0, 0])
    turn = (grasp.yaw - now + math.pi) % (2 * math.pi) - math.pi
    return grasp.turned_half() if abs(turn) > math.pi / 2 else grasp


def look_target(bb: py_trees.blackboard.Client, plan: PickPlan) -> Pellet:
    """The pellet a plan picks, as the look saw it."""
    return plan.target if plan.target is not None else LOOK.read(bb)[plan.index]


class MarkClear(Stage):
    """Nothing in the pick area: the job is done."""

    reads = (LOOK,)
    writes = (board.CLEAR,)

    def run(self) -> Status:
        if LOOK.read(self.bb):
            return Status.FAILURE
        board.CLEAR.write(self.bb, True)
        self.feedback_message = "pick area clear"
        self.emit("clear")
        return Status.SUCCESS


class WantSideLook(Stage):
    """The candidate is doubtful and this plan's look came before the last side look of a
    cycle (`tree.side_looks`): SUCCESS, and the cycle looks from the next side view and
    plans again before any pick (trees/look.py)."""

    reads = (CANDIDATE, board.VIEW)
    writes = (SIDE_LOOK,)

    def run(self) -> Status:
        plan = CANDIDATE.read(self.bb)
        view = view_index(board.VIEW.get(self.bb, ""))
        if plan is None or not plan.doubtful or view >= self.cfg.tree.side_looks:
            return Status.FAILURE
        SIDE_LOOK.write(self.bb, True)
        self.feedback_message = f"track {plan.track} is doubtful: a look from the side first"
        return Status.SUCCESS


class TakePick(Stage):
    """The candidate becomes the plan; a pellet with pushed hurdles may look again first."""

    reads = (CANDIDATE, LOOK, board.LOOK_PICKS, board.ROBOT_STATE)
    writes = (board.TRACKS, board.PICK, board.HELD, board.NUDGES)

    def run(self) -> Status:
        plan = CANDIDATE.read(self.bb)
        if plan is None:
            return Status.FAILURE
        if board.LOOK_PICKS.get(self.bb, 0) > 0:  # the arm comes from a station, not the view
            tcp = board.ROBOT_STATE.get(self.bb, {}).get("tcp")
            plan = plan.model_copy(update={"grasp": nearer_turn(plan.grasp, tcp)})
        target = look_target(self.bb, plan)
        tracks = tracks_of(self.bb)
        track = tracks.get(plan.track)
        # push hurdles aside and look again before picking (`tree.looks_after_push` times),
        # then push and pick in one go (the paper's way); a slant pellet leans on others:
        # pushing them moves it, so it always gets one look
        looks = self.cfg.tree.looks_after_push
        if plan.state == "slant":
            looks = max(looks, 1)
        pushed = track.pushes if track else 0
        plan = plan.model_copy(update={"push_only": bool(plan.path) and pushed < looks})
        board.PICK.write(self.bb, plan)
        board.HELD.write(self.bb, held_from(target, plan.grasp.yaw, plan.grip_shift))
        board.NUDGES.write(self.bb, 0)
        self.feedback_message = f"{plan.state} pellet, case {plan.case}"
        if plan.push_only:
            self.feedback_message += ": push first, then look again"
            return Status.SUCCESS
        tracks.start(plan.track)
        t = target
        self.emit("pick.started", track=plan.track, state=t.state, case=plan.case,
                  position=t.position, yaw=t.yaw, inclination=t.inclination,
                  pushes=len(plan.hurdles), hurdles=plan.hurdles, reason=plan.reason,
                  plan=plan.model_dump(mode="json", exclude={"target"}))
        return Status.SUCCESS


class Nudge(Stage):
    """Every pellet left is blocked: plan a push-only sweep that moves them apart (bounded)."""

    reads = (LOOK, LOOK_IDS, REASONS, board.NUDGES)
    writes = (board.TRACKS, board.PICK, board.NUDGES)

    def __init__(self, name: str, cfg: CellConfig) -> None:
        super().__init__(name, cfg)
        self.params = PlanParams.from_config(cfg)

    def run(self) -> Status:
        attempt = board.NUDGES.get(self.bb, 0) + 1
        look, ids = LOOK.read(self.bb), LOOK_IDS.read(self.bb)
        limit = nudge_limit(look)
        if attempt > limit:
            return Status.FAILURE
        board.NUDGES.write(self.bb, attempt)
        observations = policy.observations_from(look)
        given_up = set(tracks_of(self.bb).given_up(ids, self.cfg.tree.retries))
        apart = plan_nudge(observations, evaluate_all(observations, self.params), self.params,
                           exclude=given_up)
        # a push apart that frees none by the model gives way to the stir towards the
        # centre, which comes down on the rim side: pellets boxed in by the rim have no room
        # there for a safe push (seed 3 of the e2e pool test: 4 such pushes, 3 left stuck,
        # where the stir had cleared them)
        if apart is not None and apart.frees:
            z = self.cfg.planning.push_height
            plan = PickPlan(index=-1, case="nudge", push_only=True, push_z=z,
                            reason=apart.reason(ids),
                            grasp=Grasp.down(*apart.end, z, fold_yaw(apart.pusher_yaw)),
                            path=[Waypoint(section=-1, x=apart.start[0], y=apart.start[1])])
            extra = {"method": "apart", "pellet": ids[apart.index],
                     "carried": [ids[i] for i in apart.carried],
                     "frees": [ids[i] for i in apart.frees], "reason": apart.reason(ids)}
        else:
            plan = nudge_plan(self.cfg, look, attempt)
            why = ("no pellet can be pushed into free space" if apart is None
                   else "no push into free space frees a pellet")
            extra = {"method": "stir", "reason": f"{why}: a sweep towards the tray centre"}
        board.PICK.write(self.bb, plan)
        self.feedback_message = f"all blocked: nudge {attempt}/{limit}, then look again"
        logger.info("nudge %d/%d: %s", attempt, limit, extra["reason"])
        self.emit("nudge", attempt=attempt, path=[[w.x, w.y] for w in plan.path],
                  reasons=REASONS.read(self.bb), end=[plan.grasp.x, plan.grasp.y], **extra)
        return Status.SUCCESS


class MarkStuck(Stage):
    """Only pellets that cannot be picked are left (case 5): report them and stop."""

    reads = (LOOK, LOOK_IDS, REASONS, board.NUDGES)
    writes = (board.TRACKS, board.STUCK, board.STUCK_REASONS)

    def run(self) -> Status:
        look, reasons = LOOK.read(self.bb), REASONS.read(self.bb)
        nudges = board.NUDGES.get(self.bb, 0)
        why = (f"{nudges} nudges in a row left none of them pickable" if nudges
               else "none of them can be picked")
        ids = LOOK_IDS.read(self.bb)
        given_up = [ids[i] for i in tracks_of(self.bb).given_up(ids, self.cfg.tree.retries)]
        board.STUCK.write(self.bb, True)
        board.STUCK_REASONS.write(self.bb, reasons)
        self.feedback_message = f"{len(look)} pellets left, none can be picked (case 5)"
        self.emit("stuck", left=len(look), reasons=reasons, given_up=given_up, why=why,
                  nudges=nudges)
        return Status.SUCCESS


class MarkFull(Stage):
    """The placement has no room left: a normal end; the pellets left are reported skipped."""

    writes = (board.FULL,)

    def run(self) -> Status:
        board.FULL.write(self.bb, True)
        self.feedback_message = "placement full: the pellets left stay in the pick area"
        self.emit("full", detail="placement full")
        return Status.SUCCESS


def nudge_limit(pellets: list[Pellet]) -> int:
    """Nudges in a row before the pellets left are stuck: `MAX_NUDGES`, or one for each
    pellet left where more are left, so that the stir (`nudge_plan`) has come to each.

    Dense seed 2 ended stuck with 11 pellets along the rim after 4 nudges; the fifth
    pellet out, a sleeping one alone 19 mm from the rim, had no room for the fingers and
    was never stirred off the rim.
    """
    return max(MAX_NUDGES, len(pellets))


def nudge_plan(cfg: CellConfig, pellets: list[Pellet], attempt: int) -> PickPlan:
    """A sweep that pushes one blocked pellet towards the tray centre (push only, no pick).

    Attempt k takes the k-th pellet counted from the one farthest from the centre (the
    rim is what boxes pellets in), comes down `NUDGE_BEHIND` behind it on its outer side
    (kept inside the tray) and sweeps `NUDGE_PAST` past it towards the centre, pushing it
    and what lies before it away from the rim. A pellet at the centre is swept in a
    direction that turns with each attempt.
    """
    xy = sorted((np.array(p.position[:2], dtype=float) for p in pellets),
                key=lambda q: -float(np.linalg.norm(q)))
    target = xy[(attempt - 1) % len(xy)]
    r = float(np.linalg.norm(target))
    u = -target / r if r > 0.02 else np.array([math.cos(attempt * 2.1), math.sin(attempt * 2.1)])
    half = cfg.layout.pick_area_size / 2 - RIM_KEEP
    start = np.clip(target - u * NUDGE_BEHIND, -half, half)
    end = np.clip(target + u * NUDGE_PAST, -half, half)
    yaw = math.atan2(u[1], u[0])  # the fingers side by side across the sweep
    z = cfg.planning.push_height
    return PickPlan(index=-1, case="nudge", push_only=True, push_z=z, reason="nudge",
                    grasp=Grasp.down(float(end[0]), float(end[1]), z, fold_yaw(yaw)),
                    path=[Waypoint(section=-1, x=float(start[0]), y=float(start[1]))])


class Verify(Stage):
    """The gripper let go of the pellet: count it placed (its track leaves play)."""

    reads = (board.HOLDING,)
    writes = (board.TRACKS, board.PLACED,)

    def run(self) -> Status:
        if board.HOLDING.get(self.bb, False):
            return self.fail("still_holding", "the gripper did not let go")
        board.PLACED.write(self.bb, board.PLACED.get(self.bb, 0) + 1)
        tracks_of(self.bb).placed()
        return Status.SUCCESS


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """Plan: track, plan, then clear, a pick, a nudge, or stuck."""
    return py_trees.composites.Sequence("Plan", memory=True, children=[
        TrackPellets("TrackPellets", cfg),
        RunPlanner("RunPlanner", cfg),
        py_trees.composites.Selector("Decide", memory=True, children=[
            MarkClear("MarkClear", cfg),
            # a doubtful candidate: a look from the side view and a plan again come first
            *([WantSideLook("WantSideLook", cfg)] if cfg.tree.confirm_clustered else []),
            TakePick("TakePick", cfg),
            Nudge("Nudge", cfg),
            MarkStuck("MarkStuck", cfg),
        ]),
    ])
