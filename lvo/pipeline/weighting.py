"""Network priors weighted by how well they agree with the feature geometry, and the map's unit.

The running median disagreement between the network's ``T_t-1->t`` and the PnP relative pose
(rotation angle, translation difference) over recent frames sets a sigma multiplier
``max(1, rot_err / rot_sigma, trans_err / trans_sigma)`` for every new network factor; the running
median of ``|log(z_map / d_net)|`` on re-observed landmarks inflates the depth-prior sigmas
likewise.  Out of the networks' domain the multipliers grow and the geometry dominates.  The
PnP relative translation is loosened beside the network's factors (``geometry_trans_sigma_fused``)
so that the network's translations carry the map's scale, less so as the network's rotations
disagree with PnP beyond their nominal sigma (:meth:`Weighting.fused_geometry_trans_sigma`).  The
constant-velocity prediction (the last PnP step) is measured against the next PnP step in the same
way: its multiplier sets the sigmas of the bridge over frames PnP lost, so beside the network's
factors there the better predictor of the two carries the frames.

In full mode each source's own noise is also measured (and reported), per
tangent component (rotation vector, translation), over the last ``weighting.noise_window`` frame
pairs that both the network and PnP estimated (:class:`MeasuredNoise`): the true motion is common
to both and changes smoothly, their noises are independent, so in the frame-to-frame differences
``Da`` (network) and ``Db`` (PnP) ``var(Db) - cov(Da, Db)`` is twice the PnP noise variance (robust
variances: the median absolute deviation).  The network's variance is what its disagreement with
PnP leaves over, ``var(a - b) - sigma_PnP^2`` (its errors are correlated in time, so the
difference test alone under-reads it), at least its own frame-to-frame noise.  With
``weighting.noise: measured`` the network windows and the PnP between factors get these sigmas;
measured against the agreement weighting it won on the TUM sample and lost on synthetic 09/10
(docs/experiments.md), so it is not the default.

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
        self._median: float | None = None  # computed once per new value (read per factor)

    def add(self, v: float) -> None:
        if np.isfinite(v):
            self.values.append(float(v))
            self._median = None

    def median(self) -> float | None:
        if self._median is None and self.values:
            self._median = float(np.median(self.values))
        return self._median

    def __len__(self) -> int:
        return len(self.values)


def robust_var(x: np.ndarray) -> np.ndarray:
    """Per column: the variance a normal distribution with the column's median absolute deviation has."""
    m = np.median(x, axis=0)
    return (1.4826 * np.median(np.abs(x - m), axis=0)) ** 2


def difference_noise(dA: np.ndarray, dB: np.ndarray, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the noise variances of two sources measuring one smooth quantity, from their
    frame-to-frame differences ``dA``, ``dB``: the truth is common and the noises independent, so
    ``var(D) - cov(dA, dB)`` is twice a source's noise variance (robust variances; each at least
    ``floor`` before halving)."""
    cov = (robust_var(dA + dB) - robust_var(dA - dB)) / 4.0
    return np.maximum(robust_var(dA) - cov, floor) / 2.0, np.maximum(robust_var(dB) - cov, floor) / 2.0


class MeasuredNoise:
    """The network's and PnP's noise on the relative motion of consecutive frames, measured from
    the two alone (see the module docstring); sigmas in gtsam's tangent order (rotation, translation)."""

    def __init__(self, window: int, min_samples: int):
        self.pairs: deque = deque(maxlen=window)
        self.min_samples = min_samples
        self.net: np.ndarray | None = None
        self.geo: np.ndarray | None = None

    @staticmethod
    def tangent(T: np.ndarray) -> np.ndarray:
        return np.concatenate([se3.so3_log(T[:3, :3]), T[:3, 3]])

    def observe(self, t: int, T_net: np.ndarray, T_geo: np.ndarray) -> None:
        a, b = self.tangent(T_net), self.tangent(T_geo)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return
        self.pairs.append((t, a, b))
        self._estimate()

    def _estimate(self) -> None:
        ts = np.array([p[0] for p in self.pairs])
        A = np.array([p[1] for p in self.pairs])
        B = np.array([p[2] for p in self.pairs])
        consecutive = np.nonzero(np.diff(ts) == 1)[0]
        if len(consecutive) < self.min_samples:
            return
        dA, dB = A[consecutive + 1] - A[consecutive], B[consecutive + 1] - B[consecutive]
        net_white, geo = difference_noise(dA, dB, floor=1e-12)
        net = np.maximum(robust_var(A - B) - geo, net_white)
        self.geo, self.net = np.sqrt(geo), np.sqrt(net)

    def ready(self) -> bool:
        return self.net is not None


def _disagree(rot: RunningMedian, trans: RunningMedian, T_pred: np.ndarray, T_geo: np.ndarray) -> None:
    """Record how far a predicted relative pose is from the geometry's: rotation angle, translation distance."""
    rot.add(float(se3.rotation_angle(se3.invert(T_pred) @ T_geo)))
    trans.add(float(np.linalg.norm(T_pred[:3, 3] - T_geo[:3, 3])))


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
        # the constant-velocity prediction's disagreement with PnP: the bridge over lost frames
        self.cv_rot_dis, self.cv_trans_dis = RunningMedian(cfg.window), RunningMedian(cfg.window)
        self.depth_dis = RunningMedian(cfg.window * 10)
        # measured in full mode whatever sets the sigmas: the run reports it
        self.noise = MeasuredNoise(cfg.noise_window, cfg.min_samples) if full and use_net else None
        self.use_measured = cfg.noise == "measured"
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

    def observe_pair(self, T_net: np.ndarray, T_geo: np.ndarray, t: int | None = None) -> None:
        """The network's and the geometry's ``T_t-1->t`` of one frame pair (``t``: the later frame)."""
        if self.scale is not None and (self.running or len(self.scale) < self.scale_frames):
            self.scale.observe(T_net, T_geo)
        if self.scale_measured is not None:
            self.scale_measured.observe(T_net, T_geo)
        Tn = self.scaled(T_net)
        if self.noise is not None and t is not None:
            self.noise.observe(t, Tn, T_geo)
        _disagree(self.rot_dis, self.trans_dis, Tn, T_geo)

    def observe_velocity(self, T_cv: np.ndarray, T_geo: np.ndarray) -> None:
        """The constant-velocity prediction ``T_t-2->t-1`` and the geometry's ``T_t-1->t`` of one frame."""
        _disagree(self.cv_rot_dis, self.cv_trans_dis, T_cv, T_geo)

    def _multiplier(self, rot: RunningMedian, trans: RunningMedian | None = None) -> float | None:
        """``max(1, rot / rot_sigma, trans / trans_sigma)`` of running disagreements (without ``trans``:
        the rotation's alone), at most ``max_multiplier``; None before ``min_samples`` of them."""
        r = rot.median()
        t = trans.median() if trans is not None else 0.0
        if len(rot) < self.cfg.min_samples or r is None or t is None:
            return None
        gc = self.graph
        return float(min(max(1.0, r / gc.rot_sigma, t / (gc.trans_sigma * self.unit)), self.cfg.max_multiplier))

    def bridge_multiplier(self) -> float | None:
        """The constant-velocity bridge's sigma multiplier, None before it is measured."""
        return self._multiplier(self.cv_rot_dis, self.cv_trans_dis)

    def bridge_sigmas(self, rot: float, trans: float) -> tuple[np.ndarray, bool]:
        """``(sigmas, measured)`` of a constant-velocity bridge ``t-1 -> t``: the network factors' base
        sigmas loosened by the prediction's measured disagreement with PnP (so a bridge beside network
        factors is weighted against them by the same measure), else the configured ``rot``/``trans``."""
        m = self.bridge_multiplier()
        if m is None:
            return self.sigmas(rot, trans), False
        gc = self.graph
        return self.sigmas(gc.rot_sigma * m, gc.trans_sigma * m), True

    def observe_depth(self, z_map: float, z_net: float) -> None:
        self.depth_dis.add(float(abs(np.log(z_map / z_net))))

    def measured(self) -> bool:
        """The sources' measured noise (:class:`MeasuredNoise`) sets the sigmas."""
        return self.use_measured and self.noise is not None and self.noise.ready()

    def network_sigmas(self, rot: float, trans: float) -> tuple[np.ndarray, float]:
        """``(sigmas, multiplier)`` of one adjacent network prediction: the measured noise, else the
        configured sigmas (metres) loosened by the disagreement multiplier."""
        if self.measured():
            assert self.noise is not None and self.noise.net is not None
            return self.noise.net.copy(), 1.0
        return self.sigmas(rot, trans), self.net_multiplier()

    def network_rotation_noise(self) -> np.ndarray | None:
        """The network's measured rotation noise (rad, per axis of the rotation vector), None before
        it is measured (and outside full mode)."""
        if self.noise is None or self.noise.net is None:
            return None
        return self.noise.net[:3].copy()

    def geometry_sigmas(self, rot: float, trans: float) -> np.ndarray:
        """Sigmas of a PnP relative pose of consecutive frames: measured, else the configured ones."""
        if self.measured():
            assert self.noise is not None and self.noise.geo is not None
            return self.noise.geo.copy()
        return self.sigmas(rot, trans)

    def noise_stats(self) -> dict:
        if self.noise is None or self.noise.net is None or self.noise.geo is None:
            return {"noise_measured": False}
        u = self.unit
        return {
            "noise_measured": True,
            "noise_sets_sigmas": self.use_measured,
            "noise_network_rot_deg": np.degrees(self.noise.net[:3]).round(5).tolist(),
            "noise_network_trans_m": (self.noise.net[3:] / u).round(5).tolist(),
            "noise_pnp_rot_deg": np.degrees(self.noise.geo[:3]).round(5).tolist(),
            "noise_pnp_trans_m": (self.noise.geo[3:] / u).round(5).tolist(),
        }

    def net_multiplier(self) -> float:
        w = self.cfg
        if not self.full:
            return w.max_multiplier
        m = self._multiplier(self.rot_dis, self.trans_dis)
        return 1.0 if m is None else m

    def net_rotation_multiplier(self) -> float:
        """``max(1, rot_err / rot_sigma)``: the network's running rotation disagreement with PnP beyond its
        nominal sigma (1 before ``min_samples``).  Rotation is scale-free, so unlike the translation's
        this measure carries none of the monocular map's scale drift."""
        m = self._multiplier(self.rot_dis)
        return 1.0 if m is None else m

    def fused_geometry_trans_sigma(self, alone: float, fused: float) -> float:
        """The PnP translation's sigma beside the pose network's factors: ``fused`` (loose, so the
        network's translations set the drifting map's scale) divided by the network's rotation
        multiplier, at least ``alone``: a network whose rotations disagree with the geometry beyond
        their nominal sigma is out of its domain, and its translations are not trusted over PnP's."""
        return max(alone, fused / self.net_rotation_multiplier())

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
