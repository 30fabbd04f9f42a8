"""The gtsam training-time consistency check of the window composition.

For a batch's windows of adjacent predictions ``T_i->i+1`` the check builds each window's pose
graph in gtsam (:func:`lvo.graph.window.window_graph`: ``BetweenFactorPose3`` on the adjacent
predictions), composes every ``T_i->i+k`` with gtsam ``Pose3`` (:func:`lvo.graph.window.window_pairs`)
and compares the poses the loss warps with -- ``T_t->k`` from :func:`lvo.learn.losses.poses_to_target`
(torch) -- against them.  They must agree to ``tol`` (1e-5) in every matrix entry; the graph's
error at the composed initial values must be ~0.  With direct non-adjacent estimates the window's
consistency error (rotation in degrees, translation as a fraction of the distance) between the
direct ``T_0->k`` and the composed ones is reported (:func:`lvo.graph.window.window_consistency`).
"""

from __future__ import annotations

import numpy as np
import torch
from gtsam import Pose3

from ..graph.window import window_consistency, window_graph, window_pairs
from .losses import poses_to_target

TOLERANCE = 1e-5


class ConsistencyError(RuntimeError):
    """The torch window composition disagrees with gtsam's (a conventions bug)."""


def gtsam_target_poses(adjacent: np.ndarray, target: int) -> np.ndarray:
    """``T_t->k`` (n, 4, 4) for one window from gtsam compositions; ``adjacent`` (n-1, 4, 4)."""
    pairs = window_pairs(adjacent)
    n = len(adjacent) + 1
    out = np.empty((n, 4, 4))
    for k in range(n):
        if k == target:
            out[k] = np.eye(4)
        elif k > target:
            out[k] = pairs[(target, k)]
        else:
            out[k] = Pose3(pairs[(k, target)]).inverse().matrix()
    return out


def window_check(
    adjacent: torch.Tensor, target: int, direct: torch.Tensor | None = None, tol: float = TOLERANCE
) -> dict:
    """Check a batch of windows.

    Args:
        adjacent: (B, n-1, 4, 4) predicted ``T_i->i+1`` (any float dtype; the loss's own values).
        target: the loss's target index.
        direct: optional (B, n-2, 4, 4) direct ``T_0->k``, k = 2..n-1.
    Returns:
        dict with ``max_abs_diff`` (torch vs gtsam, over all entries), ``graph_error`` (largest
        gtsam graph error at the composed values), ``windows`` (B), and with ``direct``
        ``direct_rot_deg`` / ``direct_trans_frac`` (means over the batch's non-adjacent poses).
    Raises:
        ConsistencyError when the compositions differ by more than ``tol``.
    """
    with torch.no_grad():
        T_torch = poses_to_target(adjacent.detach(), target).double().cpu().numpy()
    A = adjacent.detach().double().cpu().numpy()
    diffs, graph_err = [], 0.0
    composed_0 = []
    for b in range(A.shape[0]):
        graph, initial = window_graph(A[b])
        graph_err = max(graph_err, float(graph.error(initial)))
        T_g = gtsam_target_poses(A[b], target)
        diffs.append(np.abs(T_g - T_torch[b]).max())
        pairs = window_pairs(A[b])
        composed_0.append(np.stack([pairs[(0, k)] for k in range(2, A.shape[1] + 1)]) if A.shape[1] >= 2 else None)
    out = {"max_abs_diff": float(max(diffs)), "graph_error": graph_err, "windows": int(A.shape[0])}
    if out["max_abs_diff"] > tol:
        raise ConsistencyError(
            f"torch window composition differs from gtsam's by {out['max_abs_diff']:.3g} (tolerance {tol})"
        )
    if direct is not None and A.shape[1] >= 2:
        D = direct.detach().double().cpu().numpy()
        rot, frac = window_consistency(
            D, np.stack([c for c in composed_0 if c is not None])
        )  # all set: A.shape[1] >= 2
        out["direct_rot_deg"] = float(np.mean(rot))
        out["direct_trans_frac"] = float(np.mean(frac))
    return out
