"""The simulated cell: a PyBullet world with the table, stations and pellets, reset from a seed."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from cell.config import CellConfig

logger = logging.getLogger(__name__)

TABLE_SIZE = (1.6, 1.3)
TABLE_THICKNESS = 0.04
FLOOR_Z = -0.75


@dataclass
class RobotHandle:
    """What the robot loader tells the world about the robot it loaded."""

    body: int
    finger_links: tuple[int, ...] = ()


@dataclass
class PelletInfo:
    """A pellet body and its true size."""

    body: int
    diameter: float
    length: float


@dataclass
class Stations:
    """Body ids of the static parts of the cell."""

    table: int = -1
    floor: int = -1
    bodies: dict[str, int] = field(default_factory=dict)


RobotLoader = Callable[[int], RobotHandle]


class World:
    """A PyBullet world of the cell; the same seed gives the same scene."""

    def __init__(self, cfg: CellConfig, robot_loader: RobotLoader | None = None) -> None:
        self.cfg = cfg
        self.robot_loader = robot_loader
        self.client = p.connect(p.GUI if cfg.sim.gui else p.DIRECT)
        self.dt = 1.0 / cfg.sim.physics_hz
        self.sim_time = 0.0
        self.seed = cfg.sim.seed
        self.pellets: list[PelletInfo] = []
        self.robot: RobotHandle | None = None
        self.stations = Stations()

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, seed: int | None = None, pellets: int | None = None) -> None:
        """Rebuild the whole world and drop a seeded clutter of pellets into the pick area."""
        self.seed = self.cfg.sim.seed if seed is None else seed
        count = self.cfg.sim.pellets if pellets is None else pellets
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.dt, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=80, physicsClientId=c)
        self.sim_time = 0.0
        self._build_static()
        self.robot = self.robot_loader(c) if self.robot_loader else None
        rng = np.random.default_rng(self.seed)
        self.pellets = self._spawn_pellets(rng, count)
        self.settle()

    def close(self) -> None:
        """Disconnect from the physics server."""
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def step(self, n: int = 1) -> None:
        """Advance physics by n fixed steps (simulation time moves only here)."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self.sim_time += n * self.dt

    def settle(self, max_time: float = 2.0, tol: float = 1e-3) -> None:
        """Step until every pellet is at rest (or max_time of sim time passes)."""
        steps = int(max_time / self.dt)
        for i in range(steps):
            self.step()
            if i % 24 == 23 and self._pellets_at_rest(tol):
                break

    # -- building --------------------------------------------------------------------------
    def _build_static(self) -> None:
        c = self.client
        half = [TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2, TABLE_THICKNESS / 2]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=[0.72, 0.70, 0.66, 1], physicsClientId=c
        )
        self.stations.table = p.createMultiBody(
            0, col, vis, basePosition=[0, 0, -TABLE_THICKNESS / 2], physicsClientId=c
        )
        p.changeDynamics(self.stations.table, -1, lateralFriction=0.6, physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.stations.floor = p.createMultiBody(
            0, plane, -1, basePosition=[0, 0, FLOOR_Z], physicsClientId=c
        )

    def _spawn_pellets(self, rng: np.random.Generator, count: int) -> list[PelletInfo]:
        pc = self.cfg.pellet
        half = self.cfg.sim.layout.pick_area_size / 2 - pc.length
        out: list[PelletInfo] = []
        for _ in range(count):
            scale = 1.0 + rng.uniform(-self.cfg.sim.size_spread, self.cfg.sim.size_spread)
            d, length = pc.diameter * scale, pc.length * scale
            standing = rng.random() < self.cfg.sim.mix.standing
            xy = rng.uniform(-half, half, size=2)
            if standing:
                quat = [0, 0, 0, 1]
                z = length / 2
            else:
                quat = list(p.getQuaternionFromEuler([np.pi / 2, 0, rng.uniform(0, np.pi)]))
                z = d / 2
            out.append(PelletInfo(self.add_pellet([*xy, z + 0.002], quat, d, length), d, length))
        return out

    def add_pellet(
        self, position: list[float], quat: list[float], diameter: float, length: float
    ) -> int:
        """Create one black matte pellet body; returns its body id."""
        c = self.client
        col = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=diameter / 2, height=length, physicsClientId=c
        )
        vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=diameter / 2,
            length=length,
            rgbaColor=[0.05, 0.05, 0.05, 1],
            specularColor=[0, 0, 0],
            physicsClientId=c,
        )
        body = p.createMultiBody(
            self.cfg.pellet.mass, col, vis, basePosition=position, baseOrientation=quat,
            physicsClientId=c,
        )
        p.changeDynamics(
            body, -1, lateralFriction=0.8, spinningFriction=0.001, rollingFriction=0.0005,
            restitution=0.0, physicsClientId=c,
        )
        return body

    # -- queries -----------------------------------------------------------------------------
    def _pellets_at_rest(self, tol: float) -> bool:
        for info in self.pellets:
            lin, ang = p.getBaseVelocity(info.body, physicsClientId=self.client)
            if np.linalg.norm(lin) > tol or np.linalg.norm(ang) > 20 * tol:
                return False
        return True

    def pellet_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Position and quaternion [qx, qy, qz, qw] of a pellet body."""
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        return np.asarray(pos), np.asarray(quat)
