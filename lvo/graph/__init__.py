"""gtsam back end: window graphs, the keyframe smoother, the learned depth-prior factor, scale.

This room knows poses and factors (numpy, gtsam), never torch.

* :mod:`lvo.graph.window`: a window's adjacent predictions ``T_i->i+1``, their gtsam composition
  ``T_a->b`` for every pair, the window pose graph, the direct-vs-composed consistency metric.
* :mod:`lvo.graph.smoother`: :class:`KeyframeGraph` (X(id) keyframes, L(id) landmarks, S(0) scale),
  between/window/projection/depth-prior factors, robust kernels, per-factor weights, validation
  before gtsam, iSAM2 (QR) and a batch LM pass.
* :mod:`lvo.graph.noise`: sigmas from the config or from the spread of estimates; kernels by name.
* :mod:`lvo.graph.factors`: the depth-prior ``CustomFactor`` (sigma = a + b d^2).
* :mod:`lvo.graph.scale`: how depth scale and pose scale are tied together (read its docstring).

Conventions: ``T_w_i`` camera -> world; ``T_i->j = T_w_i^-1 T_w_j`` (the measurement of
``BetweenFactorPose3(X(i), X(j))``); sigma 6-vectors are gtsam's ``[rot]*3 + [trans]*3``.
"""
from lvo.graph.factors import depth_prior_error, depth_prior_factor, depth_sigma
from lvo.graph.noise import ROBUST_KERNELS, between_sigmas, make_robust, sigmas_from_spread
from lvo.graph.scale import ScaleTracker, scale_ratio, scale_translation
from lvo.graph.smoother import GraphConfig, KeyframeGraph, clean_pose
from lvo.graph.window import (
    compose_window_gtsam,
    optimize_window_graph,
    window_consistency,
    window_graph,
    window_pairs,
)

__all__ = [
    "GraphConfig", "KeyframeGraph", "clean_pose",
    "compose_window_gtsam", "window_pairs", "window_graph", "optimize_window_graph", "window_consistency",
    "between_sigmas", "sigmas_from_spread", "make_robust", "ROBUST_KERNELS",
    "depth_prior_factor", "depth_prior_error", "depth_sigma",
    "scale_ratio", "scale_translation", "ScaleTracker",
]
