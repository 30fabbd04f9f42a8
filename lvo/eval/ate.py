"""Full-trajectory ATE (APE on the translation) and per-frame RPE, computed with evo.

The numbers are those of ``evo_ape`` / ``evo_rpe`` with the same options:

* ``fmt="tum"``: both trajectories need timestamps; they are associated with
  ``evo.core.sync.associate_trajectories(ref, est, max_diff=...)`` (nearest time, the CLI's
  ``--t_max_diff``), exactly as ``evo_ape tum REF EST`` does.
* ``fmt="kitti"``: no association; the pose counts must be equal (``evo_ape kitti``).  Files with a
  frame index (13 numbers a line) are paired by frame instead: every frame of the estimate must be
  in the reference, and the frames of the estimate are the pairs.
* ``align``: ``"none"``, ``"se3"`` (``-a``), ``"sim3"`` (``-as``) or ``"scale"`` (``-s``), Umeyama
  on the positions of all associated poses; the estimate is scaled first, then transformed.

evo's ``align`` and ``main_ape.ape`` mutate the estimate in place, so everything here works
on deep copies: the caller's trajectories are never changed.  The Umeyama fit is evo's
(``PosePath3D.align`` -> ``evo.core.geometry.umeyama_alignment``); where evo refuses collinear
positions the rotation comes from scipy's ``Rotation.align_vectors`` (the same least-squares
problem; the roll about the line is free there).

Poses are ``T_w_i`` (4, 4), metres; the error of pose i is ``||t_est,i - t_ref,i||`` after
alignment (evo's ``PoseRelation.translation_part``).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..data.trajectory import Trajectory
from ..errors import InputError

if TYPE_CHECKING:  # evo is imported lazily (and quietly) at run time
    from evo.core.trajectory import PosePath3D

logger = logging.getLogger(__name__)

ALIGN_MODES = ("none", "se3", "sim3", "scale")
FORMATS = ("kitti", "tum")

_STAT_KEYS = ("rmse", "mean", "median", "std", "max", "min")


@functools.cache
def quiet_evo() -> None:
    """Import evo's settings once with stdout sent to stderr: on first use evo creates
    ``~/.evo/settings.json`` and announces it on stdout, which would corrupt our tables."""
    with contextlib.redirect_stdout(sys.stderr):
        import evo.tools.settings  # noqa: F401
    logging.getLogger("evo").setLevel(logging.WARNING)  # main_ape logs its table at INFO


def where(traj: Trajectory, default: str = "estimate") -> str:
    """The file a trajectory came from, for error messages (``meta['path']``, else its name)."""
    return str(traj.meta.get("path") or traj.name or default)


def check_align(align: str) -> str:
    if align not in ALIGN_MODES:
        raise InputError(f"unknown alignment {align!r} (one of {', '.join(ALIGN_MODES)})")
    return align


def _align_flags(align: str) -> tuple[bool, bool]:
    """evo's (align, correct_scale) for one of :data:`ALIGN_MODES`."""
    check_align(align)
    return {"none": (False, False), "se3": (True, False), "sim3": (True, True), "scale": (False, True)}[align]


@dataclass
class EvoPair:
    """A reference/estimate pair ready for evo metrics: equal length, pose k of one matches pose k
    of the other.  ``ref`` and ``est`` are evo ``PosePath3D`` / ``PoseTrajectory3D`` copies;
    ``ref_ids`` / ``est_ids`` index the matched poses in the original trajectories (M,);
    ``frames`` (KITTI only, None for TUM) holds the frame index of each pair (M,), increasing."""

    ref: PosePath3D
    est: PosePath3D
    ref_ids: np.ndarray
    est_ids: np.ndarray
    frames: np.ndarray | None = None

    @property
    def pairs(self) -> int:
        return int(self.ref.num_poses)


def _check_nonempty(traj: Trajectory, role: str) -> None:
    if len(traj) == 0:
        raise InputError(f"the {role} trajectory is empty", where(traj, role))
    if not np.all(np.isfinite(traj.poses)):
        raise InputError(f"the {role} trajectory has non-finite poses", where(traj, role))


def associate(ref: Trajectory, est: Trajectory, fmt: str = "kitti", max_diff: float = 0.01) -> EvoPair:
    """Pair the poses of ``ref`` and ``est`` as ``evo_ape <fmt>`` does.

    KITTI: the counts must be equal, else InputError naming the estimate's file.  TUM: both need
    timestamps; evo's nearest-time association within ``max_diff`` seconds (keyword-only API);
    no pair within ``max_diff`` -> InputError naming the estimate's file.
    """
    quiet_evo()
    from evo.core import sync

    _check_nonempty(ref, "reference")
    _check_nonempty(est, "estimate")
    if fmt == "kitti":
        if ref.frame_ids is None and est.frame_ids is None:
            if len(ref) != len(est):
                raise InputError(
                    f"KITTI format needs equal pose counts (or a frame index on each line): the estimate has "
                    f"{len(est)} poses, the reference {where(ref, 'reference')} has {len(ref)}",
                    where(est),
                )
            frames = np.arange(len(ref))
            ref_ids, est_ids = frames, frames.copy()
        else:
            missing = np.setdiff1d(est.frames, ref.frames)
            if missing.size:
                raise InputError(
                    f"frame {missing[0]} of the estimate is not in the reference {where(ref, 'reference')} "
                    f"({missing.size} frame(s) missing; the reference has frames {ref.frames[0]}..{ref.frames[-1]})",
                    where(est),
                )
            frames, ref_ids, est_ids = np.intersect1d(ref.frames, est.frames, assume_unique=True, return_indices=True)
        r = Trajectory(ref.poses[ref_ids], None, ref.name).to_evo()
        e = Trajectory(est.poses[est_ids], None, est.name).to_evo()
        r.name, e.name = ref.name or "reference", est.name or "estimate"
        return EvoPair(r, e, ref_ids, est_ids, frames)
    if fmt != "tum":
        raise InputError(f"unknown trajectory format {fmt!r} (kitti or tum)", where(est))
    for traj, role in ((ref, "reference"), (est, "estimate")):
        if traj.timestamps is None:
            raise InputError(f"TUM evaluation needs timestamps, the {role} has none", where(traj, role))
    if not (max_diff >= 0):
        raise InputError(f"--max-diff must be >= 0, got {max_diff}")
    r_full, e_full = ref.to_evo(), est.to_evo()
    r_full.name, e_full.name = ref.name or "reference", est.name or "estimate"
    try:
        r, e = sync.associate_trajectories(r_full, e_full, max_diff=float(max_diff))
    except sync.SyncException:
        raise InputError(
            f"no timestamp pairs with the reference {where(ref, 'reference')} within max-diff {max_diff} s", where(est)
        ) from None
    assert ref.timestamps is not None and est.timestamps is not None  # checked above
    ref_ids = _ids_of(ref.timestamps, r.timestamps)
    est_ids = _ids_of(est.timestamps, e.timestamps)
    return EvoPair(r, e, ref_ids, est_ids)


def _ids_of(all_stamps: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Indices into ``all_stamps`` of the (exactly copied) stamps ``chosen``."""
    order = np.argsort(all_stamps, kind="stable")
    pos = np.searchsorted(all_stamps[order], chosen, side="left")
    return order[np.clip(pos, 0, len(order) - 1)]


def collinear_alignment(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """The least-squares Sim(3)/SE(3) map of points x (3, n) onto y (3, n) -> (R, t, s) where evo's
    Umeyama refuses (collinear x: "Degenerate covariance rank").

    The rotation is scipy's ``Rotation.align_vectors`` of the centred points (Kabsch; about the line
    it is not determined and scipy's choice is kept); the scale is the least-squares one for that
    rotation, ``sum(y_c . R x_c) / sum(|x_c|^2)``, which is Umeyama's where Umeyama is defined.
    """
    import warnings

    from scipy.spatial.transform import Rotation

    mx, my = x.mean(axis=1), y.mean(axis=1)
    xc, yc = (x - mx[:, None]).T, (y - my[:, None]).T
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Optimal rotation is not uniquely")
        rot, _ = Rotation.align_vectors(yc, xc)
    R = rot.as_matrix()
    c = float(np.sum(yc * (xc @ R.T)) / np.sum(xc * xc)) if with_scale else 1.0
    return R, my - c * R @ mx, c


def umeyama_fit(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """evo's ``umeyama_alignment`` of x (3, n) onto y (3, n) -> (R, t, s), with
    :func:`collinear_alignment` where evo refuses collinear points (logged)."""
    from evo.core.geometry import GeometryException, umeyama_alignment

    try:
        R, t, s = umeyama_alignment(x, y, with_scale)
    except GeometryException as exc:
        if "Degenerate" not in str(exc):
            raise
        logger.info("collinear positions: least-squares alignment without evo's rank check")
        return collinear_alignment(x, y, with_scale)
    return R, t, float(s)


def align_pair(pair: EvoPair, align: str = "sim3") -> tuple[PosePath3D, np.ndarray, float]:
    """Align a deep copy of ``pair.est`` onto ``pair.ref`` with evo's ``align`` (Umeyama on positions).

    Returns ``(aligned evo trajectory, S (4, 4) Sim(3) [[sR, t], [0, 1]] applied to the estimate,
    scale s)``; S is the identity for ``"none"``.  Collinear positions, where evo refuses
    ("Degenerate covariance rank"), fall back to :func:`collinear_alignment` with a logged warning.
    Fewer than 2 pairs, or an estimate that does not move while a scale is asked for -> InputError
    naming the estimate.
    """
    from evo.core import lie_algebra as lie
    from evo.core.geometry import GeometryException

    do_align, correct_scale = _align_flags(align)
    est = copy.deepcopy(pair.est)
    if not (do_align or correct_scale):
        return est, np.eye(4), 1.0
    name = pair.est.name or "estimate"
    if pair.pairs < 2:
        raise InputError(f"cannot align the estimate ({align}): {pair.pairs} matched pose(s), need 2", name)
    only_scale = correct_scale and not do_align
    check_reference_moves(pair, align)
    if correct_scale and np.allclose(pair.est.positions_xyz, pair.est.positions_xyz[0], atol=1e-12, rtol=0):
        raise InputError(f"cannot align the estimate ({align}): its positions do not change", name)
    try:
        r, t, s = est.align(pair.ref, correct_scale=correct_scale, correct_only_scale=only_scale)
    except GeometryException as exc:
        if "Degenerate" not in str(exc):
            raise InputError(f"cannot align the estimate ({align}): {exc}", name) from None
        logger.info("%s: collinear positions, least-squares alignment without evo's rank check", name)
        r, t, s = collinear_alignment(pair.est.positions_xyz.T, pair.ref.positions_xyz.T, correct_scale)
        if correct_scale:
            est.scale(s)
        if not only_scale:
            est.transform(lie.se3(r, t))
    if only_scale:
        r, t = np.eye(3), np.zeros(3)
    return est, lie.sim3(r, t, s), float(s)


def check_reference_moves(pair: EvoPair, align: str) -> None:
    """Refuse to align to a reference that does not move: every estimate, shrunk onto its one point
    (Sim(3)) or moved onto it (SE(3)), would score an ATE of nothing but its own spread, or zero."""
    do_align, correct_scale = _align_flags(align)
    if not (do_align or correct_scale) or pair.pairs < 2:
        return
    ref = pair.ref.positions_xyz
    if np.allclose(ref, ref[0], atol=1e-9, rtol=0):
        raise InputError(
            f"the reference does not move over the {pair.pairs} matched poses: an ATE after {align} "
            "alignment would mean nothing (use --align none to measure the estimate's motion)",
            pair.ref.name or "reference",
        )


def ape_result(pair: EvoPair, align: str = "sim3"):
    """evo's ``main_ape.ape`` (translation part) on deep copies: the ``evo.core.result.Result`` that
    ``evo_ape --save_results`` stores (stats, info, error_array, trajectories, alignment)."""
    quiet_evo()
    from evo.core.geometry import GeometryException
    from evo.core.metrics import PoseRelation
    from evo.main_ape import ape

    do_align, correct_scale = _align_flags(align)
    ref, est = copy.deepcopy(pair.ref), copy.deepcopy(pair.est)
    if ref.name == est.name:
        ref.name = f"reference:{ref.name}"
    if (do_align or correct_scale) and pair.pairs < 2:
        align_pair(pair, align)  # raises the InputError
    check_reference_moves(pair, align)
    try:
        return ape(ref, est, PoseRelation.translation_part, align=do_align, correct_scale=correct_scale)
    except GeometryException as exc:
        if "Degenerate" not in str(exc):
            raise InputError(f"cannot compute APE ({align}): {exc}", pair.est.name or "estimate") from None
    # collinear positions: align with the fallback, then evo's APE on the aligned copy
    aligned, S, _ = align_pair(pair, align)
    aligned.name = est.name
    result = ape(ref, aligned, PoseRelation.translation_part)
    result.info["title"] = result.info["title"].replace("(not aligned)", f"({align} alignment, collinear fallback)")
    result.add_np_array("alignment_transformation_sim3", S)
    return result


def ate_from_result(result, pairs: int) -> dict:
    """The ATE figures from an evo APE Result: rmse, mean, median, std, max, min, pairs, scale."""
    out = {k: float(result.stats[k]) for k in _STAT_KEYS}
    S = result.np_arrays.get("alignment_transformation_sim3")
    out["pairs"] = int(pairs)
    out["scale"] = 1.0 if S is None else float(np.cbrt(np.linalg.det(np.asarray(S)[:3, :3])))
    return out


def ate(ref: Trajectory, est: Trajectory, fmt: str = "kitti", align: str = "sim3", max_diff: float = 0.01) -> dict:
    """Translation APE of ``est`` against ``ref`` (evo_ape numbers).

    Returns ``{"rmse", "mean", "median", "std", "max", "min"}`` in metres, ``"pairs"`` (matched
    poses) and ``"scale"`` (the Sim(3)/scale factor applied to the estimate, 1 otherwise).
    """
    pair = associate(ref, est, fmt, max_diff)
    return ate_from_result(ape_result(pair, align), pair.pairs)


def ate_errors(pair: EvoPair, align: str = "sim3") -> tuple[np.ndarray, PosePath3D]:
    """Per-pose translation errors (M,) after alignment, and the aligned evo estimate."""
    est, _, _ = align_pair(pair, align)
    err = np.linalg.norm(est.positions_xyz - pair.ref.positions_xyz, axis=1)
    return err, est


def frame_runs(frames: np.ndarray | None, n: int) -> list[tuple[int, int]]:
    """[(start, stop)] slices of the pairs whose frames are consecutive (one slice when ``frames``
    is None or has no gap)."""
    if frames is None or n == 0:
        return [(0, n)]
    cuts = np.flatnonzero(np.diff(frames) != 1) + 1
    edges = [0, *cuts.tolist(), n]
    return list(zip(edges[:-1], edges[1:]))


def rpe_from_pair(pair: EvoPair, aligned_est, delta: int = 1) -> dict:
    """evo's RPE (``evo_rpe --delta D --delta_unit f``) on an aligned pair.

    Returns ``{"trans_rmse", "trans_mean", "trans_max"}`` (m), ``{"rot_rmse_deg", "rot_mean_deg",
    "rot_max_deg"}`` and ``"pairs"``; the relative error is evo's
    ``E_i = (Q_i^-1 Q_i+d)^-1 (P_i^-1 P_i+d)``.  With frame-indexed KITTI files the pairs are
    ``delta`` frames apart: evo runs on each stretch of consecutive frames and the errors are
    pooled.  Fewer than ``delta + 1`` poses -> None figures.
    """
    from evo.core import metrics
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PosePath3D

    none = {
        "trans_rmse": None,
        "trans_mean": None,
        "trans_max": None,
        "rot_rmse_deg": None,
        "rot_mean_deg": None,
        "rot_max_deg": None,
        "pairs": 0,
        "delta_frames": delta,
    }
    runs = [(a, b) for a, b in frame_runs(pair.frames, pair.pairs) if b - a > delta]
    if not runs:
        return none
    out = {}
    for rel, key, suffix in (
        (PoseRelation.translation_part, "trans", ""),
        (PoseRelation.rotation_angle_deg, "rot", "_deg"),
    ):
        errors, stats = [], None
        for a, b in runs:
            m = metrics.RPE(rel, delta=delta, delta_unit=Unit.frames, all_pairs=False)
            if (a, b) == (0, pair.pairs):
                m.process_data((pair.ref, aligned_est))
            else:
                m.process_data(
                    (PosePath3D(poses_se3=pair.ref.poses_se3[a:b]), PosePath3D(poses_se3=aligned_est.poses_se3[a:b]))
                )
            errors.append(np.asarray(m.error))
            stats = m.get_all_statistics()
        assert stats is not None  # runs is not empty
        if len(runs) > 1:  # pooled over the stretches
            e = np.concatenate(errors)
            stats = {"rmse": np.sqrt(np.mean(e**2)), "mean": np.mean(e), "max": np.max(e)}
        out[f"{key}_rmse{suffix}"] = float(stats["rmse"])
        out[f"{key}_mean{suffix}"] = float(stats["mean"])
        out[f"{key}_max{suffix}"] = float(stats["max"])
        out["pairs"] = int(sum(len(e) for e in errors))
    out["delta_frames"] = delta
    return out


def rpe(
    ref: Trajectory, est: Trajectory, fmt: str = "kitti", align: str = "sim3", max_diff: float = 0.01, delta: int = 1
) -> dict:
    """Per-frame RPE after the same association and alignment as :func:`ate`."""
    pair = associate(ref, est, fmt, max_diff)
    aligned, _, _ = align_pair(pair, align)
    return rpe_from_pair(pair, aligned, delta)
