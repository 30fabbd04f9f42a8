"""The KITTI odometry devkit metric (``evaluate_odometry.cpp``), written out and vectorised.

* Path length ``dist[i]`` = cumulative ground-truth distance travelled up to pose i, accumulated in
  single precision like the devkit's ``vector<float>``.  This decides which frame ends a segment;
  r_err is sensitive to it (KITTI 00 ORB: 4.42183e-5 rad/m as the devkit; a double-precision sum
  gives 4.42145e-5).
* Segments: a first frame every 10 frames; lengths 100, 200, ..., 800 m; the last frame is the
  first index j with ``dist[j] > dist[first] + len`` (segments running past the end are dropped).
* Error of a segment: ``E = (dT_est)^-1 dT_gt`` with ``dT = T_first^-1 T_last``, using true matrix
  inverses (as the devkit's ``Matrix::inv``): pose files are printed with few digits, so their
  rotations are not exactly orthonormal, and ``R^T`` in place of the inverse shifts small angles;
  ``t_err = ||trans(E)|| / len`` and ``r_err = acos(clamp(0.5 (tr(R_E) - 1), -1, 1)) / len``.
* The figures are averages over all segments (``t_err_percent`` = 100 x mean t_err,
  ``r_err_rad_per_m`` = mean r_err, ``r_err_deg_per_100m`` = its value in degrees per 100 m),
  and the same per segment length.

* Frame-indexed estimates (frames missing): first frames every 10 frames of the FULL ground truth,
  distances over the full ground truth, and a segment counts only when the estimate has both its
  first and its last frame (the kitti-odom-eval rule).

Two families of alignment (``align``):

* the devkit's own (``none``) and evo's Umeyama on the common frames (``se3``, ``sim3``), applied to
  the estimate before the segments; float32 distances, as the C++ devkit;
* the kitti-odom-eval toolbox's (``7dof``, ``6dof``, ``scale``, ``scale_7dof``), see
  :func:`odom_eval_pair`: both trajectories re-based to the estimate's first frame, then
  ``7dof``  Umeyama with scale on the common frames' positions, applied (scale, then rotation and
            translation);
  ``6dof``  Umeyama without scale, applied;
  ``scale`` the least-squares scale ``sum(x . y) / sum(x . x)`` of the re-based positions, applied
            to the translations;
  ``scale_7dof`` Umeyama with scale, of which only the scale is applied;
  then the segment metric (float64 distances, as the toolbox's Python), the toolbox's ATE (rmse of
  the position errors of the aligned, re-based trajectories) and its RPE (mean translation and
  rotation error of consecutive frame pairs, ``E = (G_i^-1 G_i+1)^-1 (P_i^-1 P_i+1)``).

Only the scale of an alignment changes relative motions; the re-basing and rigid parts matter for
the toolbox's ATE only.
"""

from __future__ import annotations

import logging

import numpy as np

from ..data.trajectory import Trajectory
from ..errors import InputError
from .ate import EvoPair, align_pair, associate, umeyama_fit

logger = logging.getLogger(__name__)

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10

DEVKIT_ALIGN = ("none", "se3", "sim3")
ODOM_EVAL_ALIGN = ("7dof", "6dof", "scale", "scale_7dof")
KITTI_ALIGN_MODES = DEVKIT_ALIGN + ODOM_EVAL_ALIGN


def check_kitti_align(align: str) -> str:
    if align not in KITTI_ALIGN_MODES:
        raise InputError(f"unknown KITTI metric alignment {align!r} (one of {', '.join(KITTI_ALIGN_MODES)})")
    return align


def protocol_name(align: str) -> str:
    """How a report names the KITTI metric's protocol for ``align``."""
    check_kitti_align(align)
    if align in ODOM_EVAL_ALIGN:
        return f"kitti-odom-eval {align}"
    return "KITTI devkit" + ("" if align == "none" else f", evo {align} alignment")


def path_distances(poses: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Cumulative distance travelled (N,) of ``T_w_i`` (N, 4, 4), starting at 0.

    ``float32`` (the devkit): each step's length is computed in double precision and the running sum
    kept in float32 (``vector<float>``); of the single-precision variants tried, this one reproduces
    the reference devkit figures of KITTI 00 ORB-SLAM2 to every printed digit.  ``float64``: the
    running sum in double precision (the kitti-odom-eval toolbox).
    """
    steps = np.linalg.norm(np.diff(np.asarray(poses, dtype=np.float64)[:, :3, 3], axis=0), axis=1)
    if dtype == np.float64:
        return np.concatenate([np.zeros(1), np.cumsum(steps)])
    return np.concatenate([np.zeros(1, np.float32), np.add.accumulate(steps.astype(np.float32), dtype=np.float32)])


def segment_errors(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    lengths=LENGTHS,
    step: int = STEP_FRAMES,
    present: np.ndarray | None = None,
    dtype=np.float32,
) -> dict[str, np.ndarray]:
    """All devkit segments of equal-length pose sequences (N, 4, 4) ``T_w_i``.

    ``present`` (N,) bool marks the frames the estimate has (default: all); a segment counts only
    when its first and last frame are present.  First frames, lengths and last frames come from
    the ground truth alone.  ``dtype``: the precision of the path distances (float32 as the C++
    devkit, float64 as the kitti-odom-eval toolbox).

    Returns arrays over the S segments: ``first``, ``last`` (frame ids), ``length`` (m),
    ``t_err`` (per metre, unitless) and ``r_err`` (rad per metre).
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    if gt.shape != est.shape:
        raise ValueError(f"pose arrays differ in shape: {gt.shape} and {est.shape}")
    dist = path_distances(gt, dtype)
    firsts = np.arange(0, len(gt), step)
    lens = np.asarray(lengths, dtype=dtype)
    f = np.repeat(firsts, len(lens))
    ln = np.tile(lens, len(firsts))
    # dist is non-decreasing: the first j with dist[j] > dist[f] + len (in the distances' precision)
    last = np.searchsorted(dist, (dist[f] + ln).astype(dtype), side="right")
    ok = last < len(gt)
    if present is not None:
        present = np.asarray(present, dtype=bool)
        ok &= present[f] & present[np.minimum(last, len(gt) - 1)]
    f, last = f[ok], last[ok]
    ln = ln[ok].astype(np.float64)
    d_gt = np.linalg.inv(gt[f]) @ gt[last]
    d_est = np.linalg.inv(est[f]) @ est[last]
    E = np.linalg.inv(d_est) @ d_gt
    t_err = np.linalg.norm(E[:, :3, 3], axis=1) / ln
    cos = 0.5 * (E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2] - 1.0)
    r_err = np.arccos(np.clip(cos, -1.0, 1.0)) / ln
    return {"first": f, "last": last, "length": ln, "t_err": t_err, "r_err": r_err}


def _figures(t_err: np.ndarray, r_err: np.ndarray) -> dict:
    if len(t_err) == 0:
        return {"t_err_percent": None, "r_err_deg_per_100m": None, "r_err_rad_per_m": None, "segments": 0}
    r = float(np.mean(r_err))
    return {
        "t_err_percent": float(100.0 * np.mean(t_err)),
        "r_err_deg_per_100m": float(np.degrees(r) * 100.0),
        "r_err_rad_per_m": r,
        "segments": int(len(t_err)),
    }


def kitti_metric_poses(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    lengths=LENGTHS,
    step: int = STEP_FRAMES,
    present: np.ndarray | None = None,
    dtype=np.float32,
) -> dict:
    """Devkit figures of two equal-length pose sequences (no alignment here); ``present`` and
    ``dtype`` as in :func:`segment_errors`.

    Returns ``t_err_percent``, ``r_err_deg_per_100m``, ``r_err_rad_per_m``, ``segments`` and
    ``per_length``: {"100": {same four keys}, ...} for the lengths that have segments.  With no
    segment at all (a path shorter than 100 m) the figures are None and ``segments`` 0.
    """
    seg = segment_errors(gt_poses, est_poses, lengths, step, present, dtype)
    out = _figures(seg["t_err"], seg["r_err"])
    per = {}
    for ln in lengths:
        sel = seg["length"] == ln
        if np.any(sel):
            per[f"{ln:g}"] = _figures(seg["t_err"][sel], seg["r_err"][sel])
    out["per_length"] = per
    return out


def _on_full_reference(pair: EvoPair, est_poses: np.ndarray, ref_poses: np.ndarray | None):
    """(ground truth (N, 4, 4), estimate poses placed on their frames (N, 4, 4), present (N,) bool,
    rows of the pairs in the ground truth (M,)).  Without ``ref_poses`` the pairs are the whole
    reference."""
    if ref_poses is None:
        gt = np.asarray(pair.ref.poses_se3, dtype=np.float64)
        rows = np.arange(len(gt))
    else:
        gt = np.asarray(ref_poses, dtype=np.float64)
        rows = np.asarray(pair.ref_ids)
    est_full = np.tile(np.eye(4), (len(gt), 1, 1))
    est_full[rows] = est_poses
    present = np.zeros(len(gt), dtype=bool)
    present[rows] = True
    return gt, est_full, present, rows


def kitti_metric_pair(pair: EvoPair, align: str = "none", ref_poses: np.ndarray | None = None) -> dict:
    """KITTI segment figures of an associated pair after aligning the estimate as asked.

    ``ref_poses``: the whole reference (N, 4, 4) when the pairs may miss frames (frame-indexed
    estimates): the segments are then laid over the whole reference.  ``align`` of the
    kitti-odom-eval toolbox -> :func:`odom_eval_pair`.  The result names its ``protocol``.
    """
    check_kitti_align(align)
    if align in ODOM_EVAL_ALIGN:
        return odom_eval_pair(pair, align, ref_poses)
    est, _, s = align_pair(pair, align)
    gt, est_full, present, _ = _on_full_reference(pair, np.asarray(est.poses_se3), ref_poses)
    out = kitti_metric_poses(gt, est_full, present=present)
    out["align"] = align
    out["scale"] = s
    out["protocol"] = protocol_name(align)
    return out


def _angle(E: np.ndarray) -> np.ndarray:
    """Rotation angles (rad) of (..., 4, 4) transforms, ``acos(clamp((tr R - 1) / 2))``."""
    return np.arccos(np.clip(0.5 * (np.trace(E[..., :3, :3], axis1=-2, axis2=-1) - 1.0), -1.0, 1.0))


def odom_eval_pair(pair: EvoPair, protocol: str = "7dof", ref_poses: np.ndarray | None = None) -> dict:
    """The kitti-odom-eval toolbox's evaluation of an associated KITTI pair (see the module docstring).

    Returns the segment figures (``t_err_percent``, ``r_err_deg_per_100m``, ``r_err_rad_per_m``,
    ``segments``, ``per_length``), ``ate_rmse`` (m), ``rpe_trans_mean`` (m), ``rpe_rot_mean_deg``,
    ``rpe_pairs``, ``scale`` (the scale applied), ``align`` and ``protocol``.  Fewer than 2 poses,
    or an estimate that does not move -> InputError naming the estimate.
    """
    if protocol not in ODOM_EVAL_ALIGN:
        raise InputError(f"unknown kitti-odom-eval alignment {protocol!r} (one of {', '.join(ODOM_EVAL_ALIGN)})")
    name = pair.est.name or "estimate"
    if pair.pairs < 2:
        raise InputError(f"cannot align the estimate ({protocol}): {pair.pairs} matched pose(s), need 2", name)
    est = np.asarray(pair.est.poses_se3, dtype=np.float64)
    gt_all = np.asarray(pair.ref.poses_se3 if ref_poses is None else ref_poses, dtype=np.float64)
    rows = np.arange(pair.pairs) if ref_poses is None else np.asarray(pair.ref_ids)
    # re-base both to the estimate's first frame
    est = np.linalg.inv(est[0]) @ est
    gt_all = np.linalg.inv(gt_all[rows[0]]) @ gt_all
    x, y = est[:, :3, 3].T, gt_all[rows, :3, 3].T
    if np.allclose(x, 0.0, atol=1e-12, rtol=0):
        raise InputError(f"cannot align the estimate ({protocol}): its positions do not change", name)
    if protocol == "scale":
        s = float(np.sum(x * y) / np.sum(x * x))
        est[:, :3, 3] *= s
    else:
        R, t, s = umeyama_fit(x, y, with_scale=protocol != "6dof")
        est[:, :3, 3] *= s
        if protocol in ("7dof", "6dof"):
            A = np.eye(4)
            A[:3, :3], A[:3, 3] = R, t
            est = A @ est
    gt = gt_all
    est_full = np.tile(np.eye(4), (len(gt), 1, 1))
    est_full[rows] = est
    present = np.zeros(len(gt), dtype=bool)
    present[rows] = True
    out = kitti_metric_poses(gt, est_full, present=present, dtype=np.float64)
    out["ate_rmse"] = float(np.sqrt(np.mean(np.sum((gt[rows, :3, 3] - est[:, :3, 3]) ** 2, axis=1))))
    frames = pair.frames if pair.frames is not None else np.arange(pair.pairs)
    k = np.flatnonzero(np.diff(frames) == 1)
    if len(k):
        gt_rel = np.linalg.inv(gt[rows[k]]) @ gt[rows[k + 1]]
        est_rel = np.linalg.inv(est[k]) @ est[k + 1]
        E = np.linalg.inv(gt_rel) @ est_rel
        out["rpe_trans_mean"] = float(np.mean(np.linalg.norm(E[:, :3, 3], axis=1)))
        out["rpe_rot_mean_deg"] = float(np.degrees(np.mean(_angle(E))))
    else:
        out["rpe_trans_mean"] = out["rpe_rot_mean_deg"] = None
    out["rpe_pairs"] = int(len(k))
    out["align"] = protocol
    out["scale"] = float(s)
    out["protocol"] = protocol_name(protocol)
    return out


def kitti_metric(ref: Trajectory, est: Trajectory, align: str = "none") -> dict:
    """KITTI t_err / r_err of KITTI-format trajectories: equal pose counts, or frame-indexed files
    (the estimate's frames inside the reference's), else InputError."""
    return kitti_metric_pair(associate(ref, est, "kitti"), align, ref.poses)
