"""All trajectory figures of several estimates against one reference, and the reports built on them.

``evaluate(ref, {"raw": T1, "optimized": T2, ...})`` gives, per estimate::

    {"ate":  {rmse, mean, median, std, max, min, pairs, scale, align},       # evo APE, translation
     "snippet_ate": {mean, std, count, length},                               # Zhou et al. 5-frame
     "kitti": {t_err_percent, r_err_deg_per_100m, r_err_rad_per_m, segments,  # KITTI input only
               per_length, align, scale, protocol,
               [ate_rmse, rpe_trans_mean, rpe_rot_mean_deg, rpe_pairs]},      # kitti-odom-eval only
     "rpe":  {trans, rot_deg, trans_rmse, rot_rmse_deg, ..., pairs,           # evo, kitti or tum
              protocol, statistic, delta, delta_unit}}

``kitti.protocol`` names the segment metric's protocol ("KITTI devkit", "KITTI devkit, evo sim3
alignment", "kitti-odom-eval 7dof", ...); ``rpe.protocol`` the RPE's, whose published statistic
(rmse or mean) is ``rpe.trans`` / ``rpe.rot_deg``.

Figures that cannot exist (a path shorter than 100 m, fewer than 5 poses) are None.
``write_report`` writes ``report.json`` and ``report.md`` atomically; ``format_table`` is the
console table.  ``save_ape_results`` writes evo result archives that ``evo_res`` reads.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from ..data.trajectory import Trajectory
from ..errors import InputError
from ..fileio import atomic_open, atomic_write_text
from .ate import FORMATS, ape_result, associate, ate_from_result, check_align
from .kitti_metric import check_kitti_align, kitti_metric_pair
from .plots import plot_error_over_distance, plot_top_view  # noqa: F401  (the report API in one place)
from .rpe_protocols import check_rpe, relative_pose_error
from .snippet import snippet_ate_poses


@dataclass
class EstimateEvaluation:
    """Everything computed for one estimate: the JSON-ready ``figures`` and evo's APE ``result``."""

    name: str
    figures: dict
    result: object  # evo.core.result.Result


def evaluate_one(
    ref: Trajectory,
    est: Trajectory,
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    kitti_align: str = "none",
    name: str | None = None,
    rpe: str = "evo",
    delta: float | None = None,
) -> EstimateEvaluation:
    """All figures of one estimate (see the module docstring); bad input -> InputError naming it.

    ``kitti_align``: the KITTI metric's protocol (:data:`lvo.eval.kitti_metric.KITTI_ALIGN_MODES`);
    ``rpe``/``delta``: the RPE protocol (:data:`lvo.eval.rpe.RPE_PROTOCOLS`) and its spacing."""
    if fmt not in FORMATS:
        raise InputError(f"unknown trajectory format {fmt!r} (kitti or tum)")
    check_align(align)
    check_kitti_align(kitti_align)
    check_rpe(rpe)
    pair = associate(ref, est, fmt, max_diff)
    result = ape_result(pair, align)
    ate_fig = {**ate_from_result(result, pair.pairs), "align": align}
    figures = {"ate": ate_fig}
    figures["snippet_ate"] = snippet_ate_poses(ref.poses[pair.ref_ids], est.poses[pair.est_ids], frames=pair.frames)
    if fmt == "kitti":
        figures["kitti"] = kitti_metric_pair(pair, kitti_align, ref.poses)
    aligned = result.trajectories[pair.est.name]
    figures["rpe"] = {**relative_pose_error(rpe, pair, aligned, ref, est, ate_fig["scale"], delta), "align": align}
    return EstimateEvaluation(name or est.name or "estimate", figures, result)


def evaluate_all(
    ref: Trajectory,
    estimates: dict[str, Trajectory],
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    kitti_align: str = "none",
    rpe: str = "evo",
    delta: float | None = None,
) -> dict[str, EstimateEvaluation]:
    """:func:`evaluate_one` for each estimate (dict name -> Trajectory), keeping evo's results."""
    if not estimates:
        raise InputError("no estimate to evaluate")
    return {
        name: evaluate_one(ref, est, fmt, align, max_diff, kitti_align, name, rpe, delta)
        for name, est in estimates.items()
    }


def evaluate(
    ref: Trajectory,
    estimates: dict[str, Trajectory],
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    kitti_align: str = "none",
    rpe: str = "evo",
    delta: float | None = None,
) -> dict[str, dict]:
    """dict name -> figures ({"ate", "snippet_ate", "kitti" (KITTI format only), "rpe"})."""
    return {
        name: ev.figures
        for name, ev in evaluate_all(ref, estimates, fmt, align, max_diff, kitti_align, rpe, delta).items()
    }


# --- evo result archives ------------------------------------------------------------------------


def _safe_stem(name: str) -> str:
    stem = Path(name).stem if Path(name).suffix in (".txt", ".tum", ".kitti", ".csv") else Path(name).name
    return re.sub(r"[^A-Za-z0-9._-]+", "_", stem) or "estimate"


def save_ape_results(out_dir: str | Path, evaluations: dict[str, EstimateEvaluation]) -> dict[str, Path]:
    """Write each estimate's evo APE Result to ``out_dir/<name>_ape.zip`` with evo's
    ``file_interface.save_res_file`` (atomically), readable by ``evo_res`` and ``load_res_file``."""
    from evo.tools import file_interface

    out_dir = Path(out_dir)
    paths: dict[str, Path] = {}
    used: set[str] = set()
    for name, ev in evaluations.items():
        stem = _safe_stem(name)
        k, cand = 1, stem
        while cand in used:
            k += 1
            cand = f"{stem}_{k}"
        used.add(cand)
        path = out_dir / f"{cand}_ape.zip"
        with atomic_open(path, "wb") as fh:
            file_interface.save_res_file(fh, ev.result)
        paths[name] = path
    return paths


# --- formatting -----------------------------------------------------------------------------------


def _num(v, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, int):
        return str(v)
    if v != 0 and (abs(v) < 10 ** -(digits - 1) or abs(v) >= 1e6):
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}f}"


# (row label, figure group, key, digits)
_ROWS = (
    ("ATE rmse [m]", "ate", "rmse", 4),
    ("ATE mean [m]", "ate", "mean", 4),
    ("ATE median [m]", "ate", "median", 4),
    ("ATE std [m]", "ate", "std", 4),
    ("ATE max [m]", "ate", "max", 4),
    ("ATE pairs", "ate", "pairs", 0),
    ("ATE alignment scale", "ate", "scale", 6),
    ("ATE SE(3) rmse [m]", "ate_se3", "rmse", 4),
    ("metric scale error [%]", "ate_se3", "scale_error_percent", 2),
    ("snippet ATE mean [m]", "snippet_ate", "mean", 4),
    ("snippet ATE std [m]", "snippet_ate", "std", 4),
    ("snippets", "snippet_ate", "count", 0),
    ("KITTI t_err [%]", "kitti", "t_err_percent", 4),
    ("KITTI r_err [deg/100 m]", "kitti", "r_err_deg_per_100m", 4),
    ("KITTI segments", "kitti", "segments", 0),
    ("kitti-odom-eval ATE [m]", "kitti", "ate_rmse", 4),
    ("kitti-odom-eval RPE trans mean [m]", "kitti", "rpe_trans_mean", 4),
    ("kitti-odom-eval RPE rot mean [deg]", "kitti", "rpe_rot_mean_deg", 4),
    ("RPE trans", "rpe", "trans", 4),
    ("RPE rot", "rpe", "rot_deg", 4),
    ("RPE pairs", "rpe", "pairs", 0),
)


def rpe_label(rpe: dict | None) -> str:
    """'evo rmse, 1 frame(s)' / 'kitti mean, 1 frame(s)' / 'tum rmse, 1 s': what an RPE figure is."""
    if not rpe:
        return ""
    proto, stat = rpe.get("protocol", "evo"), rpe.get("statistic", "rmse")
    d = rpe.get("delta", rpe.get("delta_frames", 1))
    unit = rpe.get("delta_unit", "frames")
    return f"{proto} {stat}, {d:g} s" if unit == "s" else f"{proto} {stat}, {int(d)} frame(s)"


def _rpe_units(rpe: dict | None) -> tuple[str, str]:
    if rpe and rpe.get("delta_unit") == "s" and rpe.get("delta") == 1.0:
        return "m/s", "deg/s"
    return "m", "deg"


_RUN_ROWS = (
    ("fps", "frames/s"),
    ("frames", "frames"),
    ("keyframes", "keyframes"),
    ("frames_lost", "frames lost"),
    ("frames_unestimated", "frames unestimated"),
    ("frames_recovered", "frames recovered after the fact"),
    ("init_frames", "initialization frames"),
    ("peak_mb", "peak memory [MB]"),
    ("seconds", "wall time [s]"),
)


def _cell(figures: dict, group: str, key: str, digits: int) -> str:
    g = figures.get(group)
    if g is None:
        return "–"
    v = g.get(key)
    if digits == 0 and v is not None:
        return str(int(v))
    return _num(v, digits)


def _alignment_note(figures: dict) -> str:
    notes = []
    for f in figures.values():
        a = f.get("ate", {}).get("align")
        kit = f.get("kitti") or {}
        k = kit.get("protocol") or kit.get("align")
        s = f"ATE/RPE alignment: {a}" + (f"; KITTI metric: {k}" if k else "")
        if f.get("rpe") and f["rpe"].get("protocol"):
            s += f"; RPE: {rpe_label(f['rpe'])}"
        if s not in notes:
            notes.append(s)
    return "; ".join(notes)


_GROUPS = ("ate", "snippet_ate", "kitti", "rpe")


def _is_flat(figures: dict) -> bool:
    """True for {name: figures}; False for {sequence: {name: figures}} (several sequences)."""
    return bool(figures) and all(isinstance(v, dict) and any(g in v for g in _GROUPS) for v in figures.values())


def _sections(figures: dict, run_info: dict | None) -> list[tuple[str | None, dict, dict]]:
    """[(sequence or None, {name: figures}, run info)] for a flat or a per-sequence report."""
    run_info = dict(run_info or {})
    if _is_flat(figures) or not figures:
        return [(None, figures, run_info)]
    per_seq_info = bool(run_info) and all(k in figures and isinstance(v, dict) for k, v in run_info.items())
    return [(seq, figs, (run_info.get(seq, {}) if per_seq_info else run_info)) for seq, figs in figures.items()]


#: one line on what each run statistic means (lvo.pipeline's RunResult.stats, and report.json's run info)
STAT_MEANINGS = {
    "verdict": "whether the run is a result: ok, static (the camera did not move), no_geometry (no "
    "initialization) or few_estimated (the front end estimated under half the frames)",
    "verdict_reason": "why the run is not a result, in words",
    "frames_tracked": "frames the front end localized (initializations included)",
    "landmarks_followed": "fraction of the tracked frames' landmark observations followed by optical flow "
    "(tracker.flow; the rest matched to a keypoint)",
    "frames_static": "tracked frames whose features did not move since the previous one",
    "mode": "how the networks took part: full, geometry_first (network failed the start-up check), "
    "geometry_only (no network) or rgbd (sensor depth)",
    "frames": "frames the run processed",
    "seconds": "wall time of the whole run, the final graph pass included",
    "fps": "frames per second over the whole run",
    "fps_online": "frames per second while frames were streamed in (without the final graph pass)",
    "frames_prepared_ahead": "frames read, detected and through the pose network on a second core while the "
    "frame before them ran (run config prefetch; streamed: frames that waited in the queue, decoded and "
    "detected, without the pose window)",
    "prefetch_balance": "the two cores' shares (lvo.pipeline.prefetch): seconds the worker spent preparing "
    "frames, seconds the pipeline waited for it, and frames whose pose window and rotation pair it left to the "
    "pipeline while it was behind",
    "prefetch_balance.worker_s": "seconds the worker thread spent preparing frames",
    "prefetch_balance.waited_s": "seconds the pipeline waited for a frame the worker had not finished",
    "prefetch_balance.left_to_pipeline": "frames whose pose window and rotation pair the worker left to the "
    "pipeline's thread because the pipeline had waited for it",
    "keyframes": "frames that became keyframes (reprojection factors and depth priors)",
    "keyframes_list": "the keyframes' frame indices",
    "frames_lost": "frames after the first initialization that the front end could not localize",
    "lost_frames": "indices of the lost frames (the first 200)",
    "frames_interpolated": "frames no graph factor reached: their poses are interpolated in time",
    "frames_unestimated": "frames no measurement reached (neither the front end nor a network factor): "
    "their poses are bridged at constant velocity or interpolated, not estimated",
    "unestimated_frames": "indices of the unestimated frames (the first 200)",
    "frames_recovered": "frames localized after the fact: before the first initialization against its map, "
    "lost ones against the map rebuilt after them or the map tracking resumed on",
    "network_detail_frames": "half width (frames) of the moving average the optimized translations keep; "
    "the rest of each step is the network's (0: the graph's trajectory as it is)",
    "network_detail_weights": "the translation detail's bands and each source's weight in them",
    "network_detail_weights.halves": "the detail bands: half widths of their moving averages, in steps",
    "network_detail_weights.graph": "per band and camera axis (x, y, z), the weight of the graph's part in "
    "the least-squares estimate of the motion's part (from both sources' measured power and noise)",
    "network_detail_weights.network": "per band and camera axis, the weight of the network's part",
    "rotation_gain": "the final trajectory's rotation gain against two-view rotations of frame pairs "
    "(lvo.pipeline.rotation_gain): pairs, their gap, whether a correction was applied, and per principal axis "
    "of the trajectory's rotations its direction, gain, standard error, the rotation's spread (signal) and the "
    "two-view residuals' (noise, rad), applied where the signal is over 3x the noise and the gain 2 standard "
    "errors off 1 (the larger of the fit's and an 8-block jackknife's)",
    "rotation_gain.pairs": "frame pairs whose two-view (essential-matrix) rotation was measured",
    "rotation_gain.gap": "frames between the two views of each pair",
    "rotation_gain.applied": "whether the final trajectory's rotations were corrected by the measured gain",
    "rotation_gain.skipped": "why no pair is used (a map without depth seeding has no gain to measure; "
    "the pairs measured while the start-up check held the first frames are dropped)",
    "rotation_gain.axes": "per principal axis of the trajectory's pair rotations: its direction, the gain, its "
    "standard errors (the fit's, se; the 8-block jackknife's, se_jackknife), signal and noise (rad), applied",
    "noise_measured": "the noise of the network and PnP relative motions was measured (full mode)",
    "noise_sets_sigmas": "the measured noise set the factors' sigmas (weighting.noise: measured)",
    "noise_network_rot_deg": "measured noise of one network relative rotation, per axis, deg",
    "noise_network_trans_m": "measured noise of one network relative translation, per axis, m",
    "noise_pnp_rot_deg": "measured noise of one PnP relative rotation of consecutive frames, per axis, deg",
    "noise_pnp_trans_m": "measured noise of one PnP relative translation of consecutive frames, per axis, m",
    "init_frames": "frames each initialization (the paper's Algorithm 1) consumed before it produced a map",
    "initializations": "how often the map was (re)built",
    "network_failures": "pose-network windows with a non-finite output (skipped)",
    "network_scale": "scale applied to the pose network's translations to meet the map's unit",
    "network_scale_measured": "the map-to-network scale measured from the geometry (median over tracked pairs)",
    "network_sigma_multiplier": "how much the network's between factors were loosened for their "
    "disagreement with the geometry (1: as configured)",
    "bridge_sigma_multiplier": "how much the constant-velocity bridge over frames PnP lost was loosened for its "
    "disagreement with the next PnP step (none: not measured, the configured sigmas)",
    "network_rotation_multiplier": "the network's rotation disagreement with the geometry over its nominal sigma "
    "(at least 1): the PnP translation beside the network is loosened by the configured factor divided by it",
    "domain_check": "the start-up check of the networks against two-view geometry on the first frames",
    "domain_check.in_domain": "both networks passed the check (network priors on)",
    "domain_check.pose_in_domain": "the pose network's rotation and direction agreed with the geometry",
    "domain_check.depth_in_domain": "enough depth-seeded matches were consistent with PnP",
    "domain_check.rot_deg": "median rotation disagreement of network and geometry, degrees",
    "domain_check.dir_deg": "median translation-direction disagreement, degrees",
    "domain_check.depth_inlier_fraction": "PnP-consistent fraction of the depth-seeded matches",
    "domain_check.pairs": "frame pairs the pose check compared",
    "domain_check.depth_unusable": "depth maps of the check with no usable depth (NaN, non-positive or constant, "
    "or not smooth enough to be sampled at most of the pair's matches)",
    "domain_check.frames": "frames the check read (it stops once the remaining pairs cannot change its decision)",
    "depth_calls": "times the depth network (or the sensor's depth) was read",
    "landmarks": "3-D points in the graph",
    "rejected_factors": "graph factors refused before entering the graph (bad pose, sigmas, keys, landmark)",
    "graph_segments": "graph segments the run was optimized in (graph.segment_frames)",
    "failed_updates": "graph updates that failed: iSAM2 rebuilt without the batch, or a batch LM pass dropped",
    "graph_qr_switches": "graph segments whose Cholesky steps met an indeterminate system and went on with QR",
    "network_poses": "pose-network between factors were in the graph",
    "depth_source": "where depth came from: the network, the sensor, or none",
    "camera_height_m": "camera height above the ground used to make the trajectory metric",
    "metric_keyframes": "keyframes whose ground plane gave a scale",
    "metric_attempts": "keyframes on which the ground plane was sought",
    "metric_scale": "metres per map unit (median of the per-keyframe ground-plane scales)",
    "metric_scale_spread": "90th over 10th percentile of the per-keyframe scales (1: consistent)",
    "adapt_mode": "test-time adaptation: offline (a pre-pass over the sequence) or online (while it ran)",
    "adapt_steps": "optimizer steps of the offline adaptation",
    "adapt_seconds": "seconds the adaptation's optimizer steps took",
    "adapt_photometric_before": "mean photometric loss over evenly spaced windows before adaptation",
    "adapt_photometric_after": "the same after adaptation",
    "adapt_stopped": "why the guard rails stopped adaptation (a NaN or exploding loss), if they did",
    "adapt_in_domain_before": "the start-up check's verdict on the networks before adaptation",
    "adapt_in_domain_after": "the same on the adapted networks (the run used these)",
    "adapt_depth_inlier_fraction_before": "the depth check's PnP-consistent fraction before adaptation",
    "adapt_depth_inlier_fraction_after": "the same after adaptation",
    "adapt_rot_deg_before": "the pose check's median rotation disagreement before adaptation, degrees",
    "adapt_rot_deg_after": "the same after adaptation",
    "adapt_raw_ate_before": "raw network chain's ATE (Sim(3)) before adaptation",
    "adapt_raw_ate_after": "the same after adaptation",
    "adapt_raw_snippet_before": "raw network chain's snippet ATE before adaptation",
    "adapt_raw_snippet_after": "the same after adaptation",
    "adapt_online_steps": "optimizer steps the online adaptation took during the run",
    "adapt_online_seconds": "seconds those steps took (within the run's time)",
    "peak_mb": "peak resident memory of the process up to the report (the run, the evaluation and the plots)",
    "alignment": "how the estimates were aligned to the ground truth before the figures",
}


def stat_meaning(key: str) -> str:
    """The one-line meaning of a run statistic ('' for one not described)."""
    return STAT_MEANINGS.get(key, "")


def stat_value(v) -> str:
    """A run statistic as text: floats to 4 significant places, long lists shortened."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return _num(v, 4)
    if isinstance(v, (list, tuple)):
        items = [stat_value(x) for x in v[:20]]
        return "[" + ", ".join(items) + (f", ... ({len(v)} in all)" if len(v) > 20 else "") + "]"
    return str(v)


def stat_rows(info: dict) -> list[tuple[str, str, str, str]]:
    """(key, label, value, meaning) of every run statistic: the labelled ones first, a nested dict
    (the domain check) flattened to ``parent.key``."""
    out = []
    shown = set()
    for key, label in _RUN_ROWS:
        if key in info:
            v = info[key]
            out.append((key, label, _num(v, 2) if isinstance(v, float) else stat_value(v), stat_meaning(key)))
            shown.add(key)
    for key, v in info.items():
        if key in shown:
            continue
        if isinstance(v, dict):
            out.append((key, key, "", stat_meaning(key)))
            for k2, v2 in v.items():
                out.append((f"{key}.{k2}", f"{key}.{k2}", stat_value(v2), stat_meaning(f"{key}.{k2}")))
        else:
            out.append((key, key, stat_value(v), stat_meaning(key)))
    return out


def _run_rows(info: dict) -> list[str]:
    lines = ["| statistic | value | meaning |", "|---|---|---|"]
    for _, label, value, meaning in stat_rows(info):
        lines.append(f"| {label} | {value} | {meaning} |")
    return lines


# --- the verdict: each estimate's main figures, the better value marked --------------------------

# (key, label, lower is better, digits)
VERDICT_COLUMNS = (
    ("ate", "ATE rmse [m]", True, 4),
    ("snippet_ate", "snippet ATE [m]", True, 4),
    ("t_err", "t_err [%]", True, 3),
    ("r_err", "r_err [deg/100 m]", True, 3),
    ("fps", "frames/s", False, 2),
    ("frames_lost", "frames lost", True, 0),
    ("unestimated", "frames unestimated", True, 0),
)

#: methods whose trajectory the run itself made (frames/s and frames lost are theirs)
RUN_METHODS = ("optimized",)


@dataclass
class VerdictRow:
    """One estimate of a verdict: its name, a label for people, the values (None: none) and the
    columns where it has the better value."""

    name: str
    method: str
    label: str
    values: dict
    best: set


@dataclass
class Verdict:
    """The small table a report opens with, and a sentence that reads it."""

    columns: list[tuple[str, str, bool, int]]
    rows: list[VerdictRow]
    sentence: str

    @property
    def notes(self) -> list[str]:
        """What an empty cell means, where the table has one."""
        out = []
        keys = {c[0] for c in self.columns}
        if {"t_err", "r_err"} & keys and all(r.values.get("t_err") is None for r in self.rows):
            out.append("t_err/r_err: none, the path is shorter than the KITTI devkit's 100 m segments")
        return out

    def cell(self, row: VerdictRow, key: str) -> str:
        digits = next(c[3] for c in self.columns if c[0] == key)
        v = row.values.get(key)
        if v is None:
            return "–"
        return str(int(v)) if digits == 0 else _num(float(v), digits)


def method_of(name: str, sequence: str | None) -> str:
    """``09_optimized`` -> ``optimized`` (the estimate's name without its sequence prefix)."""
    return name[len(sequence) + 1 :] if sequence is not None and name.startswith(f"{sequence}_") else name


def method_label(method: str, mode: str | None = None) -> str:
    """What a person calls the estimate: 'optimized (full)', 'raw network', 'geometry only', a file stem."""
    if method == "optimized":
        return "optimized" + {
            "full": "",
            "geometry_first": " (geometry only: network out of domain)",
            "geometry_only": " (geometry only)",
            "rgbd": " (RGB-D)",
        }.get(mode or "", "")
    if method == "raw":
        return "raw network"
    if method in ("geometry", "geometry_only"):
        return "geometry only"
    return method


def _method_order(method: str) -> int:
    return {"optimized": 0, "raw": 1, "geometry": 2, "geometry_only": 2}.get(method, 3)


def _compared(a: float, b: float, whose: str) -> str:
    """'42% lower than the raw network's 2.583 m' / 'equal to orb's 0.500 m'."""
    if b == 0:
        return f"equal to {whose} 0 m" if a == 0 else f"higher than {whose} 0 m"
    d = 100.0 * (a - b) / b
    if abs(d) < 0.5:
        return f"equal to {whose} {_num(b, 3)} m"
    return f"{abs(d):.0f}% {'lower' if d < 0 else 'higher'} than {whose} {_num(b, 3)} m"


def verdict(figures: dict, info: dict | None = None, sequence: str | None = None, extra: dict | None = None) -> Verdict:
    """The verdict of one sequence: ``figures`` {name: figures}, ``info`` the run statistics,
    ``extra`` {name: {"frames_unestimated": k, "fps": f, "frames_lost": n}} for values the figures
    do not hold (the frames a ``--compare`` file lacks; the figures of another run, such as a
    geometry-only one); names only in ``extra`` are estimates without figures (no ground truth).
    frames/s, frames lost and unestimated are otherwise the run's, on the trajectory it made."""
    info = info or {}
    extra = extra or {}
    names = list(dict.fromkeys([*figures, *extra]))
    names.sort(key=lambda n: _method_order(method_of(n, sequence)))
    rows = []
    for name in names:
        f = figures.get(name, {})
        method = method_of(name, sequence)
        own = method in RUN_METHODS
        vals = {
            "ate": (f.get("ate") or {}).get("rmse"),
            "snippet_ate": (f.get("snippet_ate") or {}).get("mean"),
            "t_err": (f.get("kitti") or {}).get("t_err_percent"),
            "r_err": (f.get("kitti") or {}).get("r_err_deg_per_100m"),
            "fps": info.get("fps") if own else None,
            "frames_lost": info.get("frames_lost") if own else None,
            "unestimated": info.get("frames_unestimated", info.get("frames_interpolated")) if own else None,
        }
        for key, col in (("fps", "fps"), ("frames_lost", "frames_lost"), ("frames_unestimated", "unestimated")):
            if key in extra.get(name, {}):
                vals[col] = extra[name][key]
        vals = {
            k: (None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v) for k, v in vals.items()
        }
        rows.append(VerdictRow(name, method, method_label(method, info.get("mode")), vals, set()))
    kitti = any(f.get("kitti") is not None for f in figures.values())  # KITTI figures computed (maybe none)
    columns = [
        c
        for c in VERDICT_COLUMNS
        if any(r.values[c[0]] is not None for r in rows) or (kitti and c[0] in ("t_err", "r_err"))
    ]
    for key, _, lower, _ in columns:
        have = [r for r in rows if r.values[key] is not None]
        if len(have) < 2:
            continue
        best = (min if lower else max)(float(r.values[key]) for r in have)
        if all(float(r.values[key]) == best for r in have):
            continue  # a tie everywhere marks nothing
        for r in have:
            if float(r.values[key]) == best:
                r.best.add(key)
    return Verdict(columns, rows, _sentence(rows, info))


def _sentence(rows: list[VerdictRow], info: dict) -> str:
    opt = next((r for r in rows if r.method == "optimized"), None)
    run = []
    if info.get("frames") is not None:
        run.append(f"{info['frames']} frames")
    if info.get("fps") is not None:
        run.append(f"{info['fps']:.1f} frames/s")
    if info.get("frames_lost") is not None:
        run.append(f"{info['frames_lost']} lost")
    if info.get("frames_unestimated"):
        run.append(f"{info['frames_unestimated']} not estimated")
    tail = (" (" + ", ".join(run) + ")") if run else ""
    if opt is None or opt.values.get("ate") is None:
        return (
            (
                "No ground truth: no trajectory figures"
                if not any(r.values.get("ate") is not None for r in rows)
                else "No optimized trajectory figures"
            )
            + tail
            + "."
        )
    a = float(opt.values["ate"])
    parts = []
    for r in rows:
        if r is opt or r.values.get("ate") is None:
            continue
        parts.append(_compared(a, float(r.values["ate"]), f"the {r.label}'s" if r.method == "raw" else f"{r.label}'s"))
    s = f"The optimized trajectory's ATE is {_num(a, 3)} m"
    return s + (": " + "; ".join(parts) if parts else "") + tail + "."


def _verdict_md(v: Verdict) -> list[str]:
    lines = [
        v.sentence,
        "",
        "| estimate | " + " | ".join(c[1] for c in v.columns) + " |",
        "|---|" + "---:|" * len(v.columns),
    ]
    for r in v.rows:
        cells = [(f"**{v.cell(r, c[0])}**" if c[0] in r.best else v.cell(r, c[0])) for c in v.columns]
        lines.append(f"| {r.label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "_Bold: the better value of a column (lower; frames/s higher)."
        + "".join(f" {n[0].upper()}{n[1:]}." for n in v.notes)
        + "_",
    ]
    return lines


# --- the table across sequences (and runs) -------------------------------------------------------


def across_table(rows: list) -> tuple[list[str], list[tuple[str, str, int, list[str], list[bool]]]]:
    """The table across sequences from :func:`lvo.eval.table.gather_runs` rows: (column labels,
    [(sequence, method label, runs, cells, best flags)]); cells ``mean ± std (max)`` where a row
    has several runs, else the value; the better mean of each column marked within a sequence."""
    from .table import METRICS

    several = any(len(r.runs) > 1 for r in rows)
    labels = [m[1] for m in METRICS]
    out = []
    for seq in dict.fromkeys(r.sequence for r in rows):
        group = [r for r in rows if r.sequence == seq]
        means = {m[0]: [r.stats(m[0])["mean"] for r in group] for m in METRICS}
        best = {}
        for key, vals in means.items():
            have = [v for v in vals if v is not None]
            target = (max if key == "fps" else min)(have) if len(have) >= 2 else None
            best[key] = None if target is None or all(v == target for v in have) else target
        for i, r in enumerate(group):
            cells, flags = [], []
            for key, *_ in METRICS:
                st = r.stats(key)
                d = 2 if key in ("fps", "frames_lost_percent") else 4
                if st["mean"] is None:
                    cells.append("–")
                elif several:
                    cells.append(f"{st['mean']:.{d}f} ± {st['std']:.{d}f} ({st['max']:.{d}f})")
                else:
                    cells.append(f"{st['mean']:.{d}f}")
                flags.append(best[key] is not None and means[key][i] == best[key])
            preset = "" if r.preset in ("full", "run") and not several else f"{r.preset}/"
            out.append((seq, preset + method_label(r.method), len(r.runs), cells, flags))
    return labels, out


def _across_md(rows: list) -> list[str]:
    labels, table = across_table(rows)
    several = any(n > 1 for _, _, n, _, _ in table)
    head = "| sequence | estimate | " + ("runs | " if several else "") + " | ".join(labels) + " |"
    lines = [head, "|---|---|" + ("---:|" if several else "") + "---:|" * len(labels)]
    for seq, label, n, cells, flags in table:
        cs = [f"**{c}**" if b else c for c, b in zip(cells, flags)]
        lines.append(f"| {seq} | {label} | " + (f"{n} | " if several else "") + " | ".join(cs) + " |")
    if several:
        lines += [
            "",
            "_Cells: mean ± std (max) over the runs (std: population, ddof 0). "
            "Bold: the better mean within a sequence._",
        ]
    else:
        lines += ["", "_Bold: the better value within a sequence._"]
    return lines


@dataclass
class ReportImage:
    """An image of a report: its kind (top_view, error_over_distance, depth, features, runs_top_view),
    its path relative to the report, a caption, and its PNG bytes (embedded in the HTML page)."""

    kind: str
    path: str
    caption: str
    png: bytes | None = None


#: headings of the image kinds, in the order a section shows them
IMAGE_KINDS = {
    "runs_top_view": "All runs",
    "top_view": "Trajectory",
    "error_over_distance": "Trajectory",
    "depth": "What the depth network sees",
    "features": "Features",
}


def _figure_rows(figures: dict) -> list[str]:
    names = list(figures)
    if not names:
        return ["(no ground truth: no figures)"]
    lines = []
    note = _alignment_note(figures)
    if note:
        lines += [f"_{note}._", ""]
    lines.append("| figure | " + " | ".join(names) + " |")
    lines.append("|---|" + "---:|" * len(names))
    first_rpe = next((figures[n].get("rpe") for n in names if figures[n].get("rpe")), None)
    units = {"trans": _rpe_units(first_rpe)[0], "rot_deg": _rpe_units(first_rpe)[1]}
    for label, group, key, digits in _ROWS:
        if not any(figures[n].get(group) for n in names):
            continue
        if (
            group == "kitti"
            and all((figures[n].get("kitti") or {}).get(key) is None for n in names)
            and key in ("ate_rmse", "rpe_trans_mean", "rpe_rot_mean_deg")
        ):
            continue  # kitti-odom-eval figures only where that protocol ran
        if key in units:
            stat = (first_rpe or {}).get("statistic", "rmse")
            label = f"{label} {stat} [{units[key]}]"
            if key == "trans" and not any("trans" in (figures[n].get("rpe") or {}) for n in names):
                key = "trans_rmse"
            elif key == "rot_deg" and not any("rot_deg" in (figures[n].get("rpe") or {}) for n in names):
                key = "rot_rmse_deg"
        lines.append(f"| {label} | " + " | ".join(_cell(figures[n], group, key, digits) for n in names) + " |")
    return lines


def render_report_md(
    figures: dict,
    run_info: dict | None = None,
    title: str = "lvo report",
    *,
    images: dict | None = None,
    notes: dict | None = None,
    extra: dict | None = None,
    across: list | None = None,
    links: dict | None = None,
) -> str:
    """A markdown report, verdict first: per sequence the verdict table (:func:`verdict`), the plots
    and images, every trajectory figure (one column per estimate), and the run statistics last.

    ``figures``: name -> figures as :func:`evaluate` returns, or sequence -> such a dict (one
    section per sequence); ``run_info``: the run statistics (fps, frames, keyframes, frames_lost,
    init_frames, peak_mb, seconds shown with labels, other scalars and dicts as they are, each with
    its meaning), or sequence -> such a dict.  Keyword-only, all optional: ``images`` {sequence (None
    for a flat report): [ReportImage]} linked by relative path; ``notes`` {sequence: [str]} (why an
    image is missing); ``extra`` {sequence: {name: values}} for :func:`verdict`; ``across``: rows
    of :func:`lvo.eval.table.gather_runs`, the table across sequences that opens the report;
    ``links`` {sequence: [(text, relative path)]} (each run's own report).
    """
    images, notes, extra, links = images or {}, notes or {}, extra or {}, links or {}
    lines = [f"# {title}", ""]
    if across:
        lines += ["## Across sequences", ""] + _across_md(across) + [""]
    for seq, figs, info in _sections(figures, run_info):
        h = "##" if seq is None else "###"
        if seq is not None:
            lines += [f"## Sequence {seq}", ""]
        if info and info.get("verdict", "ok") != "ok":  # the run itself says its result means nothing
            lines += [f"**Not a result**: {info.get('verdict_reason', '')}.", ""]
        v = verdict(figs, info, seq, extra.get(seq))
        if v.rows:
            lines += _verdict_md(v) + [""]
        shown = set()
        for img in images.get(seq, []):
            head = IMAGE_KINDS.get(img.kind, img.kind)
            if head not in shown:
                lines += [f"{h} {head}", ""]
                shown.add(head)
            lines += [f"![{img.kind.replace('_', ' ')}]({img.path})", "", f"_{img.caption}._", ""]
        for note in notes.get(seq, []):
            lines += [f"_{note}._", ""]
        if links.get(seq):
            lines += [f"- [{text}]({href})" for text, href in links[seq]] + [""]
        if figs or info:
            lines += [f"{h} Trajectory figures", ""] + _figure_rows(figs) + [""]
        if info:
            lines += [f"{h} Run statistics", ""] + _run_rows(info) + [""]
    return "\n".join(lines)


def format_table(figures: dict[str, dict]) -> str:
    """Plain-text console table: one row per estimate ({name: figures}) with the main figures."""
    cols = [("ATE rmse", "ate", "rmse", 4), ("pairs", "ate", "pairs", 0), ("scale", "ate", "scale", 4)]
    if any(f.get("ate_se3") for f in figures.values()):
        cols += [("ATE SE3", "ate_se3", "rmse", 4)]
    cols += [("snip mean", "snippet_ate", "mean", 4), ("snip std", "snippet_ate", "std", 4)]
    if any(f.get("kitti") for f in figures.values()):
        cols += [("t_err %", "kitti", "t_err_percent", 3), ("r_err deg/100m", "kitti", "r_err_deg_per_100m", 3)]
    if any((f.get("kitti") or {}).get("ate_rmse") is not None for f in figures.values()):
        cols += [
            ("odom ATE", "kitti", "ate_rmse", 4),
            ("odom RPE t [m]", "kitti", "rpe_trans_mean", 4),
            ("odom RPE r [deg]", "kitti", "rpe_rot_mean_deg", 4),
        ]
    first_rpe = next((f.get("rpe") for f in figures.values() if f.get("rpe")), None)
    tu, ru = _rpe_units(first_rpe)
    key_t, key_r = ("trans", "rot_deg") if first_rpe and "trans" in first_rpe else ("trans_rmse", "rot_rmse_deg")
    cols += [(f"RPE t [{tu}]", "rpe", key_t, 4), (f"RPE r [{ru}]", "rpe", key_r, 4)]
    header = ["estimate"] + [c[0] for c in cols]
    rows = [[name] + [_cell(f, g, k, d) for _, g, k, d in cols] for name, f in figures.items()]
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

    def fmt_row(r):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))

    return "\n".join([fmt_row(header), "  ".join("-" * w for w in widths)] + [fmt_row(r) for r in rows])


def console_table(figures: dict, run_info: dict | None = None) -> str:
    """The end-of-run console summary: per sequence a line of run figures and :func:`format_table`.
    Accepts the same flat or per-sequence ``figures`` / ``run_info`` as :func:`render_report_md`."""
    out = []
    for seq, figs, info in _sections(figures, run_info):
        bits = [
            f"{label} {_num(info[key], 2) if isinstance(info[key], float) else info[key]}"
            for key, label in _RUN_ROWS
            if key in info
        ]
        head = (f"sequence {seq}" if seq is not None else "") + (": " if seq is not None and bits else "")
        if head or bits:
            out.append(head + ", ".join(bits))
        out.append(format_table(figs) if figs else "(no ground truth: no figures)")
        out.append("")
    return "\n".join(out).rstrip("\n")


def to_json(obj) -> str:
    """JSON text with non-finite floats written as null (strict JSON)."""

    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if hasattr(o, "item") and callable(o.item):  # numpy scalars
            return clean(o.item())
        return o

    return json.dumps(clean(obj), indent=2, allow_nan=False) + "\n"


def write_json(path: str | Path, obj) -> Path:
    atomic_write_text(path, to_json(obj))
    return Path(path)


def write_report(
    out_dir: str | Path, figures: dict, run_info: dict | None = None, title: str = "lvo report", **md_options
) -> tuple[Path, Path]:
    """Write ``report.json`` ({"run": run_info, "estimates": figures}, as given: flat or per
    sequence) and ``report.md`` (:func:`render_report_md`, with ``md_options``: images, notes,
    extra, across) atomically."""
    out_dir = Path(out_dir)
    md = render_report_md(figures, run_info, title, **md_options)
    text = to_json({"run": run_info or {}, "estimates": figures})
    jpath, mpath = out_dir / "report.json", out_dir / "report.md"
    atomic_write_text(jpath, text)
    atomic_write_text(mpath, md)
    return jpath, mpath
