"""Pure pose helpers the controller and tools share: quaternions, tool-down poses, views."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from cell.bus.messages import Grasp
from cell.config import CellConfig


def rpy_matrix(rpy: list[float] | tuple[float, float, float]) -> np.ndarray:
    """Rotation matrix of roll, pitch, yaw (fixed axes x, y, z)."""
    return Rotation.from_euler("xyz", rpy).as_matrix()


def pose7(T: np.ndarray) -> list[float]:
    """[x, y, z, qx, qy, qz, qw] of a 4x4 transform."""
    return [
        *np.asarray(T)[:3, 3].tolist(),
        *Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat().tolist(),
    ]


def matrix(pose: list[float]) -> np.ndarray:
    """4x4 transform of [x, y, z, qx, qy, qz, qw]."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(pose[3:7]).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def tool_down(x: float, y: float, z: float, yaw: float) -> list[float]:
    """TCP pose pointing straight down, its x axis (the pellet axis) at `yaw` about +z.

    The fingers close along the TCP's y axis, so a lying pellet whose axis has this yaw
    is grasped across its diameter.
    """
    return Grasp.down(x, y, z, yaw).pose()


def fold_yaw(yaw: float, reference: float = 0.0) -> float:
    """The gripper is symmetric: of yaw and yaw + π, the one nearer `reference`."""
    d = (yaw - reference + math.pi / 2) % math.pi - math.pi / 2
    return reference + d


def axis_diff_deg(a: float, b: float) -> float:
    """Difference of two axis angles modulo π, in degrees."""
    d = abs(a - b) % math.pi
    return math.degrees(min(d, math.pi - d))


def axis_mean(a: float, b: float) -> float:
    """The mean of two axis directions (angles modulo π, a pellet is symmetric), in [0, π)."""
    twice = math.atan2(math.sin(2 * a) + math.sin(2 * b), math.cos(2 * a) + math.cos(2 * b))
    return (twice / 2) % math.pi


def nominal_mount(cfg: CellConfig) -> np.ndarray:
    """The camera mount from the drawing (config), OpenCV camera in the flange frame."""
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(cfg.camera.mount_rpy)
    T[:3, 3] = cfg.camera.mount_xyz
    return T


def flange_to_tcp(cfg: CellConfig) -> np.ndarray:
    """The TCP in the flange frame (an offset along the tool axis)."""
    T = np.eye(4)
    T[2, 3] = cfg.robot.tcp_offset
    return T


def tcp_for_camera(
    cfg: CellConfig, T_world_camera: np.ndarray, T_flange_camera: np.ndarray | None = None
) -> np.ndarray:
    """TCP pose that puts the camera at a camera pose (nominal mount unless given)."""
    mount = nominal_mount(cfg) if T_flange_camera is None else T_flange_camera
    return T_world_camera @ np.linalg.inv(mount) @ flange_to_tcp(cfg)


def camera_down(cfg: CellConfig, x: float, y: float, height: float) -> np.ndarray:
    """A camera pose looking straight down at (x, y) from `height` above the table.

    The camera keeps the mount's yaw so the arm holds the tool straight down.
    """
    x_mount = rpy_matrix(cfg.camera.mount_rpy)[:, 0]
    yaw = math.atan2(x_mount[1], x_mount[0])
    R_down = np.diag([-1.0, 1.0, -1.0])
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = R_down @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T[:3, 3] = [x, y, height]
    return T


def view_tcp(cfg: CellConfig, x: float, y: float, height: float | None = None) -> list[float]:
    """TCP pose [7] of a straight-down view centred on (x, y)."""
    h = cfg.camera.capture_height if height is None else height
    return pose7(tcp_for_camera(cfg, camera_down(cfg, x, y, h)))


def match_gated(
    a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], gate: float,
    extra: np.ndarray | None = None,
) -> list[tuple[int, int]]:
    """Pairs (i, j) of points of `a` and `b` (xy, metres) that are one and the same.

    The most pairs closer than `gate`, and of those the assignment with the least
    summed distance (Hungarian); each point is in at most one pair. The gate is the caller's fact
    (how far the same thing may move between two looks, or a detection may lie from the
    truth). `extra` (len(a) × len(b), metres, ≥ 0) adds to a pair's distance in the sum,
    not to the gate: what else makes the pair less likely.
    """
    if not len(a) or not len(b):
        return []
    A = np.asarray(a, dtype=float)[:, :2]
    B = np.asarray(b, dtype=float)[:, :2]
    D = np.linalg.norm(A[:, None, :] - B[None, :, :], axis=2)
    cost = D if extra is None else D + np.asarray(extra, dtype=float)
    # pairs beyond the gate cost more than any set of pairs within it: a far pair never
    # takes a point from a near one
    far = (gate + float(cost.max(initial=0.0))) * (len(a) + len(b) + 1)
    rows, cols = linear_sum_assignment(np.where(gate >= D, cost, far))
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if D[i, j] <= gate]
