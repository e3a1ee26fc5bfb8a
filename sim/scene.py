"""Seeded single-layer pellet clutter: standing, sleeping and slant pellets, alone or clustered."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p

from cell.config import CellConfig

logger = logging.getLogger(__name__)

STATES = ("standing", "sleeping", "slant")
SPAWN_LIFT = 0.002  # m above the resting height
CONTACT_GAP = 0.0005  # m between intentionally touching pellets at spawn
ISOLATION_GAP = 0.008  # m between isolated pellets and anything else
SLANT_TILT_DEG = (35.0, 50.0)

# (position, quat, diameter, length) -> body
PelletFactory = Callable[[list[float], list[float], float, float], int]


@dataclass
class PelletPlan:
    """What one pellet should become: its state and true size."""

    state: str
    diameter: float
    length: float


def axis_quat(yaw: float, tilt: float) -> list[float]:
    """Quaternion turning the cylinder axis (local z) to azimuth yaw, elevation tilt."""
    return list(p.getQuaternionFromEuler([0.0, math.pi / 2 - tilt, yaw]))


def plan_pellets(cfg: CellConfig, rng: np.random.Generator, count: int) -> list[PelletPlan]:
    """Draw each pellet's state (by the mix weights) and size (uniform spread)."""
    mix = cfg.sim.mix
    w = np.array([mix.standing, mix.sleeping, mix.slant], float)
    states = rng.choice(3, size=count, p=w / w.sum())
    spread = cfg.sim.size_spread
    out = []
    for s in states:
        kd, kl = 1 + rng.uniform(-spread, spread, size=2)
        out.append(PelletPlan(STATES[int(s)], cfg.pellet.diameter * kd, cfg.pellet.length * kl))
    return out


def plan_clusters(
    plans: list[PelletPlan], rng: np.random.Generator, fraction: float
) -> tuple[list[list[int]], list[int]]:
    """Group pellets into clusters of 2-4 (first = base) and the isolated rest.

    Every slant pellet needs a sleeping base to lean on; a slant without one becomes sleeping.
    """
    order = [int(i) for i in rng.permutation(len(plans))]
    slants = [i for i in order if plans[i].state == "slant"]
    bases = [i for i in order if plans[i].state == "sleeping"]
    others = [i for i in order if plans[i].state != "slant"]
    clusters: list[list[int]] = []
    while slants:
        if not bases:
            for i in slants:
                plans[i].state = "sleeping"
                others.append(i)
            break
        base = bases.pop()
        others.remove(base)
        take = 2 if len(slants) >= 2 and rng.random() < 0.3 else 1
        clusters.append([base] + [slants.pop() for _ in range(take)])
    target = round(fraction * len(plans))
    clustered = sum(len(c) for c in clusters)
    while clustered < target and len(others) >= 2:
        size = min(int(rng.integers(2, 5)), len(others), max(2, target - clustered))
        clusters.append([others.pop() for _ in range(size)])
        clustered += size
    for c in clusters:  # top small clusters up to a random size of 2-4
        want = int(rng.integers(2, 5))
        while len(c) < want and others and clustered < target:
            c.append(others.pop())
            clustered += 1
    return clusters, others


class SceneBuilder:
    """Places planned pellets by rejection sampling against every body already there."""

    def __init__(
        self, client: int, cfg: CellConfig, rng: np.random.Generator, create: PelletFactory,
        obstacles: Sequence[int],
    ) -> None:
        self.client = client
        self.rng = rng
        self.create = create
        self.half = cfg.layout.pick_area_size / 2
        self.obstacles = list(obstacles)
        self.bodies: list[int] = []

    # -- geometry helpers ------------------------------------------------------------------
    def _pose(self, plan: PelletPlan, xy: Sequence[float] | np.ndarray, yaw: float,
              tilt: float | None = None) -> tuple[list[float], list[float]]:
        r, half_l = plan.diameter / 2, plan.length / 2
        if plan.state == "standing":
            return [xy[0], xy[1], half_l + SPAWN_LIFT], axis_quat(yaw, math.pi / 2)
        if plan.state == "sleeping" or tilt is None:
            return [xy[0], xy[1], r + SPAWN_LIFT], axis_quat(yaw, 0.0)
        z = r * math.cos(tilt) + half_l * math.sin(tilt) + CONTACT_GAP
        return [xy[0], xy[1], z], axis_quat(yaw, tilt)

    def _gap(self, body: int, other: int, limit: float) -> float:
        pts = p.getClosestPoints(body, other, limit, physicsClientId=self.client)
        return min((pt[8] for pt in pts), default=limit)

    def _inside(self, body: int, margin: float) -> bool:
        lo, hi = p.getAABB(body, physicsClientId=self.client)
        h = self.half - margin
        return bool(-h <= lo[0] and hi[0] <= h and -h <= lo[1] and hi[1] <= h)

    def _clear(self, body: int, gap: float, allowed: Sequence[int] = ()) -> bool:
        """True when body keeps `gap` from everything except `allowed` (which it may touch)."""
        for other in self.bodies + self.obstacles:
            if other == body:
                continue
            if other in allowed:
                if self._gap(body, other, 0.01) < 0.0:
                    return False
            elif self._gap(body, other, gap + 0.001) < gap:
                return False
        return True

    def _move(self, body: int, pos: Sequence[float], quat: Sequence[float]) -> None:
        p.resetBasePositionAndOrientation(body, list(pos), list(quat), physicsClientId=self.client)

    def _remove(self, body: int) -> None:
        p.removeBody(body, physicsClientId=self.client)

    # -- placement -------------------------------------------------------------------------
    def place_isolated(self, plan: PelletPlan, gap: float = ISOLATION_GAP,
                       attempts: int = 150) -> int | None:
        """Sample a free pose keeping `gap` from every body; None when none found."""
        body: int | None = None
        margin = 0.002
        for _ in range(attempts):
            xy = self.rng.uniform(-self.half, self.half, size=2)
            pos, quat = self._pose(plan, xy, float(self.rng.uniform(0, math.pi)))
            if body is None:
                body = self.create(pos, quat, plan.diameter, plan.length)
            else:
                self._move(body, pos, quat)
            if self._inside(body, margin) and self._clear(body, gap):
                self.bodies.append(body)
                return body
        if body is not None:
            self._remove(body)
        return None

    def _slide_to(self, body: int, anchor: int, start: np.ndarray, direction: np.ndarray,
                  quat: list[float], z: float) -> bool:
        """Move body along direction from start until it nearly touches anchor."""
        lo, hi = 0.0, 0.12
        self._move(body, [*(start + direction * hi), z], quat)
        if self._gap(body, anchor, 1.0) < CONTACT_GAP:
            return False
        for _ in range(22):
            mid = (lo + hi) / 2
            self._move(body, [*(start + direction * mid), z], quat)
            if self._gap(body, anchor, 1.0) < CONTACT_GAP:
                lo = mid
            else:
                hi = mid
        self._move(body, [*(start + direction * hi), z], quat)
        return True

    def place_cluster(self, members: list[int], plans: list[PelletPlan]) -> dict[int, int]:
        """Place a cluster (first = base) of touching pellets; returns member -> body placed."""
        base = members[0]
        body = self.place_isolated(plans[base], gap=ISOLATION_GAP + 0.01, attempts=200)
        if body is None:
            return {}
        placed = {base: body}
        for m in members[1:]:
            b = self._attach(plans[m], placed[base], list(placed.values()))
            if b is not None:
                placed[m] = b
        return placed

    def _attach(self, plan: PelletPlan, base: int, cluster: list[int],
                attempts: int = 40) -> int | None:
        """Put a pellet touching one member of the cluster (a slant leans on the base)."""
        body: int | None = None
        for _ in range(attempts):
            if plan.state == "slant":
                anchor = base
                pos_a, quat_a = p.getBasePositionAndOrientation(anchor, physicsClientId=self.client)
                axis = np.array(p.getMatrixFromQuaternion(quat_a)).reshape(3, 3)[:, 2]
                yaw = math.atan2(axis[1], axis[0]) + math.pi / 2
                yaw += float(self.rng.uniform(-0.6, 0.6)) + (math.pi if self.rng.random() < 0.5
                                                             else 0.0)
                tilt = math.radians(float(self.rng.uniform(*SLANT_TILT_DEG)))
            else:
                anchor = cluster[int(self.rng.integers(len(cluster)))]
                pos_a, _ = p.getBasePositionAndOrientation(anchor, physicsClientId=self.client)
                yaw, tilt = float(self.rng.uniform(-math.pi, math.pi)), 0.0
            # the slant rises towards its base; others come from any side
            heading = yaw if plan.state == "slant" else float(self.rng.uniform(-math.pi, math.pi))
            toward = np.array([math.cos(heading), math.sin(heading)])
            pos, quat = self._pose(plan, [0.0, 0.0], yaw, tilt if plan.state == "slant" else None)
            if body is None:
                body = self.create(pos, quat, plan.diameter, plan.length)
            start = np.asarray(pos_a[:2])
            if not self._slide_to(body, anchor, start, -toward, quat, pos[2]):
                continue
            if self._inside(body, 0.002) and self._clear(body, ISOLATION_GAP / 2, cluster):
                self.bodies.append(body)
                return body
        if body is not None:
            self._remove(body)
        return None

    def place_touching(self, plan: PelletPlan, attempts: int = 200) -> int | None:
        """Slide the pellet against a random pellet already there, from a random side.

        A crowded tray has no free spot left for a rejection sample, but it has room in
        the gaps beside the pellets: the pellet comes in along the table until it nearly
        touches its anchor, and keeps `CONTACT_GAP` from everything else.
        """
        if not self.bodies:
            return None
        body: int | None = None
        for _ in range(attempts):
            anchor = self.bodies[int(self.rng.integers(len(self.bodies)))]
            pos_a, _ = p.getBasePositionAndOrientation(anchor, physicsClientId=self.client)
            heading = float(self.rng.uniform(-math.pi, math.pi))
            toward = np.array([math.cos(heading), math.sin(heading)])
            pos, quat = self._pose(plan, [0.0, 0.0], float(self.rng.uniform(0, math.pi)))
            if body is None:
                body = self.create(pos, quat, plan.diameter, plan.length)
            if not self._slide_to(body, anchor, np.asarray(pos_a[:2]), toward, quat, pos[2]):
                continue
            if self._inside(body, 0.002) and self._clear(body, CONTACT_GAP, [anchor]):
                self.bodies.append(body)
                return body
        if body is not None:
            self._remove(body)
        return None

    def drop_anywhere(self, plan: PelletPlan, level: int) -> int:
        """Last resort for crowded scenes: drop the pellet from above (may form a second layer)."""
        xy = self.rng.uniform(-self.half * 0.8, self.half * 0.8, size=2)
        pos, quat = self._pose(plan, xy, float(self.rng.uniform(0, math.pi)))
        pos[2] += 0.05 + 0.03 * level
        body = self.create(pos, quat, plan.diameter, plan.length)
        self.bodies.append(body)
        return body


def spawn_pellets(
    client: int, cfg: CellConfig, rng: np.random.Generator, count: int, create: PelletFactory,
    obstacles: Sequence[int],
) -> tuple[list[int], list[PelletPlan]]:
    """Place `count` planned pellets in the pick area; returns bodies and plans in id order."""
    plans = plan_pellets(cfg, rng, count)
    clusters, isolated = plan_clusters(plans, rng, cfg.sim.cluster_fraction)
    builder = SceneBuilder(client, cfg, rng, create, obstacles)
    body_of: dict[int, int] = {}
    leftovers: list[int] = []
    for members in clusters:
        placed = builder.place_cluster(members, plans)
        body_of.update(placed)
        leftovers += [m for m in members if m not in placed]
    for i in isolated + leftovers:
        if i in leftovers and plans[i].state == "slant":
            plans[i].state = "sleeping"
        b = builder.place_isolated(plans[i])
        if b is None:
            b = builder.place_isolated(plans[i], gap=CONTACT_GAP, attempts=300)
        if b is None and cfg.sim.single_layer:
            if plans[i].state == "slant":
                plans[i].state = "sleeping"
            b = builder.place_touching(plans[i])
        if b is None:
            logger.warning("pick area crowded: pellet %d dropped from above", i)
            b = builder.drop_anywhere(plans[i], len(body_of))
        body_of[i] = b
    # bodies are created in placement order; report them by pellet index
    return [body_of[i] for i in range(count)], plans
