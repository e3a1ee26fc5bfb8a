"""The simulated parallel gripper: two prismatic fingers closed with a set force."""

from __future__ import annotations

import logging
import math

import numpy as np
import pybullet as p

from cell.config import RobotSection
from drivers.base import GripperCommand
from drivers.errors import MotionError

logger = logging.getLogger(__name__)

STALL_SPEED = 2e-3  # m/s: a finger slower than this is stopped
STALL_STEPS = 12  # consecutive stalled control periods that end a close


class SimGripper:
    """Force-controlled fingers of the sim robot; width and holding from measured joints."""

    def __init__(
        self, client: int, body: int, joints: tuple[int, int], cfg: RobotSection, dt: float
    ) -> None:
        self.client, self.body, self.joints, self.cfg, self.dt = client, body, joints, cfg, dt
        self.command: GripperCommand = "open"
        self.force = cfg.gripper_default_force
        self.busy = False
        self._elapsed = 0.0
        self._stalled = 0
        self._hold: np.ndarray | None = None  # finger positions held after a cancelled open
        self.open_width = cfg.gripper_max_width

    def begin(self, command: str, force: float | None = None, width: float | None = None) -> float:
        """Start opening (to `width`, default fully) or closing; returns the force applied."""
        if command not in ("open", "close"):
            raise MotionError("invalid", f"gripper command must be open or close: {command!r}")
        if width is not None and not (0.0 < width <= self.cfg.gripper_max_width):
            raise MotionError(
                "out_of_range",
                f"width: {width} m is not in (0, "
                f"{self.cfg.gripper_max_width}] (robot.gripper_max_width)",
            )
        self.open_width = self.cfg.gripper_max_width if width is None else float(width)
        f = self.cfg.gripper_default_force if force is None else force
        if not isinstance(f, int | float) or not math.isfinite(f) or f <= 0:
            raise MotionError("invalid", f"gripper force must be a positive number, got {force!r}")
        if f > self.cfg.gripper_max_force:
            logger.warning("gripper force %.1f N clamped to %.1f N", f, self.cfg.gripper_max_force)
            f = self.cfg.gripper_max_force
        self.command, self.force = command, float(f)  # type: ignore[assignment]
        self.busy, self._elapsed, self._stalled, self._hold = True, 0.0, 0, None
        return self.force

    def cancel(self) -> None:
        """End the action where the fingers are: an open stops, a close keeps its force."""
        if self.busy and self.command == "open":
            self._hold = self._joint_states()[0]
        self.busy = False

    def _joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        st = p.getJointStates(self.body, list(self.joints), physicsClientId=self.client)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    @property
    def positions(self) -> list[float]:
        """The two finger joints (m), measured."""
        return [float(v) for v in self._joint_states()[0]]

    @property
    def width(self) -> float:
        """Distance between the finger pads (m), measured."""
        return float(np.sum(self._joint_states()[0]))

    @property
    def holding(self) -> bool:
        """Closed on something: a finished close that stopped wider than the threshold."""
        closed = self.command == "close" and not self.busy
        return closed and self.width > self.cfg.gripper_holding_width

    def apply(self) -> None:
        """Send this period's finger setpoints (call before the physics step)."""
        half = self.open_width / 2
        for k, j in enumerate(self.joints):
            if self._hold is not None:
                p.setJointMotorControl2(
                    self.body,
                    j,
                    p.POSITION_CONTROL,
                    targetPosition=float(self._hold[k]),
                    force=self.force,
                    physicsClientId=self.client,
                )
            elif self.command == "close":
                p.setJointMotorControl2(
                    self.body,
                    j,
                    p.VELOCITY_CONTROL,
                    targetVelocity=-self.cfg.gripper_speed,
                    force=self.force,
                    physicsClientId=self.client,
                )
            else:
                p.setJointMotorControl2(
                    self.body,
                    j,
                    p.POSITION_CONTROL,
                    targetPosition=half,
                    maxVelocity=self.cfg.gripper_speed,
                    force=self.force,
                    physicsClientId=self.client,
                )

    def update(self) -> bool:
        """Advance the action's bookkeeping after a physics step; True when it has finished."""
        if not self.busy:
            return True
        self._elapsed += self.dt
        pos, vel = self._joint_states()
        self._stalled = self._stalled + 1 if np.all(np.abs(vel) < STALL_SPEED) else 0
        stalled = self._stalled >= STALL_STEPS and self._elapsed > 0.05
        if self.command == "open":  # there, or held back by something (waiting won't help)
            done = bool(np.all(np.abs(pos - self.open_width / 2) < 5e-4)) or stalled
        else:
            done = stalled
        if done or self._elapsed >= self.cfg.gripper_timeout:
            if not done:
                logger.info("gripper %s timed out at width %.4f m", self.command, float(pos.sum()))
            self.busy = False
        return not self.busy
