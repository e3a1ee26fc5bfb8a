"""Pinhole camera model: projection, back-projection and pixel-to-plane intersection."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics K (3x3), distortion and the OpenCV camera pose in the world (4x4).

    The matrices derived from them (K⁻¹, the world-to-camera transform and their blocks)
    are computed once per model, on first use: K, dist and T_world_camera must not be
    changed in place after that.
    """

    K: np.ndarray
    dist: np.ndarray
    T_world_camera: np.ndarray

    @cached_property
    def center(self) -> np.ndarray:
        """Camera centre in the world."""
        return self.T_world_camera[:3, 3]

    @cached_property
    def T_camera_world(self) -> np.ndarray:
        """World-to-camera transform."""
        return np.linalg.inv(self.T_world_camera)

    @cached_property
    def _distorted(self) -> bool:
        return bool(np.any(self.dist))

    @cached_property
    def _K_inv_T(self) -> np.ndarray:
        return np.linalg.inv(self.K).T

    @cached_property
    def _R_wc_T(self) -> np.ndarray:
        return self.T_world_camera[:3, :3].T

    @cached_property
    def _projection(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """R_cw^T, t_cw, f^T and c: an undistorted projection is two matrix products."""
        T_cw = self.T_camera_world
        return T_cw[:3, :3].T, T_cw[:3, 3], self.K[:2, :2].T, self.K[:2, 2]

    def _normalised(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted homogeneous image coordinates (N, 3), last column 1, of pixels (N, 2)."""
        pts = np.asarray(pixels, np.float64).reshape(-1, 2)
        out = np.empty((len(pts), 3))
        out[:, 2] = 1.0
        if not self._distorted:
            h = np.empty((len(pts), 3))
            h[:, :2] = pts
            h[:, 2] = 1.0
            h = _mul(h, self._K_inv_T)
            np.divide(h[:, :2], h[:, 2:3], out=out[:, :2])
        else:
            xy = cv2.undistortPoints(pts.reshape(-1, 1, 2), self.K, self.dist)
            out[:, :2] = xy.reshape(-1, 2)
        return out

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (N, 2) of pixels (N, 2)."""
        return self._normalised(pixels)[:, :2]

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions in the world (N, 3) through pixels (N, 2)."""
        d = _mul(self._normalised(pixels), self._R_wc_T)
        return d / np.sqrt(np.add.reduce(d * d, axis=1, keepdims=True))

    def pixel_to_plane(self, pixels: np.ndarray, z: float | np.ndarray) -> np.ndarray:
        """World points (N, 3) where the rays of pixels (N, 2) meet the plane(s) z = const."""
        pts = np.asarray(pixels, np.float64).reshape(-1, 2)
        if self._distorted:
            d = self.rays(pts)
        else:  # `rays` inline, in place: called for a point or two, hundreds of times a frame
            h = np.empty((len(pts), 3))
            h[:, :2] = pts
            h[:, 2] = 1.0
            h = _mul(h, self._K_inv_T)
            h[:, :2] /= h[:, 2:3]
            h[:, 2] = 1.0
            d = _mul(h, self._R_wc_T)
            d /= np.sqrt(np.add.reduce(d * d, axis=1, keepdims=True))
        c = self.center
        s = (np.asarray(z, np.float64) - c[2]) / d[:, 2]
        return c + d * s[:, None]

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of world points (N, 3)."""
        pts = np.atleast_2d(np.asarray(points, np.float64))
        if not self._distorted:
            R_cw_T, t_cw, f_T, c = self._projection
            pc = _mul(pts, R_cw_T) + t_cw
            uv = pc[:, :2] / pc[:, 2:3]
            return _mul(uv, f_T) + c
        T_cw = self.T_camera_world
        rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
        px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, T_cw[:3, 3], self.K, self.dist)
        return px.reshape(-1, 2)

    def depth_of(self, point: np.ndarray) -> float:
        """Distance of a world point along the optical axis."""
        T_cw = self.T_camera_world
        return float((T_cw[:3, :3] @ np.asarray(point) + T_cw[:3, 3])[2])

    def focal(self) -> float:
        """Mean focal length in pixels."""
        return float((self.K[0, 0] + self.K[1, 1]) / 2)


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for points (N, k) times a small matrix: np.dot beyond a few dozen rows.

    numpy's matmul of a tall (N, 3) by a 3×3 runs its own loop, three times slower than
    np.dot's BLAS call at a silhouette's hundreds of rim points; for a handful of rows
    matmul's smaller overhead wins.
    """
    return np.dot(a, b) if len(a) > 32 else a @ b


def camera_from_flange(
    K: np.ndarray, dist: np.ndarray, T_world_flange: np.ndarray, T_flange_camera: np.ndarray
) -> CameraModel:
    """The camera of a frame: its flange pose (from the header) times the calibrated mount."""
    return CameraModel(np.asarray(K), np.asarray(dist), T_world_flange @ T_flange_camera)
