"""Metric scale from the ground plane: a monocular run in metres, given the camera's mounting height.

At every keyframe the ground plane is fitted to the depth of its image
(:func:`lvo.geometry.ground.camera_height`: the lower image part, RANSAC, least squares), giving
the camera's height ``h_d`` in the depth's unit; the median ratio ``r = z_map / z_depth`` of the
landmarks the keyframe observes brings it into the map's unit (about 1 where depth priors hold the
map to the network's unit; any value in geometry-first mode).  ``s_k = H / (h_d r)`` is that
keyframe's metres per map unit.  :meth:`MetricScale.apply` scales a trajectory by the median over
the keyframes.  A scale that follows the keyframes (a running median, interpolated over the frames)
was tried and dropped: the per-keyframe estimates scatter by about +-12 % (10th-90th percentile)
on synthetic 09/10, more than the map's unit drifts over 400 frames with depth priors, and following
them bent the trajectory (Sim(3) ATE 1.45 -> 3.0 m on 09 with a 51-keyframe window; see
docs/experiments.md).
"""

from __future__ import annotations

import logging

import numpy as np

from ..frontend.depth import sample_depth
from ..geometry import se3
from ..geometry.camera import Intrinsics
from ..geometry.ground import camera_height
from .types import FrontendResult

logger = logging.getLogger(__name__)

__all__ = ["MetricScale"]


class MetricScale:
    """Per-keyframe metric scale of the map from the ground plane; ``height``: the mounting height (m)."""

    def __init__(self, height: float):
        self.height = float(height)
        self.frames: list[int] = []
        self.map_scales: list[float] = []  # metres per map unit, per keyframe
        self.depth_scales: list[float] = []  # metres per depth unit, per keyframe
        self.attempts = 0

    def observe(self, t: int, depth: np.ndarray, intrinsics: Intrinsics, front: FrontendResult) -> None:
        """Keyframe ``t``: ``depth`` (the depth map of its image, at ``intrinsics``' resolution or any
        other) and what the front end saw there."""
        self.attempts += 1
        K = intrinsics.resized(depth.shape[1], depth.shape[0]).K
        plane = camera_height(depth, K)
        if plane is None:
            return
        fi = front.intrinsics
        z_d, ok = sample_depth(depth, front.uv, fi.width, fi.height)
        Tc = se3.invert(front.T_w_c)
        z_map = (front.points_w @ Tc[:3, :3].T + Tc[:3, 3])[:, 2] if len(front.points_w) else np.zeros(0)
        good = ok & (z_map > 0) & (z_d > 0)
        if good.sum() < 10:
            return
        r = float(np.median(z_map[good] / z_d[good]))
        self.frames.append(t)
        self.depth_scales.append(self.height / plane.height)
        self.map_scales.append(self.height / (plane.height * r))

    def __len__(self) -> int:
        return len(self.frames)

    def scale(self, which: str = "map") -> float | None:
        """Metres per map unit (``"map"``) or per depth unit (``"depth"``): the median over the keyframes."""
        s = self.map_scales if which == "map" else self.depth_scales
        return float(np.median(s)) if s else None

    def apply(self, poses: np.ndarray, which: str = "map") -> np.ndarray:
        """``poses`` (n, 4, 4) with their translations in metres (unchanged when no keyframe gave a scale)."""
        s = self.scale(which)
        if s is None:
            return poses
        out = np.array(poses, dtype=np.float64, copy=True)
        out[:, :3, 3] *= s
        return out

    def stats(self) -> dict:
        ms = np.asarray(self.map_scales)
        return {
            "camera_height_m": self.height,
            "metric_keyframes": len(self),
            "metric_attempts": self.attempts,
            "metric_scale": float(np.median(ms)) if len(ms) else None,
            "metric_scale_spread": float(np.percentile(ms, 90) / np.percentile(ms, 10)) if len(ms) > 2 else None,
        }
