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
            # monocular trajectories have no metric scale: the devkit segments are scored after a
            # Sim(3) alignment too (as SC-SfMLearner and DF-VO report them)
            evs = rep.evaluate_all(res.ground_truth, estimates, fmt="kitti", align="sim3", kitti_align="sim3")
            figures[seq] = {name: ev.figures for name, ev in evs.items()}
            evaluations.update(evs)
        run_info[seq] = {**res.stats, "alignment": "sim3 (ATE, RPE and KITTI t_err/r_err)"}
        plots.append((seq, res.ground_truth, estimates))
    out.mkdir(parents=True, exist_ok=True)
    for res in results:
        if res.raw is not None:
            write_kitti(out / f"{res.sequence}_raw.txt", res.raw)
            write_tum(out / f"{res.sequence}_raw.tum", res.raw)
        write_kitti(out / f"{res.sequence}_optimized.txt", res.optimized)
        write_tum(out / f"{res.sequence}_optimized.tum", res.optimized)
    for seq, gt, estimates in plots:
        rep.plot_top_view(out / f"{seq}_top_view.png", gt, estimates)
        if gt is not None:
            rep.plot_error_over_distance(out / f"{seq}_error_over_distance.png", gt, estimates)
    if evaluations:
        rep.save_ape_results(out, evaluations)
    rep.write_report(out, figures, run_info)
    return rep.console_table(figures, run_info)
