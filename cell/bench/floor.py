"""A stated lower bound of the task's time, the same for every placement mode (`floor_ratio`).

For every placed pellet: three time-optimal joint moves (Ruckig at the full joint limits,
rest to rest) — the pick-area view to the tool straight down at the pellet, from there
to the tool straight down where the pellet ended, and back to the view — plus the
gripper's own time to close on the pellet from the grasp opening and to open to let it
go. The pellet's start and end come from the truth of the run; the grasp and place
heights are those of an upright grip (the grip a grid or a pipe needs), the place over
the bin is at the bin's drop height (the bin lets go from above), the tool's yaw points
at the robot base. No push, no change-over, no look and no thinking: a cycle
that needed none of them and ran every move at the arm's limit would take this long.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cell.config import CellConfig
from cell.geometry import tool_down, view_tcp
from drivers.bullet.kinematics import Kinematics
from drivers.errors import MotionError
from drivers.motion import JointLimits, plan_joint_move
from drivers.transforms import pose_to_matrix
from trees.common import STANDING_GRIP_DOWN, base_yaw, grasp_width, release_width
from trees.placement.bin import drop_z


def gripper_floor_s(cfg: CellConfig) -> float:
    """Closing from the grasp opening onto the pellet, and opening to let go (each finger)."""
    d, speed = cfg.pellet.diameter, cfg.robot.gripper_speed
    return ((grasp_width(cfg) - d) / 2 + (release_width(cfg) - d) / 2) / speed


class Floor:
    """The lower bound of one placed pellet's cycle, from where it was to where it ended."""

    def __init__(self, cfg: CellConfig) -> None:
        self.cfg = cfg
        self.kin = Kinematics(cfg)
        self.limits = JointLimits.from_config(cfg.robot)
        self.q_view = self._ik(view_tcp(cfg, 0.0, 0.0), np.asarray(cfg.robot.home))
        self.gripper_s = gripper_floor_s(cfg)

    def close(self) -> None:
        """Release the kinematic model."""
        self.kin.close()

    def _ik(self, pose: Sequence[float], seed: np.ndarray) -> np.ndarray:
        return self.kin.ik(pose_to_matrix(pose), seed, extra_seeds=[self.cfg.robot.home])

    def _held_at(self, position: Sequence[float]) -> list[float]:
        """The TCP straight down, gripping an upright pellet whose centre is at `position`."""
        x, y, z = (float(v) for v in position[:3])
        top = z + self.cfg.pellet.length / 2
        return tool_down(x, y, top - STANDING_GRIP_DOWN, base_yaw(self.cfg, x, y))

    def _let_go_at(self, mode: str, end: Sequence[float]) -> list[float]:
        if mode != "bin":
            return self._held_at(end)
        x, y = float(end[0]), float(end[1])
        return tool_down(x, y, drop_z(self.cfg), base_yaw(self.cfg, x, y))

    def pellet_s(self, mode: str, start: Sequence[float], end: Sequence[float]) -> float | None:
        """View → pellet → where it is let go → view at the limits, plus the gripper; None
        if a pose cannot be reached."""
        try:
            q_pick = self._ik(self._held_at(start), self.q_view)
            q_place = self._ik(self._let_go_at(mode, end), q_pick)
        except MotionError:
            return None
        legs = ((self.q_view, q_pick), (q_pick, q_place), (q_place, self.q_view))
        moves = sum(plan_joint_move(a, b, self.limits).duration for a, b in legs)
        return float(moves + self.gripper_s)


def run_floor_s(floor: Floor, mode: str, initial: list[dict[str, Any]],
                final: list[dict[str, Any]], placed_ids: set[int]) -> float:
    """The run's lower bound: the sum over its placed pellets (unreachable ones count 0)."""
    start = {int(t["id"]): t["position"] for t in initial}
    total = 0.0
    for t in final:
        pid = int(t["id"])
        if pid in placed_ids and pid in start:
            total += floor.pellet_s(mode, start[pid], t["position"]) or 0.0
    return total
