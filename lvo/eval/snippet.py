"""Zhou et al.'s (SfMLearner) 5-frame snippet ATE, written out from the protocol.

For every snippet of L consecutive poses (L = 5; every start i with i + L - 1 inside the
sequence, so N - L + 1 snippets):

1. re-base both snippets to their first frame: ``T_0->k = T_w_0^-1 T_w_k`` (k = 0..L-1);
2. translate the prediction so the first positions coincide;
3. least-squares scale ``s = sum(gt . pred) / sum(pred . pred)`` over the xyz of the snippet;
4. error ``sqrt(sum_k ||s pred_k - gt_k||^2) / L`` (the root of the *sum*, divided by L).

Rotation is not scored.  The figures are the mean and the (population) std of the per-snippet
errors, in metres.  A prediction with no motion at all (sum(pred . pred) = 0) gets s = 0.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import numpy as np

from ..data.trajectory import Trajectory
from ..geometry import se3
from .ate import associate

logger = logging.getLogger(__name__)

SNIPPET_LENGTH = 5


def local_snippets(poses: np.ndarray, length: int = SNIPPET_LENGTH) -> np.ndarray:
    """All overlapping snippets of ``poses`` (N, 4, 4) ``T_w_i``, re-based to their first frame.

    Returns (M, length, 4, 4) with ``out[i, k] = T_w_i^-1 T_w_i+k`` = T_i->i+k, M = N - length + 1
    (0 snippets, shape (0, length, 4, 4), when N < length).
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    m = len(poses) - length + 1
    if m <= 0:
        return np.zeros((0, length, 4, 4))
    idx = np.arange(m)[:, None] + np.arange(length)[None, :]
    first_inv = se3.invert(poses[:m])
    return first_inv[:, None] @ poses[idx]


def snippet_errors(pred_snippets: np.ndarray, gt_snippets: np.ndarray) -> np.ndarray:
    """Per-snippet errors (M,) of predicted against ground-truth snippets, both (M, L, 4, 4).

    Each snippet may be given in any frame (absolute ``T_w_k`` or already local ``T_0->k``):
    both are re-based to their own first pose first.
    """
    pred = np.asarray(pred_snippets, dtype=np.float64)
    gt = np.asarray(gt_snippets, dtype=np.float64)
    if pred.ndim != 4 or pred.shape[-2:] != (4, 4) or pred.shape != gt.shape:
        raise ValueError(f"snippets must be (M, L, 4, 4) of equal shape, got {pred.shape} and {gt.shape}")
    length = pred.shape[1]
    pred = se3.invert(pred[:, :1]) @ pred
    gt = se3.invert(gt[:, :1]) @ gt
    p = pred[:, :, :3, 3]
    g = gt[:, :, :3, 3]
    p = p + (g[:, :1] - p[:, :1])  # first positions coincide
    num = np.einsum("mkc,mkc->m", g, p)
    den = np.einsum("mkc,mkc->m", p, p)
    s = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    res = s[:, None, None] * p - g
    return np.sqrt(np.einsum("mkc,mkc->m", res, res)) / length


def _summary(err: np.ndarray, length: int) -> dict:
    if len(err) == 0:
        return {"mean": None, "std": None, "count": 0, "length": length}
    return {"mean": float(np.mean(err)), "std": float(np.std(err)), "count": int(len(err)), "length": length}


def snippet_ate_from_snippets(
    pred_snippets: Sequence[np.ndarray] | np.ndarray, gt_snippets: Sequence[np.ndarray] | np.ndarray
) -> dict:
    """Snippet ATE of explicit per-snippet predictions, e.g. straight from a pose-network window.

    ``pred_snippets``: a list of (L, 4, 4) local poses ``T_0->k`` (or an (M, L, 4, 4) array);
    ``gt_snippets``: the matching ground truth, local or absolute.  Returns
    ``{"mean", "std", "count", "length"}`` (metres; mean/std None when there is no snippet).
    """
    pred = np.asarray(
        list(pred_snippets) if not isinstance(pred_snippets, np.ndarray) else pred_snippets, dtype=np.float64
    )
    gt = np.asarray(list(gt_snippets) if not isinstance(gt_snippets, np.ndarray) else gt_snippets, dtype=np.float64)
    if pred.size == 0 and gt.size == 0:
        return _summary(np.zeros(0), SNIPPET_LENGTH)
    if len(pred) != len(gt):
        raise ValueError(f"{len(pred)} predicted snippets but {len(gt)} ground-truth snippets")
    return _summary(snippet_errors(pred, gt), pred.shape[1])


def snippet_ate_poses(
    ref_poses: np.ndarray, est_poses: np.ndarray, length: int = SNIPPET_LENGTH, frames: np.ndarray | None = None
) -> dict:
    """Snippet ATE of two equal-length pose sequences (N, 4, 4) ``T_w_i`` (pose k matches pose k).

    ``frames`` (N,), the frame index of each pose (frame-indexed files with missing frames): only
    snippets of ``length`` consecutive frames are scored."""
    ref_poses = np.asarray(ref_poses, dtype=np.float64).reshape(-1, 4, 4)
    est_poses = np.asarray(est_poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(ref_poses) != len(est_poses):
        raise ValueError(f"{len(est_poses)} estimated poses but {len(ref_poses)} reference poses")
    err = snippet_errors(local_snippets(est_poses, length), local_snippets(ref_poses, length))
    if frames is not None and len(err):
        frames = np.asarray(frames)
        err = err[frames[length - 1 :] - frames[: len(err)] == length - 1]
    return _summary(err, length)


def snippet_ate(
    ref: Trajectory, est: Trajectory, fmt: str = "kitti", max_diff: float = 0.01, length: int = SNIPPET_LENGTH
) -> dict:
    """Snippet ATE of trajectory ``est`` against ``ref`` after the same association as the ATE
    (KITTI: pose k with pose k; TUM: evo's timestamp association, snippets over matched poses).
    No global alignment: the per-snippet scale is the protocol's only alignment."""
    pair = associate(ref, est, fmt, max_diff)
    return snippet_ate_poses(ref.poses[pair.ref_ids], est.poses[pair.est_ids], length)


# --- the "Mean Odom" baseline of SfMLearner's Table 3 -------------------------------------------


def mean_motion(trajectories: Iterable[Trajectory | np.ndarray]) -> np.ndarray:
    """Mean per-frame motion T_i->i+1 (4, 4) over all adjacent pairs of the given trajectories
    (e.g. the training sequences): the mean of the pose vectors ``[t, axis-angle]``."""
    vecs = []
    for traj in trajectories:
        poses = traj.poses if isinstance(traj, Trajectory) else np.asarray(traj, dtype=np.float64)
        if len(poses) >= 2:
            vecs.append(se3.mat_to_vec(se3.relative(poses[:-1], poses[1:])))
    if not vecs:
        raise ValueError("mean_motion needs at least one trajectory with two poses")
    return se3.vec_to_mat(np.concatenate(vecs).mean(axis=0))


def constant_motion_snippets(motion: np.ndarray, count: int, length: int = SNIPPET_LENGTH) -> np.ndarray:
    """``count`` identical snippets (count, length, 4, 4) of a constant per-frame motion chained:
    pose k is ``motion^k`` (T_0->k)."""
    one = se3.chain(np.repeat(np.asarray(motion, dtype=np.float64)[None], length - 1, axis=0))
    return np.repeat(one[None], count, axis=0)


def mean_odometry_snippet_ate(ref: Trajectory | np.ndarray, motion: np.ndarray, length: int = SNIPPET_LENGTH) -> dict:
    """Snippet ATE of the constant-motion baseline (``motion`` = :func:`mean_motion` of the training
    set) against every snippet of ``ref``."""
    poses = ref.poses if isinstance(ref, Trajectory) else np.asarray(ref, dtype=np.float64)
    gt = local_snippets(poses, length)
    return _summary(snippet_errors(constant_motion_snippets(motion, len(gt), length), gt), length)
