"""Trajectory plots: a top view (x-z plane, the KITTI ground plane) and ATE over distance travelled.

Headless: evo's plot backend is set to Agg before ``evo.tools.plot`` is imported and the figures
are drawn on matplotlib's Agg canvas; files are written atomically (``lvo.fileio.atomic_savefig``).
Estimates are drawn after the same association and alignment as the ATE.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.trajectory import Trajectory
from ..fileio import atomic_savefig
from .ate import align_pair, associate, quiet_evo

_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def _plot_modules():
    quiet_evo()
    from evo.tools.settings import SETTINGS

    SETTINGS.plot_backend = "Agg"
    import matplotlib

    matplotlib.use("Agg")
    from evo.tools import plot  # noqa: E402  (after the backend is set)
    from matplotlib.figure import Figure

    return plot, Figure


def _aligned(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str, align: str, max_diff: float):
    out = {}
    for name, est in estimates.items():
        pair = associate(ref, est, fmt, max_diff)
        aligned, _, _ = align_pair(pair, align)
        out[name] = (pair, aligned)
    return out


def top_view_figure(ref: Trajectory | None, estimates: dict[str, Trajectory], fmt: str = "kitti", align: str = "sim3",
                    max_diff: float = 0.01, title: str | None = None):
    """A matplotlib Figure: the reference (grey, dashed) and each aligned estimate in the x-z plane;
    with ``ref=None`` (no ground truth) the estimates are drawn as they are."""
    plot, Figure = _plot_modules()
    fig = Figure(figsize=(7, 6))
    ax = plot.prepare_axis(fig, plot.PlotMode.xz)
    if ref is not None:
        plot.traj(ax, plot.PlotMode.xz, Trajectory(ref.poses, None, ref.name).to_evo(), style="--", color="gray",
                  label=ref.name or "reference")
        drawn = {name: aligned for name, (_, aligned) in _aligned(ref, estimates, fmt, align, max_diff).items()}
    else:  # no ground truth: the estimates as they are
        drawn = {name: Trajectory(est.poses, None, name).to_evo() for name, est in estimates.items()}
    for k, (name, traj) in enumerate(drawn.items()):
        plot.traj(ax, plot.PlotMode.xz, traj, style="-", color=_COLORS[k % len(_COLORS)], label=name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or ("top view (x-z), " + (f"{align} aligned" if ref is not None else "not aligned")))
    return fig


def error_over_distance_figure(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str = "kitti",
                               align: str = "sim3", max_diff: float = 0.01, title: str | None = None):
    """A matplotlib Figure: per-pose translation ATE (m) against the reference's distance travelled (m)."""
    _, Figure = _plot_modules()
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot(111)
    for k, (name, (pair, aligned)) in enumerate(_aligned(ref, estimates, fmt, align, max_diff).items()):
        err = np.linalg.norm(aligned.positions_xyz - pair.ref.positions_xyz, axis=1)
        dist = ref.path_lengths()[pair.ref_ids]
        ax.plot(dist, err, "-", color=_COLORS[k % len(_COLORS)], lw=1.0, label=name)
    ax.set_xlabel("distance travelled [m]")
    ax.set_ylabel("translation error [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or f"ATE over distance, {align} aligned")
    return fig


def runs_top_view_figure(ref: Trajectory | None, groups: dict[str, list[Trajectory]], align: str = "sim3",
                         title: str | None = None):
    """A matplotlib Figure of many runs: per group (a preset and method) one colour, every run's
    trajectory drawn thin, the reference grey and dashed; each estimate ``align``-ed to the
    reference (KITTI pairing), or drawn as it is without one."""
    plot, Figure = _plot_modules()
    fig = Figure(figsize=(7, 6))
    ax = plot.prepare_axis(fig, plot.PlotMode.xz)
    if ref is not None:
        plot.traj(ax, plot.PlotMode.xz, Trajectory(ref.poses, None, ref.name).to_evo(), style="--", color="gray",
                  label=ref.name or "reference")
    for k, (label, trajs) in enumerate(groups.items()):
        color = _COLORS[k % len(_COLORS)]
        for i, traj in enumerate(trajs):
            if ref is not None:
                drawn, _, _ = align_pair(associate(ref, traj, "kitti"), align)
            else:
                drawn = Trajectory(traj.poses, None, traj.name).to_evo()
            plot.traj(ax, plot.PlotMode.xz, drawn, style="-", color=color, alpha=0.8,
                      label=f"{label} ({len(trajs)} runs)" if i == 0 else "")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or ("all runs, top view (x-z), " + (f"{align} aligned" if ref is not None else "not aligned")))
    return fig


def save_figure(path: str | Path, fig) -> Path:
    """Write ``fig`` as PNG atomically."""
    atomic_savefig(path, fig)
    return Path(path)


def plot_top_view(path: str | Path, ref: Trajectory | None, estimates: dict[str, Trajectory], fmt: str = "kitti",
                  align: str = "sim3", max_diff: float = 0.01, title: str | None = None) -> Path:
    """Render :func:`top_view_figure` to a PNG at ``path`` (atomic)."""
    return save_figure(path, top_view_figure(ref, estimates, fmt, align, max_diff, title))


def plot_error_over_distance(path: str | Path, ref: Trajectory, estimates: dict[str, Trajectory],
                             fmt: str = "kitti", align: str = "sim3", max_diff: float = 0.01,
                             title: str | None = None) -> Path:
    """Render :func:`error_over_distance_figure` to a PNG at ``path`` (atomic)."""
    return save_figure(path, error_over_distance_figure(ref, estimates, fmt, align, max_diff, title))
