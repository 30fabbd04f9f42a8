"""What ``lvo-run`` leaves on disk: trajectories (KITTI and TUM), report.json/.md and plots.

Everything is computed first and written afterwards, each file atomically, so a failure never
leaves a half-written file behind.
"""
from __future__ import annotations

from pathlib import Path

from .data.trajectory import Trajectory, read_kitti, write_kitti, write_tum
from .eval import report as rep


def trajectory_files(out: Path, name: str, traj: Trajectory) -> None:
    write_kitti(out / f"{name}.txt", traj)
    write_tum(out / f"{name}.tum", traj)


def write_outputs(out: str | Path, results: list, compare: dict[str, list[Path]]) -> str:
    """Write every sequence's trajectories, one combined report and the plots; return the console table."""
    out = Path(out)
    figures: dict[str, dict] = {}
    run_info: dict[str, dict] = {}
    plots = []
    for res in results:
        seq = res.sequence
        estimates: dict[str, Trajectory] = {}
        if res.raw is not None:
            estimates[f"{seq}_raw"] = res.raw
        estimates[f"{seq}_optimized"] = res.optimized
        for path in compare.get(seq, []):
            ref_traj = read_kitti(path, res.optimized.timestamps if
                                  len(res.optimized) == sum(1 for _ in open(path) if _.strip()) else None)
            estimates[Path(path).stem] = ref_traj
        if res.ground_truth is not None:
            figures[seq] = rep.evaluate(res.ground_truth, estimates, fmt="kitti", align="sim3")
        else:
            figures[seq] = {}
        run_info[seq] = res.stats
        plots.append((seq, res.ground_truth, estimates))
    out.mkdir(parents=True, exist_ok=True)
    for res in results:
        if res.raw is not None:
            trajectory_files(out, f"{res.sequence}_raw", res.raw)
        trajectory_files(out, f"{res.sequence}_optimized", res.optimized)
    for seq, gt, estimates in plots:
        rep.plot_top_view(out / f"{seq}_top_view.png", gt, estimates)
        if gt is not None:
            rep.plot_error_over_distance(out / f"{seq}_error_over_distance.png", gt, estimates)
    rep.write_report(out, figures, run_info)
    return rep.console_table(figures, run_info)
