"""gtsam back end: window graphs, the keyframe smoother and its segments, the depth-prior factor, scale.

This room knows poses and factors (numpy, gtsam), never torch.

* :mod:`lvo.graph.window`: a window's adjacent predictions ``T_i->i+1``, their gtsam composition
  ``T_a->b`` for every pair, the window pose graph, the direct-vs-composed consistency metric.
* :mod:`lvo.graph.smoother`: :class:`KeyframeGraph` (X(id) nodes, L(id) landmarks),
  prior/between/window/projection/depth-prior/point-prior factors, robust kernels, validation
  before gtsam, iSAM2 (Cholesky, QR once Cholesky meets an indeterminate system) and a batch LM pass.
* :mod:`lvo.graph.config`: :class:`GraphConfig`; :mod:`lvo.graph.records`: pose validation and one
  record type per factor kind.
* :mod:`lvo.graph.segments`: :class:`SegmentedGraph`, a run's graph closed every
  ``segment_frames`` frames and continued from its last poses.
* :mod:`lvo.graph.noise`: sigmas of composed poses; robust kernels by name.
* :mod:`lvo.graph.factors`: the depth-prior ``CustomFactor`` (sigma = a + b d^2).
* :mod:`lvo.graph.scale`: the pose network's translation unit against the map's.

Conventions: ``T_w_i`` camera -> world; ``T_i->j = T_w_i^-1 T_w_j`` (the measurement of
``BetweenFactorPose3(X(i), X(j))``); sigma 6-vectors are gtsam's ``[rot]*3 + [trans]*3``.
"""

import logging

from lvo.graph.factors import depth_prior_error, depth_prior_factor, depth_sigma
from lvo.graph.noise import ROBUST_KERNELS, between_sigmas, make_robust
from lvo.graph.scale import ScaleTracker, scale_ratio, scale_translation
from lvo.graph.segments import SegmentedGraph
from lvo.graph.smoother import GraphConfig, KeyframeGraph, clean_pose, to_calibration
from lvo.graph.window import (
    compose_window_gtsam,
    optimize_window_graph,
    window_consistency,
    window_graph,
    window_pairs,
)

logger = logging.getLogger(__name__)

__all__ = [
    "GraphConfig",
    "KeyframeGraph",
    "SegmentedGraph",
    "clean_pose",
    "to_calibration",
    "compose_window_gtsam",
    "window_pairs",
    "window_graph",
    "optimize_window_graph",
    "window_consistency",
    "between_sigmas",
    "make_robust",
    "ROBUST_KERNELS",
    "depth_prior_factor",
    "depth_prior_error",
    "depth_sigma",
    "scale_ratio",
    "scale_translation",
    "ScaleTracker",
]
