"""Plan: choose the next pellet and its path (Algorithm 3) from the detections; end a cycle."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import py_trees
from py_trees.common import Access, Status

from cell.config import CellConfig
from cell.geometry import fold_yaw
from cell.planning import policy
from cell.planning.model import PlanParams
from trees.common import get

logger = logging.getLogger(__name__)

MAX_NUDGES = 4
NUDGE_Z = 0.012  # m: TCP height of a nudge (fingertips 4 mm above the table)


def in_pick_area(cfg: CellConfig, det: dict[str, Any]) -> bool:
    """A detection inside the tray (others are stations or the table)."""
    half = cfg.layout.pick_area_size / 2
    x, y = det["position"][:2]
    return abs(x) < half and abs(y) < half


def held_from(det: dict[str, Any], grasp_yaw: float) -> dict[str, Any]:
    """How the pellet sits in the gripper once closed: upright, or lying with a tilt."""
    if det["state"] == "standing":
        return {"upright": True, "incl": math.pi / 2, "sign": 1.0}
    incl = float(det.get("inclination", 0.0)) if det["state"] == "slant" else 0.0
    rise = det.get("rise_yaw")
    sign = 1.0 if rise is None or math.cos(float(rise) - grasp_yaw) >= 0 else -1.0
    return {"upright": False, "incl": incl, "sign": sign}


class PlanPick(py_trees.behaviour.Behaviour):
    """Writes /plan/pick (target, case, grasp, path) or sets /cell/clear or /cell/stuck."""

    def __init__(self, name: str, cfg: CellConfig) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.params = PlanParams.from_config(cfg)
        self.ctx: Any = None
        self.bb = self.attach_blackboard_client(name=name)
        self.bb.register_key("/perception/detections", access=Access.READ)
        for key in (
            "/plan/pick",
            "/plan/held",
            "/cell/clear",
            "/cell/stuck",
            "/cell/stuck_reasons",
            "/errors/code",
            "/errors/message",
            "/errors/stage",
        ):
            self.bb.register_key(key, access=Access.WRITE)
        self.bb.set("/cell/clear", False)
        self.bb.set("/cell/stuck", False)
        self.nudges = 0

    def setup(self, **kwargs: Any) -> None:
        """Keep the context (events, tracker)."""
        self.ctx = kwargs.get("context")

    def update(self) -> Status:
        """Plan once per cycle."""
        seen = get(self.bb, "/perception/detections", [])
        dets = [d for d in seen if in_pick_area(self.cfg, d)]
        logger.info("plan: %d detections, %d in the pick area", len(seen), len(dets))
        ids = (
            self.ctx.tracker.observe(dets)
            if self.ctx and self.ctx.tracker
            else list(range(len(dets)))
        )
        if self.ctx:
            self.ctx.emit("perceived", pellets=dets, tracks=ids)
        if not dets:
            self.bb.set("/cell/clear", True)
            self.feedback_message = "pick area clear"
            if self.ctx:
                self.ctx.emit("clear")
            return Status.SUCCESS
        tracks = self.ctx.tracker.tracks if self.ctx and self.ctx.tracker else []
        failed = {i: tracks[t].failed_picks for i, t in enumerate(ids) if 0 <= t < len(tracks)}
        # a pellet whose picks failed `tree.retries` times is given up (it still occupies)
        exclude = {i for i, n in failed.items() if n >= self.cfg.tree.retries}
        try:
            plan, reasons = policy.plan_next_pick(dets, self.params, failed=failed,
                                                  exclude=exclude)
        except ValueError as exc:
            self.bb.set("/errors/code", "bad_detections")
            self.bb.set("/errors/message", str(exc))
            self.bb.set("/errors/stage", self.name)
            return Status.FAILURE
        if plan is None and self.nudges < MAX_NUDGES:
            # every pellet left is blocked (case 5) or waits for one that is: stir the
            # clutter once towards the tray centre and look again before giving up
            self.nudges += 1
            nudge = nudge_plan(self.cfg, dets, self.nudges)
            self.bb.set("/plan/pick", nudge)
            self.feedback_message = (
                f"all blocked: nudge {self.nudges}/{MAX_NUDGES}, then look again"
            )
            if self.ctx:
                self.ctx.emit("nudge", attempt=self.nudges, path=nudge["path"], reasons=reasons)
            return Status.SUCCESS
        if plan is None:
            self.bb.set("/cell/stuck", True)
            self.bb.set("/cell/stuck_reasons", reasons)
            self.feedback_message = f"{len(dets)} pellets left, none can be picked (case 5)"
            if self.ctx:
                self.ctx.emit("stuck", left=len(dets), reasons=reasons)
            return Status.SUCCESS
        self.nudges = 0
        pick = plan_dict(plan, dets)
        pick["track"] = ids[pick["index"]]
        if failed.get(pick["index"], 0) % 2:
            # the last pick of this pellet failed: come in with the wrist turned half a turn
            # (the same grasp for a symmetric gripper, another arm configuration)
            g = pick["grasp"]
            g["yaw"] = g["yaw"] + math.pi if g["yaw"] <= 0 else g["yaw"] - math.pi
        # push hurdles aside and look again before picking (`tree.looks_after_push` times),
        # then push and pick in one go (the paper's way)
        pushed = self.ctx.tracker.pushes_of(pick["track"]) if self.ctx and self.ctx.tracker else 0
        # a slant pellet leans on others: pushing them moves it, so look again first
        looks = self.cfg.tree.looks_after_push
        if pick["target"]["state"] == "slant":
            looks = max(looks, 1)
        pick["push_only"] = bool(pick["path"]) and pushed < looks
        target = pick["target"]
        yaw = pick["grasp"]["yaw"]
        self.bb.set("/plan/pick", pick)
        self.bb.set("/plan/held", held_from(target, yaw))
        self.feedback_message = f"{target['state']} pellet, case {pick['case']}"
        if pick["push_only"]:
            self.feedback_message += ": push first, then look again"
            return Status.SUCCESS
        if self.ctx:
            self.ctx.emit(
                "pick.started",
                track=ids[pick["index"]],
                state=target["state"],
                case=pick["case"],
                position=target["position"],
                yaw=target.get("yaw"),
                inclination=target.get("inclination"),
                pushes=len(pick["pushes"]),
                reason=pick.get("reason", ""),
            )
        return Status.SUCCESS


def nudge_plan(cfg: CellConfig, dets: list[dict[str, Any]], attempt: int) -> dict[str, Any]:
    """A sweep that pushes one blocked pellet towards the tray centre (push only, no pick).

    Attempt k takes the k-th pellet counted from the one farthest from the centre (the
    rim is what boxes pellets in), comes down 40 mm behind it on its outer side (kept
    inside the tray) and sweeps 30 mm past it towards the centre, pushing it and what
    lies before it away from the rim. A pellet at the centre is swept in a direction
    that turns with each attempt.
    """
    xy = sorted((np.array(d["position"][:2], dtype=float) for d in dets),
                key=lambda q: -float(np.linalg.norm(q)))
    target = xy[(attempt - 1) % len(xy)]
    r = float(np.linalg.norm(target))
    u = -target / r if r > 0.02 else np.array([math.cos(attempt * 2.1), math.sin(attempt * 2.1)])
    half = cfg.layout.pick_area_size / 2 - 0.015
    start = np.clip(target - u * 0.04, -half, half)
    end = np.clip(target + u * 0.03, -half, half)
    yaw = math.atan2(u[1], u[0])  # the fingers side by side across the sweep
    return {
        "index": -1,
        "target": None,
        "case": "nudge",
        "track": None,
        "push_only": True,
        "grasp": {"x": float(end[0]), "y": float(end[1]), "z": NUDGE_Z, "yaw": fold_yaw(yaw)},
        "path": [[float(start[0]), float(start[1])]],
        "pushes": [],
        "reason": "nudge",
    }


def plan_dict(plan: Any, dets: list[dict[str, Any]]) -> dict[str, Any]:
    """The planner's PickPlan as the blackboard dict the stages read.

    The planner gives the fingers' closing direction; the TCP's x axis (the yaw of
    `cell.geometry.tool_down`) is a quarter turn from it, folded to keep the wrist near 0.
    """
    d = plan.to_json()
    index = int(d["index"])
    g = d["grasp"]
    yaw = fold_yaw(float(g["closing_yaw"]) - math.pi / 2)
    grasp = {"x": float(g["x"]), "y": float(g["y"]), "z": float(g["z"]), "yaw": yaw}
    path = [[float(w["xy"][0]), float(w["xy"][1])] for w in d.get("path", [])]
    return {
        "index": index,
        "target": dets[index],
        "case": d["case"],
        "grasp": grasp,
        "path": path,
        "pushes": list(d.get("hurdles", [])),
        "reason": d.get("reason", ""),
    }


def finish_cycle(bb: Any) -> str | None:
    """Verify: the gripper let go of the pellet; count it placed."""
    if get(bb, "/robot/holding"):
        return "still_holding: the gripper did not let go"
    bb.set("/cell/placed", int(get(bb, "/cell/placed", 0)) + 1)
    return None
