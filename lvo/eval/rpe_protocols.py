"""Relative pose error as each community publishes it, chosen by name (``--rpe``):

* ``evo``: ``evo_rpe`` (translation part and rotation angle), frame pairs ``delta`` frames apart,
  rmse; :func:`lvo.eval.ate.rpe_from_pair`.
* ``kitti``: the kitti-odom-eval toolbox's, consecutive frame pairs (``delta`` = 1 frame) of the
  aligned estimate, ``E = (G_i^-1 G_j)^-1 (P_i^-1 P_j)``, the MEAN of ``||trans(E)||`` (m) and of
  its rotation angle (deg).
* ``tum``: TUM RGB-D's ``evaluate_rpe.py --fixed_delta --delta 1 --delta_unit s``: for each
  estimate pose i, j = the estimate pose nearest in time to ``t_i + delta`` (pairs whose j is the
  estimate's last pose are skipped, as the script does); each end is matched to the nearest
  ground-truth stamp, and the pair dropped when either is more than twice the median ground-truth
  interval away; ``E = (scale(P_j^-1 P_i))^-1 (G_j^-1 G_i)``; the RMSE of ``||trans(E)||`` (m per
  ``delta`` s, m/s with the default) and of the angle (deg/s).  The script's random sampling
  above 10,000 pairs is not done: every pair is used.  ``scale`` is the scale of the ATE
  alignment (1 without scale), the script's ``--scale``; the rigid part cancels in relative motions.

Every function returns the same keys: ``trans_rmse``, ``trans_mean``, ``trans_max`` (m),
``rot_rmse_deg``, ``rot_mean_deg``, ``rot_max_deg``, ``pairs``, plus ``protocol``, ``statistic``
(the one the protocol publishes: rmse or mean), ``trans`` and ``rot_deg`` (that statistic),
``delta`` and ``delta_unit``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..data.trajectory import Trajectory
from ..errors import InputError
from .ate import EvoPair, rpe_from_pair, where

logger = logging.getLogger(__name__)

RPE_PROTOCOLS = ("evo", "kitti", "tum")
_STATISTIC = {"evo": "rmse", "kitti": "mean", "tum": "rmse"}


def check_rpe(protocol: str) -> str:
    if protocol not in RPE_PROTOCOLS:
        raise InputError(f"unknown RPE protocol {protocol!r} (one of {', '.join(RPE_PROTOCOLS)})")
    return protocol


def _angles(E: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip(0.5 * (np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0), -1.0, 1.0))


def _figures(trans: np.ndarray, rot_rad: np.ndarray, protocol: str, delta, unit: str) -> dict:
    stat = _STATISTIC[protocol]
    out: dict[str, Any]
    if len(trans) == 0:
        out = {
            k: None
            for k in (
                "trans_rmse",
                "trans_mean",
                "trans_max",
                "rot_rmse_deg",
                "rot_mean_deg",
                "rot_max_deg",
                "trans",
                "rot_deg",
            )
        }
        out["pairs"] = 0
    else:
        rot = np.degrees(rot_rad)
        out = {
            "trans_rmse": float(np.sqrt(np.mean(trans**2))),
            "trans_mean": float(np.mean(trans)),
            "trans_max": float(np.max(trans)),
            "rot_rmse_deg": float(np.sqrt(np.mean(rot**2))),
            "rot_mean_deg": float(np.mean(rot)),
            "rot_max_deg": float(np.max(rot)),
            "pairs": int(len(trans)),
        }
        out["trans"], out["rot_deg"] = out[f"trans_{stat}"], out[f"rot_{stat}_deg"]
    out.update(protocol=protocol, statistic=stat, delta=delta, delta_unit=unit)
    return out


def rpe_evo(pair: EvoPair, aligned_est, delta: int = 1) -> dict:
    """evo's RPE (rmse) at ``delta`` frames; see :func:`lvo.eval.ate.rpe_from_pair`."""
    out = rpe_from_pair(pair, aligned_est, int(delta))
    out.update(
        protocol="evo",
        statistic="rmse",
        trans=out["trans_rmse"],
        rot_deg=out["rot_rmse_deg"],
        delta=int(delta),
        delta_unit="frames",
    )
    return out


def rpe_kitti(pair: EvoPair, aligned_est, delta: int = 1) -> dict:
    """kitti-odom-eval's RPE: pairs of frames ``delta`` apart (both present), MEAN errors."""
    frames = pair.frames if pair.frames is not None else np.arange(pair.pairs)
    P = np.asarray(aligned_est.poses_se3, dtype=np.float64)
    Q = np.asarray(pair.ref.poses_se3, dtype=np.float64)
    # pair k with the pair whose frame is delta later, if the estimate has it
    j = np.searchsorted(frames, frames + int(delta))
    ok = j < len(frames)
    i, j = np.flatnonzero(ok), j[ok]
    keep = frames[j] == frames[i] + int(delta)
    i, j = i[keep], j[keep]
    E = np.linalg.inv(np.linalg.inv(Q[i]) @ Q[j]) @ (np.linalg.inv(P[i]) @ P[j])
    return _figures(np.linalg.norm(E[:, :3, 3], axis=1), _angles(E), "kitti", int(delta), "frames")


def _nearest(sorted_stamps: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the nearest stamp (ties to the earlier) for each of ``t``."""
    k = np.clip(np.searchsorted(sorted_stamps, t), 1, max(len(sorted_stamps) - 1, 1))
    if len(sorted_stamps) == 1:
        return np.zeros(len(t), dtype=int)
    earlier = np.abs(t - sorted_stamps[k - 1]) <= np.abs(sorted_stamps[k] - t)
    return np.where(earlier, k - 1, k)


def rpe_tum(ref: Trajectory, est: Trajectory, scale: float = 1.0, delta: float = 1.0) -> dict:
    """TUM ``evaluate_rpe.py`` with ``--fixed_delta --delta <delta> --delta_unit s --scale <scale>``
    on the whole trajectories (no association beforehand: the script matches each end itself)."""
    for traj, role in ((ref, "reference"), (est, "estimate")):
        if traj.timestamps is None:
            raise InputError(f"the TUM RPE (--rpe tum) needs timestamps, the {role} has none", where(traj, role))
    if not (delta > 0):
        raise InputError(f"--delta must be > 0 seconds for --rpe tum, got {delta}")
    assert ref.timestamps is not None and est.timestamps is not None  # checked above
    go, eo = np.argsort(ref.timestamps, kind="stable"), np.argsort(est.timestamps, kind="stable")
    g_t, G = ref.timestamps[go], ref.poses[go]
    e_t, P = est.timestamps[eo], est.poses[eo]
    if len(g_t) < 2 or len(e_t) < 2:
        raise InputError("the TUM RPE needs at least 2 poses in each trajectory", where(est))
    n = len(e_t)
    i = np.arange(n)
    j = _nearest(e_t, e_t + float(delta))
    i, j = i[j != n - 1], j[j != n - 1]
    gi, gj = _nearest(g_t, e_t[i]), _nearest(g_t, e_t[j])
    max_dt = 2.0 * float(np.median(np.diff(g_t)))
    ok = (np.abs(g_t[gi] - e_t[i]) <= max_dt) & (np.abs(g_t[gj] - e_t[j]) <= max_dt)
    i, j, gi, gj = i[ok], j[ok], gi[ok], gj[ok]
    if len(i) < 2:
        raise InputError(
            f"no matching timestamp pairs {delta} s apart with the reference {where(ref, 'reference')}", where(est)
        )
    rel_est = np.linalg.inv(P[j]) @ P[i]
    rel_est[:, :3, 3] *= float(scale)
    E = np.linalg.inv(rel_est) @ (np.linalg.inv(G[gj]) @ G[gi])
    return _figures(np.linalg.norm(E[:, :3, 3], axis=1), _angles(E), "tum", float(delta), "s")


def relative_pose_error(
    protocol: str,
    pair: EvoPair,
    aligned_est,
    ref: Trajectory,
    est: Trajectory,
    scale: float = 1.0,
    delta: float | None = None,
) -> dict:
    """The RPE of ``protocol`` (see the module docstring).  ``pair``/``aligned_est``: the associated
    and aligned evo pair of the ATE (evo, kitti); ``ref``/``est``/``scale``: the whole trajectories
    and the alignment's scale (tum).  ``delta``: frames (evo, kitti; default 1) or seconds (tum;
    default 1.0)."""
    check_rpe(protocol)
    if protocol == "tum":
        return rpe_tum(ref, est, scale, 1.0 if delta is None else float(delta))
    d = 1 if delta is None else delta
    if float(d) != int(d) or int(d) < 1:
        raise InputError(f"--delta must be a whole number of frames >= 1 for --rpe {protocol}, got {d}")
    return (rpe_evo if protocol == "evo" else rpe_kitti)(pair, aligned_est, int(d))
