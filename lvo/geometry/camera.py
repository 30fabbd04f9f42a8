"""Pinhole cameras: intrinsics, their scaling for resizes and pyramid levels, projection.

Pixel convention: pixel (u, v) = (column, row) with the centre of the top-left pixel at (0, 0),
the convention of KITTI's calibration and of OpenCV.  Scaling an image by (sx, sy) scales
fx, cx by sx and fy, cy by sy (the convention of SfMLearner and Monodepth2; pyramid level s
scales all four by 2^-s).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_inv(self) -> np.ndarray:
        return np.linalg.inv(self.K)

    def scaled(self, sx: float, sy: float | None = None) -> "Intrinsics":
        """Intrinsics after resizing the image by factors (sx, sy)."""
        sy = sx if sy is None else sy
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy,
                          int(round(self.width * sx)), int(round(self.height * sy)))

    def resized(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics for the image resized to ``width`` x ``height``."""
        out = self.scaled(width / self.width, height / self.height)
        return replace(out, width=int(width), height=int(height))

    def pyramid(self, level: int) -> "Intrinsics":
        """Intrinsics at pyramid level ``level`` (resolution divided by 2^level)."""
        f = 2.0 ** (-level)
        return Intrinsics(self.fx * f, self.fy * f, self.cx * f, self.cy * f,
                          max(1, self.width >> level), max(1, self.height >> level))

    def cropped(self, x0: float, y0: float, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the crop whose top-left pixel is (x0, y0) of this image."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height))

    def flipped(self) -> "Intrinsics":
        """Intrinsics of the horizontally mirrored image."""
        return replace(self, cx=(self.width - 1) - self.cx)


def pixel_grid(height: int, width: int) -> np.ndarray:
    """(H, W, 2) array of (u, v) pixel coordinates."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], -1)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth map (H, W) (z along the optical axis) -> camera points (H, W, 3)."""
    H, W = depth.shape
    uv = pixel_grid(H, W)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], -1)


def backproject_points(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) with depths (N,) -> camera points (N, 3)."""
    uv = np.asarray(uv, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], -1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (..., 3) -> pixels (..., 2) and depth z (...); z <= 0 gives NaN pixels."""
    points = np.asarray(points, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 1e-9, z, np.nan)
        u = K[0, 0] * points[..., 0] / zs + K[0, 2]
        v = K[1, 1] * points[..., 1] / zs + K[1, 2]
    return np.stack([u, v], -1), z
