"""The simulated world saved as it is, so a restarted sim comes back to it and not to a fresh scene.

A real cell's pellets stay where they lie when its controller or a driver restarts; a
sim that rebuilt its seeded scene instead would put placed pellets back in the tray and
make every count after it wrong. The sim driver writes this snapshot (atomically: a
temporary file renamed over the old one) after every action and a few times a second
while the arm moves; started with the file present, it rebuilds the stations, puts every
pellet back at its pose and the arm and fingers at their joint positions, the gripper
squeezing again if it held. Velocities are not kept: the world comes back at rest.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import ConfigDict, Field, ValidationError

from cell.bus.messages import Message, Vec3, Vec4, Vec7


class _Model(Message):
    """Unknown fields refused, numbers finite (the bus messages' rules), types strict."""

    model_config = ConfigDict(strict=True)


class PelletPose(_Model):
    """One pellet body: where it is and its true size."""

    position: Vec3
    quat: Vec4
    diameter: Annotated[float, Field(gt=0)]
    length: Annotated[float, Field(gt=0)]


class GripperSnapshot(_Model):
    """The fingers and what they were told."""

    fingers: Annotated[list[float], Field(min_length=2, max_length=2)]
    command: Literal["open", "close"]
    force: Annotated[float, Field(gt=0)]
    open_width: Annotated[float, Field(gt=0)]


class RobotSnapshot(_Model):
    """The arm's joints and the gripper."""

    q: Vec7
    gripper: GripperSnapshot
    estop: bool = False


class WorldSnapshot(_Model):
    """Everything a restarted sim needs to come back to the world as it was."""

    version: Literal[1] = 1
    seed: Annotated[int, Field(ge=0)]
    sim_time: Annotated[float, Field(ge=0)]
    frame_id: Annotated[int, Field(ge=0)] = 0
    pellets: list[PelletPose]
    robot: RobotSnapshot


class SnapshotError(Exception):
    """A world snapshot file that cannot be read back: names the file and the field."""


def save(path: Path, snap: WorldSnapshot) -> None:
    """Write the snapshot atomically (a reader sees the old file or the new, never half)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(snap.model_dump_json())
    os.replace(tmp, path)


def load(path: Path) -> WorldSnapshot:
    """Read a snapshot back; SnapshotError naming the file and what is wrong."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
        return WorldSnapshot.model_validate(raw)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        if isinstance(exc, ValidationError):
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"]) or "snapshot"
            raise SnapshotError(f"{path}: {where}: {err['msg']}") from exc
        raise SnapshotError(f"{path}: not a readable world snapshot ({exc})") from exc


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")
