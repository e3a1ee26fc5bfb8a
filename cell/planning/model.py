"""Inputs of the planner: one observed pellet (`Obs`) and the numbers it plans with."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from cell.bus.messages import Pellet

if TYPE_CHECKING:
    from cell.config import CellConfig

State = Literal["standing", "sleeping", "slant"]
STATES: tuple[State, ...] = ("standing", "sleeping", "slant")


@dataclass(frozen=True)
class Obs:
    """One detected pellet, as in a Detections `pellets[]` entry (world frame, SI units)."""

    state: State
    position: tuple[float, float, float]
    yaw: float | None  # axis direction on the table in [0, pi); None for standing
    inclination: float = 0.0
    in_cluster: bool = False
    score: float = 1.0
    rise_yaw: float | None = None  # slant only, if known: direction the axis rises, [0, 2pi)

    @property
    def lying(self) -> bool:
        """Sleeping or slant: the pellet has an axis on the table."""
        return self.state != "standing"

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> Obs:
        """Read a Detections pellet entry; raise ValueError naming the bad field."""
        state = entry.get("state")
        if state not in STATES:
            raise ValueError(f"state: expected one of {STATES}, got {state!r}")
        pos = entry.get("position")
        if not isinstance(pos, list | tuple) or len(pos) != 3:
            raise ValueError("position: expected [x, y, z]")
        position = (float(pos[0]), float(pos[1]), float(pos[2]))
        yaw_raw = entry.get("yaw")
        if state == "standing":
            yaw = None
        elif yaw_raw is None:
            raise ValueError(f"yaw: a {state} pellet needs its axis direction")
        else:
            yaw = float(yaw_raw) % math.pi
        default_incl = math.pi / 2 if state == "standing" else 0.0
        incl_raw = entry.get("inclination")
        inclination = default_incl if incl_raw is None else float(incl_raw)
        score_raw = entry.get("score")
        score = 1.0 if score_raw is None else float(score_raw)
        rise_raw = entry.get("rise_yaw")
        rise = None if rise_raw is None or state != "slant" else float(rise_raw) % (2 * math.pi)
        values = (*position, inclination, score, yaw or 0.0, rise or 0.0)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("position, yaw, rise_yaw, inclination and score must be finite")
        return cls(state, position, yaw, inclination, bool(entry.get("in_cluster", False)), score,
                   rise)


def as_obs(item: Obs | Pellet | Mapping[str, Any]) -> Obs:
    """An `Obs` as is, or one read from a Detections pellet (model or JSON entry)."""
    if isinstance(item, Obs):
        return item
    return Obs.from_json(item.model_dump() if isinstance(item, Pellet) else item)


@dataclass(frozen=True)
class PlanParams:
    """Pellet, gripper and tray numbers of the planner (defaults = the packaged config)."""

    diameter: float = 0.020
    length: float = 0.040
    finger_depth: float = 0.016  # along the non-closing direction
    finger_width: float = 0.011  # finger + pad along the closing direction
    grasp_clearance: float = 0.008  # per side, between an open finger and the pellet
    max_open: float = 0.085
    end_gap: float = 0.004
    safety_margin: float = 0.002
    push_height: float = 0.012
    min_grasp_z: float = 0.010
    standing_yaw_step: float = math.radians(15.0)
    score_step: float = 0.1
    tray_size: float = 0.26  # inner side of the square pick tray centred on the origin
    end_grip: bool = True  # a sleeping pellet may be gripped by its end faces

    @classmethod
    def from_config(cls, cfg: CellConfig) -> PlanParams:
        """The planner's numbers from a validated cell config."""
        pl = cfg.planning
        return cls(
            diameter=cfg.pellet.diameter, length=cfg.pellet.length,
            finger_depth=pl.finger_depth, finger_width=pl.finger_width,
            grasp_clearance=pl.grasp_clearance, max_open=cfg.robot.gripper_max_width,
            end_gap=pl.end_gap, safety_margin=pl.safety_margin, push_height=pl.push_height,
            min_grasp_z=pl.min_grasp_z, standing_yaw_step=math.radians(pl.standing_yaw_step_deg),
            score_step=pl.score_step, tray_size=cfg.layout.pick_area_size,
            end_grip=pl.end_grip,
        )

    @property
    def open_span(self) -> float:
        """Inner distance between the open fingers for a grasp."""
        return min(self.diameter + 2 * self.grasp_clearance, self.max_open)

    @property
    def end_span(self) -> float:
        """Inner distance between the open fingers for a grip on a pellet's end faces."""
        return min(self.length + 2 * self.grasp_clearance, self.max_open)

    def projected_length(self, obs: Obs) -> float:
        """Length of the pellet's shadow on the table along its axis (diameter if standing)."""
        if not obs.lying:
            return self.diameter
        incl = min(max(obs.inclination, 0.0), math.pi / 2)
        return self.length * math.cos(incl) + self.diameter * math.sin(incl)
