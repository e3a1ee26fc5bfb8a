"""Plan: choose the next pellet and its path (Algorithm 3) from the detections; end a cycle."""

from __future__ import annotations

import logging
import math
from typing import Any

import py_trees
from py_trees.common import Access, Status

from cell.config import CellConfig
from cell.geometry import fold_yaw
from cell.planning import policy
from cell.planning.model import PlanParams
from trees.common import get

logger = logging.getLogger(__name__)

PUSHES_BEFORE_PICK = 2


def in_pick_area(cfg: CellConfig, det: dict[str, Any]) -> bool:
    """A detection inside the tray (others are stations or the table)."""
    half = cfg.sim.layout.pick_area_size / 2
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
        if not dets:
            self.bb.set("/cell/clear", True)
            self.feedback_message = "pick area clear"
            if self.ctx:
                self.ctx.emit("clear")
            return Status.SUCCESS
        try:
            plan, reasons = policy.plan_next_pick(dets, self.params)
        except ValueError as exc:
            self.bb.set("/errors/code", "bad_detections")
            self.bb.set("/errors/message", str(exc))
            self.bb.set("/errors/stage", self.name)
            return Status.FAILURE
        if plan is None:
            self.bb.set("/cell/stuck", True)
            self.bb.set("/cell/stuck_reasons", reasons)
            self.feedback_message = f"{len(dets)} pellets left, none can be picked (case 5)"
            if self.ctx:
                self.ctx.emit("stuck", left=len(dets), reasons=reasons)
            return Status.SUCCESS
        pick = plan_dict(plan, dets)
        pick["track"] = ids[pick["index"]]
        # push hurdles aside and look again before picking; after two pushes for the
        # same pellet, push and pick in one go (the paper's way)
        pushed = self.ctx.tracker.pushes_of(pick["track"]) if self.ctx and self.ctx.tracker else 0
        pick["push_only"] = bool(pick["path"]) and pushed < PUSHES_BEFORE_PICK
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
                pushes=len(pick["pushes"]),
                reason=pick.get("reason", ""),
            )
        return Status.SUCCESS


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
