"""Network priors weighted by how well they agree with the feature geometry, and the map's unit.

The running median disagreement between the network's ``T_t-1->t`` and the PnP relative pose
(rotation angle, translation difference) over recent frames sets a sigma multiplier
``max(1, rot_err / rot_sigma, trans_err / trans_sigma)`` for every new network factor; the running
median of ``|log(z_map / d_net)|`` on re-observed landmarks inflates the depth-prior sigmas
likewise.  Out of the networks' domain the multipliers grow and the geometry dominates.

Monocular maps have no metric unit: ``unit`` (map units per metre) is set at the first
initialization from the median initial landmark depth over ``tracking.nominal_depth``, and the
translation sigmas given in metres are scaled by it.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from ..geometry import se3
from ..graph.scale import ScaleTracker
from ..graph.smoother import GraphConfig
from .config import FusionConfig, WeightingConfig

logger = logging.getLogger(__name__)

__all__ = ["RunningMedian", "Weighting"]


class RunningMedian:
    """The median of the last ``n`` finite values."""

    def __init__(self, n: int):
        self.values: deque = deque(maxlen=n)

    def add(self, v: float) -> None:
        if np.isfinite(v):
            self.values.append(float(v))

    def median(self) -> float | None:
        return float(np.median(self.values)) if self.values else None

    def __len__(self) -> int:
        return len(self.values)


class Weighting:
    """Sigma multipliers and depth sigmas from measured disagreement; the network translation scale."""

    def __init__(
        self,
        cfg: WeightingConfig,
        graph: GraphConfig,
        fusion: FusionConfig,
        full: bool,
        use_net: bool,
        running_scale: bool = False,
    ):
        self.cfg, self.graph, self.full = cfg, graph, full
        self.unit = 1.0  # map units per metre (set at the first initialization)
        self.rot_dis, self.trans_dis = RunningMedian(cfg.window), RunningMedian(cfg.window)
        self.depth_dis = RunningMedian(cfg.window * 10)
        n_scale = fusion.network_scale_frames
        self.scale_frames = n_scale
        # running_scale: the map's unit is not the network's (sensor depth): the ratio is measured all along
        self.running = running_scale and use_net
        self.scale_measured = ScaleTracker(window=50) if use_net else None
        if self.running:
            self.scale: ScaleTracker | None = ScaleTracker(window=50, min_pairs=3)
        else:
            self.scale = ScaleTracker(window=n_scale, min_pairs=min(3, n_scale)) if use_net and n_scale > 0 else None

    def set_unit(self, depths: np.ndarray, nominal_depth: float) -> None:
        z = depths[np.isfinite(depths) & (depths > 0)]
        if len(z):
            self.unit = float(np.median(z)) / nominal_depth

    def sigmas(self, rot: float, trans: float) -> np.ndarray:
        """gtsam-order sigmas with the translation part in map units (metres x ``unit``)."""
        return np.array([rot] * 3 + [trans * self.unit] * 3)

    def net_scale(self) -> float:
        return 1.0 if self.scale is None else float(self.scale.scale)

    def scale_ready(self) -> bool:
        """Network translations can enter the graph: in the map's unit by training, or measured."""
        return not self.running or (self.scale is not None and len(self.scale) >= self.scale.min_pairs)

    def scaled(self, T_net: np.ndarray) -> np.ndarray:
        """A network relative pose with its translation in map units."""
        return se3.make(T_net[:3, :3], T_net[:3, 3] * self.net_scale())

    def observe_pair(self, T_net: np.ndarray, T_geo: np.ndarray) -> None:
        """The network's and the geometry's ``T_t-1->t`` of one frame pair."""
        if self.scale is not None and (self.running or len(self.scale) < self.scale_frames):
            self.scale.observe(T_net, T_geo)
        if self.scale_measured is not None:
            self.scale_measured.observe(T_net, T_geo)
        Tn = self.scaled(T_net)
        self.rot_dis.add(float(se3.rotation_angle(se3.invert(Tn) @ T_geo)))
        self.trans_dis.add(float(np.linalg.norm(Tn[:3, 3] - T_geo[:3, 3])))

    def observe_depth(self, z_map: float, z_net: float) -> None:
        self.depth_dis.add(float(abs(np.log(z_map / z_net))))

    def net_multiplier(self) -> float:
        w = self.cfg
        if not self.full:
            return w.max_multiplier
        rot, trans = self.rot_dis.median(), self.trans_dis.median()
        if len(self.rot_dis) < w.min_samples or rot is None or trans is None:
            return 1.0
        gc = self.graph
        m = max(1.0, rot / gc.rot_sigma, trans / (gc.trans_sigma * self.unit))
        return float(min(m, w.max_multiplier))

    def depth_sigma(self, d: float) -> float:
        gc = self.graph
        base = gc.depth_sigma_a * self.unit + gc.depth_sigma_b * d * d / self.unit
        med = self.depth_dis.median()
        if len(self.depth_dis) >= self.cfg.depth_min_samples and med is not None:
            base = max(base, 1.5 * med * d)
        return base

    def measured_scale(self) -> float | None:
        if self.scale_measured is None or len(self.scale_measured) < 3:
            return None
        return float(self.scale_measured.scale)
