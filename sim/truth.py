"""Ground truth of the pellets: state, inclination, location, contacts (tests, benchmarks)."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pybullet as p

from cell.pellet import SLANT_MIN_DEG

logger = logging.getLogger(__name__)

SIM_TRUTH = "sim/truth"  # the key (under cell/<id>/) the sim driver peer serves this on

STANDING_MIN_DEG = 70.0  # axis at least this far above the table: standing
SLEEPING_MAX_DEG = SLANT_MIN_DEG  # axis at most this far above the table: sleeping
TOUCH_DIST = 0.0008  # m: closer than this counts as touching
GRIP_DIST = 0.001  # m to a finger link counts as contact
LIFT_MIN = 0.005  # m above the table for a one-finger grasp


def axis_of(quat: Sequence[float]) -> np.ndarray:
    """The cylinder axis (local z) of a pellet in the world."""
    return np.array(p.getMatrixFromQuaternion(list(quat))).reshape(3, 3)[:, 2]


def inclination(quat: Sequence[float]) -> float:
    """Angle of the pellet axis above the table plane, in [0, pi/2] rad."""
    return float(math.asin(min(1.0, abs(float(axis_of(quat)[2])))))


def state_of(incl: float) -> str:
    """Standing, sleeping or slant from the inclination."""
    deg = math.degrees(incl)
    if deg >= STANDING_MIN_DEG:
        return "standing"
    if deg <= SLEEPING_MAX_DEG:
        return "sleeping"
    return "slant"


def _in_box(pos: Sequence[float], centre: Sequence[float], size: Sequence[float],
            tol: float = 0.0) -> bool:
    return abs(pos[0] - centre[0]) <= size[0] / 2 + tol and \
        abs(pos[1] - centre[1]) <= size[1] / 2 + tol


def locate(pos: Sequence[float], layout: dict[str, Any], length: float) -> tuple[str, int | None]:
    """Station a pellet centre lies at (without the gripper case) and its slot, if any."""
    if pos[2] < -0.05:
        return "floor", None
    holes = layout["holes"]
    for k, c in enumerate(holes["holes"]):
        if math.hypot(pos[0] - c[0], pos[1] - c[1]) <= holes["inner_diameter"] / 2 and \
                holes["bottom_z"] - 0.005 <= pos[2] <= c[2] + length / 2:
            return "hole", k
    grid = layout["grid"]
    for k, c in enumerate(grid["slots"]):
        if _in_box(pos, c, [grid["slot_size"]] * 2, 0.002) and pos[2] <= c[2] + length * 0.75:
            return "grid", k
    b = layout["bin"]
    if _in_box(pos, b["center"], b["inner_size"]) and pos[2] <= b["wall_height"] + length:
        # inside the walls, or on a pile of pellets in the bin
        return "bin", None
    ch = layout["changeover"]
    if _in_box(pos, ch["center"], ch["size"]) and pos[2] <= ch["top_z"] + length * 0.75:
        return "changeover", None
    pa = layout["pick_area"]
    if _in_box(pos, pa["center"], pa["size"]) and pos[2] <= length:
        return "pick_area", None
    return "table", None


def touching(client: int, bodies: Sequence[int]) -> list[list[int]]:
    """For each pellet (by index), the indices of the pellets it touches."""
    n = len(bodies)
    boxes = [p.getAABB(b, physicsClientId=client) for b in bodies]
    out: list[list[int]] = [[] for _ in range(n)]
    for i in range(n):
        lo_i, hi_i = boxes[i]
        for j in range(i + 1, n):
            lo_j, hi_j = boxes[j]
            if any(lo_i[k] > hi_j[k] + TOUCH_DIST or lo_j[k] > hi_i[k] + TOUCH_DIST
                   for k in range(3)):
                continue
            if p.getClosestPoints(bodies[i], bodies[j], TOUCH_DIST, physicsClientId=client):
                out[i].append(j)
                out[j].append(i)
    return out


def clusters_of(neighbours: Sequence[Sequence[int]]) -> list[list[int]]:
    """Connected groups (size >= 2) of touching pellets, each sorted, by smallest id."""
    seen: set[int] = set()
    groups: list[list[int]] = []
    for start in range(len(neighbours)):
        if start in seen or not neighbours[start]:
            continue
        stack, group = [start], []
        seen.add(start)
        while stack:
            i = stack.pop()
            group.append(i)
            for j in neighbours[i]:
                if j not in seen:
                    seen.add(j)
                    stack.append(j)
        groups.append(sorted(group))
    return groups


def in_gripper(client: int, body: int, diameter: float, robot: int, fingers: Sequence[int],
               others: Sequence[int]) -> bool:
    """Held: finger contacts on opposite sides, or a one-side contact while lifted and free."""
    pts = [pt[5] for f in fingers for pt in
           p.getClosestPoints(body, robot, GRIP_DIST, linkIndexB=f, physicsClientId=client)]
    if not pts:
        return False
    spread = max(float(np.linalg.norm(np.subtract(a, b))) for a in pts for b in pts)
    if spread >= 0.7 * diameter:
        return True
    lo, _ = p.getAABB(body, physicsClientId=client)
    if lo[2] <= LIFT_MIN:
        return False
    return not any(p.getClosestPoints(body, o, GRIP_DIST, physicsClientId=client)
                   for o in others if o != body)


def truth_records(
    client: int, bodies: Sequence[int], sizes: Sequence[tuple[float, float]],
    layout: dict[str, Any],
    robot: int | None = None, fingers: Sequence[int] = (), others: Sequence[int] = (),
) -> list[dict[str, Any]]:
    """One ground-truth dict per pellet, in id order."""
    neigh = touching(client, bodies)
    out: list[dict[str, Any]] = []
    for i, body in enumerate(bodies):
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
        incl = inclination(quat)
        diameter, length = sizes[i]
        loc, slot = locate(pos, layout, length)
        if robot is not None and fingers and in_gripper(client, body, diameter, robot, fingers,
                                                        list(bodies) + list(others)):
            loc, slot = "gripper", None
        rec: dict[str, Any] = {
            "id": i, "body": body, "position": [float(v) for v in pos],
            "quat": [float(v) for v in quat], "state": state_of(incl), "inclination": incl,
            "location": loc, "touching": neigh[i],
        }
        if slot is not None:
            rec["slot"] = slot
        out.append(rec)
    return out
