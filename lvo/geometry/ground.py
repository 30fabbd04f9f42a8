"""The ground plane under a forward-looking camera, from a depth map: the camera's height above it.

A road camera sees the ground in the lower part of its image.  :func:`camera_height` back-projects
that part of a depth map (camera frame: x right, y down, z forward), fits a plane by RANSAC
(3-point hypotheses, inliers within a distance that grows with the depth, as depth errors do),
refines it by least squares on the inliers and returns the camera centre's distance to it, in
the depth map's unit.  A plane is accepted only if it lies below the camera (its normal within
``max_tilt_deg`` of the camera's down axis) and holds enough of the points: a wall or a car in
front is not mistaken for the road.  With a known mounting height H (KITTI: 1.65 m) the ratio
H / height is the metric scale of the depth (and of a map in the depth's unit).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .camera import backproject

logger = logging.getLogger(__name__)

__all__ = ["GroundPlane", "camera_height"]


@dataclass
class GroundPlane:
    """``normal`` (3,), unit, pointing from the camera to the ground (y down); ``height``: the camera
    centre's distance to the plane (depth units); ``inliers``: the fraction of the points it holds."""

    normal: np.ndarray
    height: float
    inliers: float


def camera_height(
    depth: np.ndarray,
    K: np.ndarray,
    *,
    lower: float = 0.55,
    step: int = 4,
    max_depth_ratio: float = 6.0,
    rel_tol: float = 0.02,
    max_tilt_deg: float = 25.0,
    min_inliers: float = 0.3,
    iterations: int = 200,
    seed: int = 0,
) -> GroundPlane | None:
    """The ground plane in the lower ``1 - lower`` of a depth map (H, W) with intrinsics ``K``, or None.

    ``step``: pixel subsampling; ``max_depth_ratio``: points farther than this many times the median
    depth of the region are left out (sky, far buildings); ``rel_tol``: inlier distance as a fraction
    of the point's depth; ``min_inliers``: the fraction of points the plane must hold.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < 8 or d.shape[1] < 8:
        return None
    H = d.shape[0]
    pts = backproject(d, K)[int(H * lower) :: step, ::step].reshape(-1, 3)
    z = pts[:, 2]
    ok = np.isfinite(pts).all(1) & (z > 0)
    if ok.sum() < 50:
        return None
    pts, z = pts[ok], z[ok]
    keep = z < max_depth_ratio * np.median(z)
    pts, z = pts[keep], z[keep]
    n = len(pts)
    if n < 50:
        return None
    rng = np.random.default_rng(seed)
    down = np.array([0.0, 1.0, 0.0])
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    tol = rel_tol * z
    best, best_off, best_count = None, 0.0, 0
    samples = rng.integers(0, n, size=(iterations, 3))
    a, b, c = pts[samples[:, 0]], pts[samples[:, 1]], pts[samples[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    for k in np.flatnonzero(norms > 1e-12):
        nrm = normals[k] / norms[k]
        if nrm @ down < 0:
            nrm = -nrm
        if nrm @ down < cos_tilt:
            continue
        off = float(a[k] @ nrm)  # the plane: {p : p . nrm = off}
        count = int((np.abs(pts @ nrm - off) < tol).sum())
        if count > best_count:
            best, best_off, best_count = nrm, off, count
    if best is None or best_count < min_inliers * n:
        return None
    # least squares on the inliers: the plane through their centroid, normal = least singular vector
    for _ in range(2):
        inl = np.abs(pts @ best - best_off) < tol
        if inl.sum() < 3:
            return None
        P = pts[inl]
        centroid = P.mean(0)
        nrm = np.linalg.svd(P - centroid, full_matrices=False)[2][-1]
        best = nrm if nrm @ down >= 0 else -nrm
        best_off = float(centroid @ best)
    if best @ down < cos_tilt or not np.isfinite(best_off) or best_off <= 0:
        return None
    height = best_off
    return GroundPlane(best, height, float(inl.mean()))
