"""Depth from a plain callable, sampled at feature pixels (no torch here).

``DepthFn = Callable[[np.ndarray], np.ndarray]``: RGB float32 (H, W, 3) in [0, 1] -> depth
(H', W') (z along the optical axis, any consistent unit: a network's depth is up to scale).
The depth map may have any resolution; features are sampled by scaling their pixels.
Non-finite or non-positive depth is "no depth"; a map that is not 2-D is wholly invalid.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import cv2
import numpy as np

logger = logging.getLogger(__name__)

DepthFn = Callable[[np.ndarray], np.ndarray]


def sanitize_depth(depth) -> np.ndarray | None:
    """Depth output -> float64 (H, W) with 0 where it is NaN, inf or <= 0; None if unusable."""
    if depth is None:
        return None
    d = np.asarray(depth, dtype=np.float64)
    d = np.squeeze(d)
    if d.ndim != 2 or d.shape[0] < 2 or d.shape[1] < 2:
        return None
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if not np.any(d > 0):
        return None
    return d


def sample_depth(
    depth: np.ndarray | None, uv: np.ndarray, width: int, height: int, edge_tolerance: float | None = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Depth at pixels ``uv`` (N, 2) of a (height, width) image, from a map of any resolution.

    Nearest-neighbour sampling (no depth invented across surfaces) of the 5x5-median-filtered
    map.  With ``edge_tolerance``
    a pixel whose 3x3 neighbourhood spans more than that relative depth range (an occlusion
    edge, where the corner may belong to either surface) or holds a missing value is rejected.

    Returns:
        (z (N,) float64, valid (N,) bool); z is 0 where not valid (never NaN).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    n = len(uv)
    if depth is None or n == 0:
        return np.zeros(n), np.zeros(n, bool)
    # a 5x5 median keeps surfaces and edges but removes pixel noise, so the edge test below
    # tests geometry rather than a noisy predictor's grain
    depth = cv2.medianBlur(np.ascontiguousarray(depth, np.float32), 5).astype(np.float64)
    Hd, Wd = depth.shape
    u = (uv[:, 0] + 0.5) * (Wd / float(width)) - 0.5
    v = (uv[:, 1] + 0.5) * (Hd / float(height)) - 0.5
    fin = np.isfinite(u) & np.isfinite(v)
    ui = np.clip(np.round(np.where(fin, u, 0)).astype(int), 0, Wd - 1)
    vi = np.clip(np.round(np.where(fin, v, 0)).astype(int), 0, Hd - 1)
    z = depth[vi, ui]
    valid = fin & (z > 0)
    if edge_tolerance is not None:
        lo = np.full(n, np.inf)
        hi = np.zeros(n)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                zz = depth[np.clip(vi + dv, 0, Hd - 1), np.clip(ui + du, 0, Wd - 1)]
                lo = np.minimum(lo, zz)
                hi = np.maximum(hi, zz)
        with np.errstate(divide="ignore", invalid="ignore"):
            valid &= (lo > 0) & (hi <= lo * (1.0 + edge_tolerance))
    return np.where(valid, z, 0.0), valid


def call_depth(depth_fn: DepthFn | None, image: np.ndarray) -> np.ndarray | None:
    """Run ``depth_fn`` on an RGB float32 image and sanitize the output (None if unusable)."""
    if depth_fn is None:
        return None
    img = np.ascontiguousarray(image, dtype=np.float32)
    return sanitize_depth(depth_fn(img))
