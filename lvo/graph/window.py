"""Window graphs: one window's adjacent pose predictions, their composition and consistency.

A pose network sees a window of ``n`` consecutive frames and predicts the ``n-1`` adjacent
relative poses ``T_i->i+1`` (4x4, ``T_i->j := T_w_i^-1 T_w_j``, frame j expressed in frame i).
The non-adjacent poses of the window are composed from them left to right (the paper's design
equation)::

    T_a->b = T_a->a+1 @ T_a+1->a+2 @ ... @ T_b-1->b        for every a < b of the window

This module does that composition with gtsam ``Pose3`` (an implementation independent of the
numpy and torch ones in :mod:`lvo.geometry`), builds the window's own pose graph (a prior on
frame 0 and one ``BetweenFactorPose3(X(i), X(i+1))`` per adjacent prediction) and measures how
well direct non-adjacent estimates agree with composed ones.

Shapes: ``adjacent`` is ``(n-1, 4, 4)`` (a list of 4x4 arrays works too) or, for the batched
functions, ``(B, n-1, 4, 4)``.  Poses are float64 numpy arrays; nothing here imports torch.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np
from gtsam import Pose3
from gtsam.symbol_shorthand import X

from lvo.geometry import se3

logger = logging.getLogger(__name__)

__all__ = [
    "as_pose3",
    "compose_window_gtsam",
    "window_pairs",
    "window_graph",
    "optimize_window_graph",
    "window_consistency",
]


def as_pose3(T: np.ndarray) -> Pose3:
    """A 4x4 array -> gtsam Pose3 (float64; the rotation block must already be a rotation)."""
    return Pose3(np.asarray(T, dtype=np.float64))


def _adjacent_array(adjacent) -> np.ndarray:
    A = np.asarray(adjacent, dtype=np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or A.shape[0] < 1:
        raise ValueError(f"adjacent poses must have shape (n-1, 4, 4) with n >= 2, got {A.shape}")
    return A


def compose_window_gtsam(adjacent) -> np.ndarray:
    """Compose a window's adjacent poses with gtsam: T_0->k for k = 1..n-1.

    ``adjacent``: ``(n-1, 4, 4)`` holding ``T_i->i+1``, or batched ``(B, n-1, 4, 4)``.
    Returns ``(n-1, 4, 4)`` (or ``(B, n-1, 4, 4)``) with
    ``T_0->k = T_0->1 . T_1->2 . ... . T_k-1->k`` composed as gtsam ``Pose3`` products.
    This is the reference the trainer's consistency check compares with
    :func:`lvo.geometry.se3_torch.compose_window`.
    """
    A = np.asarray(adjacent, dtype=np.float64)
    if A.ndim == 4:
        return np.stack([compose_window_gtsam(a) for a in A])
    A = _adjacent_array(A)
    out = np.empty_like(A)
    acc = Pose3()
    for k, T in enumerate(A):
        acc = acc.compose(as_pose3(T))
        out[k] = acc.matrix()
    return out


def window_pairs(adjacent) -> dict[tuple[int, int], np.ndarray]:
    """Every relative pose of one window, composed with gtsam.

    ``adjacent``: ``(n-1, 4, 4)`` ``T_i->i+1``.  Returns ``{(a, b): T_a->b}`` (4x4) for all
    ``0 <= a < b <= n-1``, window-local frame indices: ``n(n-1)/2`` pairs, ``n-1`` of them
    adjacent (``b = a+1``, the predictions themselves) and the rest composed,
    ``T_a->b = T_a->a+1 . ... . T_b-1->b``.
    """
    A = _adjacent_array(adjacent)
    steps = [as_pose3(T) for T in A]
    n = len(steps) + 1
    out: dict[tuple[int, int], np.ndarray] = {}
    for a in range(n - 1):
        acc = Pose3()
        for b in range(a + 1, n):
            acc = acc.compose(steps[b - 1])
            out[(a, b)] = acc.matrix()
    return out


def window_graph(
    adjacent, rot_sigma: float = 0.01, trans_sigma: float = 0.05, prior_sigma: float = 1e-6
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The window's pose graph over window-local frames X(0..n-1).

    A ``PriorFactorPose3`` fixes X(0) at the identity (the window's own frame), and each
    adjacent prediction is a ``BetweenFactorPose3(X(i), X(i+1), T_i->i+1)`` with diagonal
    sigmas ``[rot_sigma]*3 + [trans_sigma]*3`` (gtsam order: rotation first).  The initial
    values are the composed poses ``T_0->k``.  Returns ``(graph, initial)``.
    """
    A = _adjacent_array(adjacent)
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, prior_sigma)))
    between_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot_sigma] * 3 + [trans_sigma] * 3))
    initial.insert(X(0), Pose3())
    composed = compose_window_gtsam(A)
    for i, T in enumerate(A):
        graph.add(gtsam.BetweenFactorPose3(X(i), X(i + 1), as_pose3(T), between_noise))
        initial.insert(X(i + 1), as_pose3(composed[i]))
    return graph, initial


def optimize_window_graph(adjacent, **sigmas) -> np.ndarray:
    """Solve :func:`window_graph` with Levenberg-Marquardt and return ``T_0->k`` for k = 0..n-1.

    Returns ``(n, 4, 4)`` (the first is the identity).  With only the adjacent factors the
    optimum is exactly the composition, so this is the graph form of
    :func:`compose_window_gtsam`; the pipeline extends such a graph with more factors.
    """
    A = _adjacent_array(adjacent)
    graph, initial = window_graph(A, **sigmas)
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return np.stack([result.atPose3(X(k)).matrix() for k in range(len(A) + 1)])


def window_consistency(direct, composed, eps: float = 1e-9):
    """Disagreement between direct and composed estimates of the same relative poses.

    ``direct`` and ``composed``: ``(..., 4, 4)``, e.g. a network's direct ``T_0->k`` and the
    composition of its adjacent predictions.  Returns ``(rotation_deg, translation_fraction)``,
    each of shape ``(...)`` (a float for single 4x4 inputs):

    * ``rotation_deg``: the angle of ``R_composed^T R_direct`` in degrees;
    * ``translation_fraction``: ``|t_direct - t_composed| / |t_composed|`` (the composed
      distance; ``eps`` guards a zero baseline).
    """
    D = np.asarray(direct, dtype=np.float64)
    C = np.asarray(composed, dtype=np.float64)
    if D.shape != C.shape or D.shape[-2:] != (4, 4):
        raise ValueError(f"direct {D.shape} and composed {C.shape} must both be (..., 4, 4)")
    R_err = np.swapaxes(C[..., :3, :3], -1, -2) @ D[..., :3, :3]
    rot_deg = np.degrees(se3.rotation_angle(R_err))
    dt = np.linalg.norm(D[..., :3, 3] - C[..., :3, 3], axis=-1)
    frac = dt / np.maximum(np.linalg.norm(C[..., :3, 3], axis=-1), eps)
    if D.ndim == 2:
        return float(rot_deg), float(frac)
    return rot_deg, frac
