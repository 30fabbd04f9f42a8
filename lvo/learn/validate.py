"""Validation of depth and pose networks against ground truth (synthetic world or KITTI odometry).

* Depth: the Eigen protocol with per-image median scaling (:func:`lvo.eval.depth.depth_metrics`:
  Garg crop, 1e-3 < gt < 80 m, clamp) on the frames' ground-truth depth maps.
* Pose: Zhou et al.'s 5-frame snippet ATE (:mod:`lvo.eval.snippet`) of the pose network's
  windows composed into 5-frame local tracks, next to the mean-odometry baseline (the mean
  training-set motion chained, SfMLearner's "Mean Odom").

A 5-frame snippet is covered by pose windows of n frames placed at the snippet's start and every
``n-1`` frames after it (the last window shifted back to end at the snippet's end); adjacent
pose ``T_j->j+1`` comes from the window that covers it first.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..data.kitti import KittiOdometrySequence
from ..eval.depth import depth_metrics
from ..eval.snippet import SNIPPET_LENGTH, constant_motion_snippets, local_snippets, snippet_ate_from_snippets
from ..geometry import se3


def evenly_spaced(lo: int, hi: int, count: int) -> list[int]:
    """Up to ``count`` distinct integers spread over [lo, hi)."""
    if hi <= lo or count <= 0:
        return []
    return sorted(set(np.linspace(lo, hi - 1, min(count, hi - lo)).round().astype(int).tolist()))


def evaluate_depth(predictor, sequence: KittiOdometrySequence, frames: Sequence[int], batch: int = 8) -> dict | None:
    """Eigen-protocol depth metrics (median scaling) over ``frames`` of ``sequence``; None without GT depth."""
    frames = [i for i in frames if sequence.depth(i) is not None] if sequence.has_depth else []
    if not frames:
        return None
    gts: list[np.ndarray] = []
    preds: list[np.ndarray] = []
    for j in range(0, len(frames), batch):
        chunk = frames[j : j + batch]
        imgs = np.stack([sequence[i].image for i in chunk])
        preds.extend(predictor.predict_depth(imgs))
        gts.extend(d for d in (sequence.depth(i) for i in chunk) if d is not None)  # frames with depth only
    return depth_metrics(gts, preds)


def snippet_windows(length: int, n: int) -> list[tuple[int, list[tuple[int, int]]]]:
    """Pose windows covering a snippet: [(window start offset, [(adjacent j of the snippet, index in window)])]."""
    if n > length:
        raise ValueError(f"a {n}-frame pose window does not fit a {length}-frame snippet")
    plan: dict[int, list[tuple[int, int]]] = {}
    for j in range(length - 1):
        w = min((j // (n - 1)) * (n - 1), length - n)
        plan.setdefault(w, []).append((j, j - w))
    return sorted(plan.items())


def predict_snippets(
    predictor, sequence: KittiOdometrySequence, starts: Sequence[int], length: int = SNIPPET_LENGTH, batch: int = 8
) -> np.ndarray:
    """Local 5-frame tracks (M, length, 4, 4) ``T_0->k`` from the pose network."""
    n = predictor.n_frames
    plan = snippet_windows(length, n)
    jobs = [(m, s + w) for m, s in enumerate(starts) for w, _ in plan]
    adj = {}
    for j in range(0, len(jobs), batch):
        chunk = jobs[j : j + batch]
        wins = np.stack([np.stack([sequence[f].image for f in range(a, a + n)]) for _, a in chunk])
        for (m, a), T in zip(chunk, predictor.predict_poses_batch(wins)):
            adj[(m, a)] = T
    out = np.empty((len(starts), length, 4, 4))
    for m, s in enumerate(starts):
        steps = np.empty((length - 1, 4, 4))
        for w, uses in plan:
            for jj, wi in uses:
                steps[jj] = adj[(m, s + w)][wi]
        out[m] = se3.chain(steps)
    return out


def evaluate_snippets(
    predictor,
    sequence: KittiOdometrySequence,
    starts: Sequence[int],
    mean_motion: np.ndarray | None = None,
    length: int = SNIPPET_LENGTH,
) -> dict | None:
    """Snippet ATE of the pose network (and the mean-odometry baseline) at ``starts``; None without GT."""
    gt_traj = sequence.ground_truth
    starts = [s for s in starts if s + length <= len(sequence)]
    if gt_traj is None or not starts:
        return None
    gt = local_snippets(gt_traj.poses, length)[starts]
    pred = predict_snippets(predictor, sequence, starts, length)
    out = {"net": snippet_ate_from_snippets(pred, gt)}
    if mean_motion is not None:
        out["mean_odometry"] = snippet_ate_from_snippets(constant_motion_snippets(mean_motion, len(starts), length), gt)
    return out
