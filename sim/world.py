"""The simulated cell: a PyBullet world with the table, stations and pellets, reset from a seed."""

from __future__ import annotations

import copy
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as p

from cell.config import CellConfig
from sim import truth
from sim.render import Frame, LightingParams, render_frame, sample_lighting
from sim.scene import spawn_pellets
from sim.stations import FLOOR_Z, TABLE_SIZE, TABLE_THICKNESS, Stations, build_stations

logger = logging.getLogger(__name__)

__all__ = [
    "FLOOR_Z", "TABLE_SIZE", "TABLE_THICKNESS", "PelletInfo", "RobotHandle", "RobotLoader",
    "Stations", "World",
]

PELLET_RGBA = (0.045, 0.045, 0.05, 1.0)
SOLVER_ITERATIONS = 80  # the driver raises them while the fingers hold (GRIP_SOLVER_ITERATIONS)
PELLET_FRICTION = 0.8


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
        self.lighting: LightingParams = sample_lighting(cfg.sim.lighting, self.seed)
        self.planned_states: list[str] = []

    # -- lifecycle -------------------------------------------------------------------------
    def _rebuild(self, seed: int) -> None:
        """An empty world: physics settings, the stations, the robot, the seed's lighting."""
        self.seed = seed
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.dt, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS,
                                    deterministicOverlappingPairs=1, physicsClientId=c)
        self.sim_time = 0.0
        self.stations = build_stations(c, self.cfg)
        self.robot = self.robot_loader(c) if self.robot_loader else None
        self.lighting = sample_lighting(self.cfg.sim.lighting, self.seed)
        self.pellets = []

    def reset(self, seed: int | None = None, pellets: int | None = None) -> None:
        """Rebuild the whole world and drop a seeded clutter of pellets into the pick area."""
        self._rebuild(self.cfg.sim.seed if seed is None else seed)
        count = self.cfg.sim.pellets if pellets is None else pellets
        c = self.client
        rng = np.random.default_rng(self.seed)
        obstacles = [self.stations.bodies["tray"]] + ([self.robot.body] if self.robot else [])
        bodies, plans = spawn_pellets(c, self.cfg, rng, count, self._create_pellet, obstacles)
        self.pellets = [PelletInfo(b, pl.diameter, pl.length)
                        for b, pl in zip(bodies, plans, strict=True)]
        self.planned_states = [pl.state for pl in plans]
        self.settle(max_time=3.0)
        logger.info("reset seed=%d: %d pellets settled at t=%.2fs", self.seed, count,
                    self.sim_time)

    def snapshot_pellets(self) -> list[dict[str, Any]]:
        """Every pellet's pose and true size, in id order (for `sim.snapshot`)."""
        out = []
        for info in self.pellets:
            pos, quat = self.pellet_pose(info.body)
            out.append({"position": pos.tolist(), "quat": quat.tolist(),
                        "diameter": info.diameter, "length": info.length})
        return out

    def restore(self, seed: int, sim_time: float, pellets: Sequence[dict[str, Any]]) -> None:
        """Rebuild the world with its pellets where a snapshot had them (at rest), the clock on."""
        self._rebuild(seed)
        for rec in pellets:
            self.add_pellet(rec["position"], rec["quat"], rec["diameter"], rec["length"])
        self.sim_time = sim_time
        logger.info("restored seed=%d: %d pellets at t=%.2fs", seed, len(pellets), sim_time)

    def close(self) -> None:
        """Disconnect from the physics server."""
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def solver_iterations(self, n: int) -> None:
        """Set the physics solver's iterations per step (a stiff grip needs more)."""
        p.setPhysicsEngineParameter(numSolverIterations=n, physicsClientId=self.client)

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

    # -- pellets ---------------------------------------------------------------------------
    def _create_pellet(self, position: list[float], quat: list[float], diameter: float,
                       length: float) -> int:
        c = self.client
        col = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=diameter / 2, height=length, physicsClientId=c
        )
        vis = p.createVisualShape(
            p.GEOM_CYLINDER, radius=diameter / 2, length=length, rgbaColor=list(PELLET_RGBA),
            specularColor=[0, 0, 0], physicsClientId=c,
        )
        body = p.createMultiBody(
            self.cfg.pellet.mass, col, vis, basePosition=position, baseOrientation=quat,
            physicsClientId=c,
        )
        p.changeDynamics(
            body, -1, lateralFriction=PELLET_FRICTION, spinningFriction=0.002,
            rollingFriction=0.002, restitution=0.0, linearDamping=0.04, angularDamping=0.04,
            # a pellet at rest sleeps (no solver work) until something touches its island
            activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
            physicsClientId=c,
        )
        return body

    def add_pellet(
        self, position: Sequence[float], quat: Sequence[float], diameter: float | None = None,
        length: float | None = None,
    ) -> int:
        """Create one black matte pellet body (nominal size by default) and track it."""
        d = self.cfg.pellet.diameter if diameter is None else diameter
        length_ = self.cfg.pellet.length if length is None else length
        body = self._create_pellet(list(position), list(quat), d, length_)
        self.pellets.append(PelletInfo(body, d, length_))
        return body

    def pellet_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Position and quaternion [qx, qy, qz, qw] of a pellet body."""
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        return np.asarray(pos), np.asarray(quat)

    def pellet_id(self, body: int) -> int:
        """The stable id (index in .pellets) of a pellet body."""
        for i, info in enumerate(self.pellets):
            if info.body == body:
                return i
        raise KeyError(f"body {body} is not a pellet")

    def _pellets_at_rest(self, tol: float) -> bool:
        for info in self.pellets:
            lin, ang = p.getBaseVelocity(info.body, physicsClientId=self.client)
            if np.linalg.norm(lin) > tol or np.linalg.norm(ang) > 20 * tol:
                return False
        return True

    # -- geometry and truth ----------------------------------------------------------------
    def layout(self) -> dict[str, Any]:
        """Geometry of the static cell (stations, slots, holes, checkerboard) as plain data."""
        return copy.deepcopy(self.stations.layout)

    def sim_bodies(self) -> dict[str, int]:
        """Body ids of the sim-only static parts (table, floor, tray, stations...)."""
        return {"table": self.stations.table, "floor": self.stations.floor,
                **self.stations.bodies}

    def truth_pellets(self) -> list[dict[str, Any]]:
        """Ground truth per pellet: pose, state, inclination, location, slot, touching ids."""
        robot: int | None = None
        fingers: tuple[int, ...] = ()
        if self.robot is not None:
            robot, fingers = self.robot.body, self.robot.finger_links
        others = [b for k, b in self.sim_bodies().items() if k != "floor"]
        return truth.truth_records(
            self.client, [i.body for i in self.pellets],
            [(i.diameter, i.length) for i in self.pellets],
            self.stations.layout, robot, fingers, others)

    def truth_clusters(self) -> list[list[int]]:
        """Groups (size >= 2) of pellet ids that touch each other, directly or in a chain."""
        return truth.clusters_of(truth.touching(self.client, [i.body for i in self.pellets]))

    # -- rendering -------------------------------------------------------------------------
    def render_debug(
        self, T_world_camera: np.ndarray, width: int | None = None, height: int | None = None,
        fov_deg: float | None = None, near: float | None = None, far: float | None = None,
        frame_index: int = 0, shadows: bool | None = None,
    ) -> Frame:
        """A frame with the seg mask (body ids), depth (m) and cast-shadow mask beside the rgb."""
        cam = self.cfg.camera
        return render_frame(
            self.client, T_world_camera, width or cam.width, height or cam.height,
            fov_deg or cam.fov_deg, near or cam.near, far or cam.far, self.lighting, self.seed,
            frame_index, shadows=shadows, supersample=cam.supersample)

    def render(
        self, T_world_camera: np.ndarray, width: int | None = None, height: int | None = None,
        fov_deg: float | None = None, near: float | None = None, far: float | None = None,
        frame_index: int = 0,
    ) -> np.ndarray:
        """The camera image (HxWx3 uint8) from an OpenCV camera pose in the world."""
        cam = self.cfg.camera
        return render_frame(
            self.client, T_world_camera, width or cam.width, height or cam.height,
            fov_deg or cam.fov_deg, near or cam.near, far or cam.far, self.lighting, self.seed,
            frame_index, segmentation=False, supersample=cam.supersample).rgb
