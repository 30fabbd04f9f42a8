"""Metric scale from the ground plane: a monocular run in metres, given the camera's mounting height.

At every keyframe the ground plane is fitted to the depth of its image
(:func:`lvo.geometry.ground.camera_height`: the lower image part, RANSAC, least squares), giving
the camera's height ``h_d`` in the depth's unit; the median ratio ``r = z_map / z_depth`` of the
landmarks the keyframe observes brings it into the map's unit (about 1 where depth priors hold the
map to the network's unit; any value in geometry-first mode).  ``s_k = H / (h_d r)`` is that
keyframe's metres per map unit.  The per-keyframe scales are smoothed by a running median and
interpolated over the frames; :meth:`MetricScale.apply` multiplies each relative motion of a
trajectory by the scale at its frame, so a map whose unit drifts comes out in metres throughout.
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

    def __init__(self, height: float, smooth: int = 9):
        self.height = float(height)
        self.smooth = int(smooth)
        self.frames: list[int] = []
        self.map_scales: list[float] = []     # metres per map unit, per keyframe
        self.depth_scales: list[float] = []   # metres per depth unit, per keyframe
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

    def per_frame(self, n: int, which: str = "map") -> np.ndarray | None:
        """The smoothed scale at frames 0..n-1 (held before the first and after the last keyframe)."""
        if not self.frames:
            return None
        s = np.asarray(self.map_scales if which == "map" else self.depth_scales)
        h = self.smooth // 2
        smoothed = np.array([np.median(s[max(0, k - h):k + h + 1]) for k in range(len(s))])
        return np.interp(np.arange(n), np.asarray(self.frames, float), smoothed)

    def apply(self, poses: np.ndarray, which: str = "map") -> np.ndarray:
        """``poses`` (n, 4, 4) with every relative motion's translation times the scale at its frame."""
        s = self.per_frame(len(poses), which)
        if s is None:
            return poses
        rel = se3.relative(poses[:-1], poses[1:])
        rel[:, :3, 3] *= s[1:, None]
        return se3.chain(rel, start=poses[0])

    def stats(self) -> dict:
        ms = np.asarray(self.map_scales)
        return {"camera_height_m": self.height, "metric_keyframes": len(self), "metric_attempts": self.attempts,
                "metric_scale": float(np.median(ms)) if len(ms) else None,
                "metric_scale_spread": float(np.percentile(ms, 90) / np.percentile(ms, 10)) if len(ms) > 2 else None}
