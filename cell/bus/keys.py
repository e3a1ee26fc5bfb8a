"""Key expressions of bus contract v1; every key sits under `cell/<id>/`."""

from __future__ import annotations

CONTRACT_VERSION = 1

ALIVE = "alive"
ROBOT_STATE = "robot/state"
ROBOT_MOVE = "robot/move"
ROBOT_GRIPPER = "robot/gripper"
ROBOT_ESTOP = "robot/estop"
ROBOT_ESTOP_RELEASE = "robot/estop/release"  # with TLS, the only release (control's)
CAMERA_CAPTURE = "camera/capture"
CAMERA_IMAGE = "camera/image"
PERCEPTION_SEGMENT = "perception/segment"
PERCEPTION_POSE = "perception/pose"
PERCEPTION_DETECT = "perception/detect"
PERCEPTION_HOLES = "perception/holes"
PERCEPTION_SEAT = "perception/seat"
PERCEPTION_OVERLAY = "perception/overlay"
PERCEPTION_WORKER = "perception/worker"  # + /<name>/<service>: one worker's own keys
TREE_SNAPSHOT = "tree/snapshot"
EVENTS = "events"
METRICS = "metrics"
SIM_RESET = "sim/reset"


def key(cell_id: str, suffix: str) -> str:
    """The full key expression `cell/<id>/<suffix>`."""
    return f"cell/{cell_id}/{suffix}"


def alive(cell_id: str, component: str) -> str:
    """The liveliness token key of one component (`driver`, `controller`, `perception/<w>`)."""
    return key(cell_id, f"{ALIVE}/{component}")
