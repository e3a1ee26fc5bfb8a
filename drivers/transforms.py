"""Pure rigid-transform helpers: quaternions [qx, qy, qz, qw], 4x4 matrices, slerp."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def quat_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion [qx, qy, qz, qw] (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion [qx, qy, qz, qw] (qw >= 0) of a rotation matrix."""
    m = np.asarray(R, dtype=float)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2 * math.sqrt(tr + 1)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2 * math.sqrt(1 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2 * math.sqrt(1 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2 * math.sqrt(1 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    out = np.asarray(q)
    out /= np.linalg.norm(out)
    return out if out[3] >= 0 else -out


def pose_to_matrix(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """4x4 transform of a pose [x, y, z, qx, qy, qz, qw]."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(pose[3:7])
    T[:3, 3] = pose[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """Pose [x, y, z, qx, qy, qz, qw] of a 4x4 transform."""
    return np.concatenate([np.asarray(T)[:3, 3], matrix_to_quat(T)])


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    c = (np.trace(np.asarray(R)[:3, :3]) - 1) / 2
    return math.acos(max(-1.0, min(1.0, c)))


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix."""
    m = np.asarray(R)[:3, :3]
    angle = rotation_angle(m)
    if angle < 1e-9:
        return np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / 2
    if angle > math.pi - 1e-6:
        # Near pi: the axis is the column of R + I with the largest norm.
        b = m + np.eye(3)
        axis = b[:, int(np.argmax(np.linalg.norm(b, axis=0)))]
        return axis / np.linalg.norm(axis) * angle
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return w / (2 * math.sin(angle)) * angle


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(w) / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Pose at fraction s of the straight line T0 -> T1 (position lerp, orientation slerp)."""
    T = np.eye(4)
    T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
    T[:3, :3] = T0[:3, :3] @ rotation_exp(s * rotation_log(T0[:3, :3].T @ T1[:3, :3]))
    return T


def pose_error(T: np.ndarray, T_target: np.ndarray) -> tuple[float, float]:
    """Position (m) and orientation (rad) distance between two 4x4 poses."""
    dp = float(np.linalg.norm(T[:3, 3] - T_target[:3, 3]))
    return dp, rotation_angle(T[:3, :3].T @ T_target[:3, :3])
