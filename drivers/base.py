"""The device interface that a simulated or a real robot arm with its gripper implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from types import TracebackType
from typing import Any, Literal

import numpy as np

from cell.bus.messages import MoveStep
from drivers.errors import MotionError

Mode = Literal["idle", "moving", "estop", "fault"]
GripperCommand = Literal["open", "close"]


class Device(ABC):
    """The connection contract: connect, disconnect, is_connected, context manager."""

    @abstractmethod
    def connect(self) -> None:
        """Open the device (idempotent)."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the device (idempotent)."""

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """Whether the device is connected."""

    def __enter__(self) -> Device:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()


class Robot(Device):
    """An arm with a parallel gripper, driven by begin_* commands and polled with step().

    begin_* validate first and raise `MotionError` changing nothing when they cannot be
    honoured; step() advances the controller by one control period.
    """

    @abstractmethod
    def state(self) -> dict[str, Any]:
        """`{"stamp", "q", "qd", "tcp", "gripper": {"width", "holding"}, "mode"}` (measured)."""

    @abstractmethod
    def begin_move_joints(self, q: Sequence[float] | np.ndarray, speed: float = 1.0) -> float:
        """Start a joint move; returns its planned duration (s)."""

    @abstractmethod
    def begin_move_pose(
        self,
        pose: Sequence[float] | np.ndarray,
        linear: bool = False,
        speed: float = 1.0,
        free_yaw: bool = False,
    ) -> float:
        """Start a move of the TCP to [x, y, z, qx, qy, qz, qw]; returns the planned duration."""

    def begin_move_path(self, steps: Sequence[MoveStep]) -> float:
        """Start one motion through several targets, not stopping between; returns duration.

        A driver that cannot blend refuses it, changing nothing.
        """
        raise MotionError("invalid", "this driver moves to one target at a time")

    @abstractmethod
    def begin_gripper(
        self, command: str, force: float | None = None, width: float | None = None
    ) -> float:
        """Start opening (to `width`, default fully) or closing; returns the force applied (N)."""

    @abstractmethod
    def step(self) -> bool:
        """Advance one control period; True when no motion or gripper action is in flight."""

    @property
    @abstractmethod
    def busy(self) -> bool:
        """Whether a motion or a gripper action is in flight."""

    @abstractmethod
    def engage_estop(self, reason: str = "") -> None:
        """Stop at once (jerk-limited braking) and refuse new motions until released."""

    @abstractmethod
    def release_estop(self) -> None:
        """Accept motions again."""
