"""What ``lvo-run`` leaves on disk: trajectories (KITTI and TUM), report.json/.md, evo result
archives (``<name>_ape.zip``, readable by ``evo_res``) and plots.

Everything is computed first and written afterwards, each file atomically, so a failure never
leaves a half-written file behind.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .data.trajectory import Trajectory, read_kitti, write_kitti, write_tum
from .errors import InputError
from .eval import report as rep
from .eval.ate import ate


def read_comparison(path: Path, like: Trajectory) -> Trajectory:
    """A trajectory given with ``--compare``: KITTI format, one pose per frame, or with a leading
    frame index (13 numbers a line; frames may be missing and are then left out of its figures)."""
    traj = read_kitti(path)
    if traj.frame_ids is None and len(traj) != len(like):
        raise InputError(f"{len(traj)} poses, but the run has {len(like)} frames (KITTI files need one pose "
                         "per frame, or a frame index on each line)", path)
    if traj.frame_ids is not None and traj.frame_ids[-1] >= len(like):
        raise InputError(f"frame index {traj.frame_ids[-1]}, but the run has {len(like)} frames", path)
    stamps = like.timestamps if like.timestamps is not None else np.arange(len(like), dtype=np.float64)
    traj.timestamps = stamps[traj.frames].copy()
    traj.name = Path(path).stem
    return traj


def evaluate_run(res, estimates: dict[str, Trajectory]) -> tuple[dict, dict]:
    """Figures of a run's estimates against its ground truth: ``({name: figures}, {name: evaluation})``.

    Frame-indexed ground truth (KITTI): ATE, snippet ATE, RPE and the devkit's t_err/r_err, all after a
    Sim(3) alignment (monocular trajectories have no metric scale; SC-SfMLearner and DF-VO report the
    devkit segments that way).  Timestamped ground truth (TUM RGB-D, EuRoC): association within
    ``res.max_diff`` seconds, ATE after Sim(3) and the TUM benchmark's RPE per second.  Both add the
    SE(3) ATE (``ate_se3``), the figure that counts for a metric trajectory."""
    gt = res.ground_truth
    if res.evaluation == "timestamps":
        fmt, kw = "tum", {"max_diff": res.max_diff, "rpe": "tum"}
    else:
        fmt, kw = "kitti", {"kitti_align": "sim3"}
    evs = rep.evaluate_all(gt, estimates, fmt=fmt, align="sim3", **kw)
    figures = {name: ev.figures for name, ev in evs.items()}
    metric = res.stats.get("camera_height_m") is not None or res.stats.get("depth_source") == "sensor"
    for name, est in estimates.items():
        figures[name]["ate_se3"] = ate(gt, est, fmt=fmt, align="se3", max_diff=res.max_diff)
        if metric:  # a metric trajectory: the Sim(3) alignment's scale should be 1
            figures[name]["ate_se3"]["scale_error_percent"] = 100.0 * (1.0 / figures[name]["ate"]["scale"] - 1.0)
    return figures, evs


def write_outputs(out: str | Path, results: list, compare: dict[str, list[Path]]) -> str:
    """Write every sequence's trajectories, one combined report and the plots; return the console table."""
    out = Path(out)
    figures: dict[str, dict] = {}
    run_info: dict[str, dict] = {}
    evaluations: dict[str, rep.EstimateEvaluation] = {}
    plots = []
    for res in results:
        seq = res.sequence
        estimates: dict[str, Trajectory] = {}
        if res.raw is not None:
            estimates[f"{seq}_raw"] = res.raw
        estimates[f"{seq}_optimized"] = res.optimized
        for path in compare.get(seq, []):
            estimates[f"{seq}_{Path(path).stem}"] = read_comparison(path, res.optimized)
        figures[seq] = {}
        if res.ground_truth is not None:
            figures[seq], evs = evaluate_run(res, estimates)
            evaluations.update(evs)
        run_info[seq] = {**res.stats, "alignment": "sim3 (ATE, RPE and KITTI t_err/r_err)" if
                         res.evaluation == "frames" else "sim3 (ATE; RPE per second, TUM protocol)"}
        plots.append((seq, res, estimates))
    out.mkdir(parents=True, exist_ok=True)
    for res in results:
        if res.raw is not None:
            write_kitti(out / f"{res.sequence}_raw.txt", res.raw)
            write_tum(out / f"{res.sequence}_raw.tum", res.raw)
        write_kitti(out / f"{res.sequence}_optimized.txt", res.optimized)
        write_tum(out / f"{res.sequence}_optimized.tum", res.optimized)
    for seq, res, estimates in plots:
        gt, kw = res.ground_truth, {"fmt": "tum" if res.evaluation == "timestamps" else "kitti",
                                    "max_diff": res.max_diff}
        rep.plot_top_view(out / f"{seq}_top_view.png", gt, estimates, **kw)
        if gt is not None:
            rep.plot_error_over_distance(out / f"{seq}_error_over_distance.png", gt, estimates, **kw)
    if evaluations:
        rep.save_ape_results(out, evaluations)
    rep.write_report(out, figures, run_info)
    return rep.console_table(figures, run_info)
