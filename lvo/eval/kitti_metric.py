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

No alignment unless asked (``align`` = none|se3|sim3|scale, evo's Umeyama on positions, applied
to the estimate first); only the scale of an alignment changes relative motions.
"""
from __future__ import annotations

import numpy as np

from ..data.trajectory import Trajectory
from .ate import EvoPair, align_pair, associate

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative distance travelled (N,) float32 of ``T_w_i`` (N, 4, 4), starting at 0.

    Each step's length is computed in double precision and the running sum kept in float32
    (``vector<float>``); of the single-precision variants tried, this one reproduces the reference
    devkit figures of KITTI 00 ORB-SLAM2 to every printed digit.
    """
    steps = np.linalg.norm(np.diff(np.asarray(poses, dtype=np.float64)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([np.zeros(1, np.float32), np.add.accumulate(steps.astype(np.float32), dtype=np.float32)])


def segment_errors(gt_poses: np.ndarray, est_poses: np.ndarray, lengths=LENGTHS,
                   step: int = STEP_FRAMES) -> dict[str, np.ndarray]:
    """All devkit segments of equal-length pose sequences (N, 4, 4) ``T_w_i``.

    Returns arrays over the S segments: ``first``, ``last`` (frame ids), ``length`` (m),
    ``t_err`` (per metre, unitless) and ``r_err`` (rad per metre).
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    if gt.shape != est.shape:
        raise ValueError(f"pose arrays differ in shape: {gt.shape} and {est.shape}")
    dist = path_distances(gt)
    firsts = np.arange(0, len(gt), step)
    lens = np.asarray(lengths, dtype=np.float32)
    f = np.repeat(firsts, len(lens))
    ln = np.tile(lens, len(firsts))
    # dist is non-decreasing: the first j with dist[j] > dist[f] + len (float32, as the devkit)
    last = np.searchsorted(dist, (dist[f] + ln).astype(np.float32), side="right")
    ok = last < len(gt)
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
    return {"t_err_percent": float(100.0 * np.mean(t_err)), "r_err_deg_per_100m": float(np.degrees(r) * 100.0),
            "r_err_rad_per_m": r, "segments": int(len(t_err))}


def kitti_metric_poses(gt_poses: np.ndarray, est_poses: np.ndarray, lengths=LENGTHS,
                       step: int = STEP_FRAMES) -> dict:
    """Devkit figures of two equal-length pose sequences (no alignment here).

    Returns ``t_err_percent``, ``r_err_deg_per_100m``, ``r_err_rad_per_m``, ``segments`` and
    ``per_length``: {"100": {same four keys}, ...} for the lengths that have segments.  With no
    segment at all (a path shorter than 100 m) the figures are None and ``segments`` 0.
    """
    seg = segment_errors(gt_poses, est_poses, lengths, step)
    out = _figures(seg["t_err"], seg["r_err"])
    per = {}
    for ln in lengths:
        sel = seg["length"] == ln
        if np.any(sel):
            per[f"{ln:g}"] = _figures(seg["t_err"][sel], seg["r_err"][sel])
    out["per_length"] = per
    return out


def kitti_metric_pair(pair: EvoPair, align: str = "none") -> dict:
    """Devkit figures of an associated evo pair, after aligning the estimate as asked."""
    est, _, s = align_pair(pair, align)
    out = kitti_metric_poses(np.asarray(pair.ref.poses_se3), np.asarray(est.poses_se3))
    out["align"] = align
    out["scale"] = s
    return out


def kitti_metric(ref: Trajectory, est: Trajectory, align: str = "none") -> dict:
    """Devkit t_err / r_err of KITTI-format trajectories (equal pose counts, else InputError)."""
    return kitti_metric_pair(associate(ref, est, "kitti"), align)
