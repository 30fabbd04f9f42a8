"""Trajectory plots: a top view (x-z plane, the KITTI ground plane) and ATE over distance travelled.

Headless: evo's plot backend is set to Agg before ``evo.tools.plot`` is imported and the figures
are drawn on matplotlib's Agg canvas; files are written atomically (``lvo.fileio.atomic_savefig``).
Estimates are drawn after the same association and alignment as the ATE.

Readable at any length: a line never holds more vertices than about two per pixel column of the
figure (:func:`line_budget`); longer trajectories are decimated (evenly in the top view, where the
path is smooth; keeping each bucket's minimum and maximum in the error curve, so no spike is
lost), and no per-pose marker is drawn.  Every trajectory's start (open circle) and end (filled
square) are marked, and the top view has equal axes, so a short run is read correctly too.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..data.trajectory import Trajectory
from ..fileio import atomic_savefig
from .ate import align_pair, associate, quiet_evo

logger = logging.getLogger(__name__)

_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")

#: the resolution figures are saved at (lvo.fileio.atomic_savefig)
SAVE_DPI = 110


def _plot_modules():
    quiet_evo()
    from evo.tools.settings import SETTINGS

    SETTINGS.plot_backend = "Agg"
    import matplotlib

    matplotlib.use("Agg")
    from evo.tools import plot  # noqa: E402  (after the backend is set)
    from matplotlib.figure import Figure

    return plot, Figure


def line_budget(fig) -> int:
    """Most vertices a line of ``fig`` needs: two per pixel column of the saved figure."""
    return max(16, int(2 * fig.get_figwidth() * SAVE_DPI))


def even_indices(n: int, budget: int) -> np.ndarray:
    """At most ``budget`` evenly spaced indices of ``n`` points, the first and the last included."""
    if n <= budget:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(2, budget)).round().astype(np.int64))


def envelope_indices(y: np.ndarray, budget: int) -> np.ndarray:
    """At most about ``budget`` indices of the curve ``y``, in order: the first and last point and,
    in each of ``budget // 2`` equal buckets, the points of its minimum and its maximum (every peak
    of the full curve is kept)."""
    y = np.asarray(y, dtype=np.float64)
    n = len(y)
    if n <= budget:
        return np.arange(n)
    buckets = max(1, budget // 2 - 1)
    edges = np.linspace(0, n, buckets + 1).round().astype(np.int64)
    keep = [0, n - 1]
    for lo, hi in zip(edges[:-1], edges[1:]):
        if hi <= lo:
            continue
        seg = np.nan_to_num(y[lo:hi], nan=0.0)
        keep += [lo + int(np.argmin(seg)), lo + int(np.argmax(seg))]
    return np.unique(np.asarray(keep, dtype=np.int64))


def _aligned(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str, align: str, max_diff: float):
    out = {}
    for name, est in estimates.items():
        pair = associate(ref, est, fmt, max_diff)
        aligned, _, _ = align_pair(pair, align)
        out[name] = (pair, aligned)
    return out


def _draw_xz(
    ax,
    xyz: np.ndarray,
    budget: int,
    color,
    label: str,
    style: str = "-",
    lw: float = 1.5,
    alpha: float = 1.0,
    ends: bool = True,
) -> None:
    """One trajectory in the x-z plane: a decimated line, its start and end marked."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        return
    idx = even_indices(len(xyz), budget)
    ax.plot(xyz[idx, 0], xyz[idx, 2], style, color=color, lw=lw, alpha=alpha, label=label)
    if ends:
        ax.plot(xyz[:1, 0], xyz[:1, 2], ls="none", marker="o", ms=7, mfc="white", mec=color, mew=1.5, zorder=5)
        ax.plot(xyz[-1:, 0], xyz[-1:, 2], ls="none", marker="s", ms=6, mfc=color, mec=color, zorder=5)


def _finish_top_view(ax, title: str) -> None:
    from matplotlib.lines import Line2D

    ax.set_aspect("equal", adjustable="datalim")
    handles, labels = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="none", marker="o", ms=7, mfc="white", mec="black"),
        Line2D([], [], ls="none", marker="s", ms=6, mfc="black", mec="black"),
    ]
    labels += ["start", "end"]
    ax.legend(handles, labels, loc="best", fontsize="small")
    ax.set_title(title)


def top_view_figure(
    ref: Trajectory | None,
    estimates: dict[str, Trajectory],
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    title: str | None = None,
):
    """A matplotlib Figure: the reference (grey, dashed) and each aligned estimate in the x-z plane;
    with ``ref=None`` (no ground truth) the estimates are drawn as they are."""
    plot, Figure = _plot_modules()
    fig = Figure(figsize=(7, 6))
    ax = plot.prepare_axis(fig, plot.PlotMode.xz)
    budget = line_budget(fig)
    if ref is not None:
        _draw_xz(ax, ref.poses[:, :3, 3], budget, "gray", ref.name or "reference", style="--")
        drawn = {
            name: aligned.positions_xyz for name, (_, aligned) in _aligned(ref, estimates, fmt, align, max_diff).items()
        }
    else:  # no ground truth: the estimates as they are
        drawn = {name: est.poses[:, :3, 3] for name, est in estimates.items()}
    for k, (name, xyz) in enumerate(drawn.items()):
        _draw_xz(ax, xyz, budget, _COLORS[k % len(_COLORS)], name)
    _finish_top_view(ax, title or ("top view (x-z), " + (f"{align} aligned" if ref is not None else "not aligned")))
    return fig


def error_over_distance_figure(
    ref: Trajectory,
    estimates: dict[str, Trajectory],
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    title: str | None = None,
):
    """A matplotlib Figure: per-pose translation ATE (m) against the reference's distance travelled (m)."""
    _, Figure = _plot_modules()
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot(111)
    budget = line_budget(fig)
    for k, (name, (pair, aligned)) in enumerate(_aligned(ref, estimates, fmt, align, max_diff).items()):
        err = np.linalg.norm(aligned.positions_xyz - pair.ref.positions_xyz, axis=1)
        dist = ref.path_lengths()[pair.ref_ids]
        idx = envelope_indices(err, budget)
        ax.plot(dist[idx], err[idx], "-", color=_COLORS[k % len(_COLORS)], lw=1.0, label=name)
    ax.set_xlabel("distance travelled [m]")
    ax.set_ylabel("translation error [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or f"ATE over distance, {align} aligned")
    return fig


def runs_top_view_figure(
    ref: Trajectory | None, groups: dict[str, list[Trajectory]], align: str = "sim3", title: str | None = None
):
    """A matplotlib Figure of many runs: per group (a preset and method) one colour, every run's
    trajectory drawn thin, the reference grey and dashed; each estimate ``align``-ed to the
    reference (KITTI pairing), or drawn as it is without one."""
    plot, Figure = _plot_modules()
    fig = Figure(figsize=(7, 6))
    ax = plot.prepare_axis(fig, plot.PlotMode.xz)
    budget = line_budget(fig)
    if ref is not None:
        _draw_xz(ax, ref.poses[:, :3, 3], budget, "gray", ref.name or "reference", style="--")
    for k, (label, trajs) in enumerate(groups.items()):
        color = _COLORS[k % len(_COLORS)]
        for i, traj in enumerate(trajs):
            if ref is not None:
                drawn, _, _ = align_pair(associate(ref, traj, "kitti"), align)
                xyz = drawn.positions_xyz
            else:
                xyz = traj.poses[:, :3, 3]
            _draw_xz(
                ax,
                xyz,
                budget,
                color,
                f"{label} ({len(trajs)} runs)" if i == 0 else "_nolegend_",
                lw=1.0,
                alpha=0.8,
                ends=i == 0,
            )
    _finish_top_view(
        ax, title or ("all runs, top view (x-z), " + (f"{align} aligned" if ref is not None else "not aligned"))
    )
    return fig


def figure_png(fig) -> bytes:
    """``fig`` encoded as PNG, as :func:`save_figure` writes it."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=SAVE_DPI, bbox_inches="tight")
    return buf.getvalue()


def save_figure(path: str | Path, fig) -> Path:
    """Write ``fig`` as PNG atomically."""
    atomic_savefig(path, fig)
    return Path(path)


def plot_top_view(
    path: str | Path,
    ref: Trajectory | None,
    estimates: dict[str, Trajectory],
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    title: str | None = None,
) -> Path:
    """Render :func:`top_view_figure` to a PNG at ``path`` (atomic)."""
    return save_figure(path, top_view_figure(ref, estimates, fmt, align, max_diff, title))


def plot_error_over_distance(
    path: str | Path,
    ref: Trajectory,
    estimates: dict[str, Trajectory],
    fmt: str = "kitti",
    align: str = "sim3",
    max_diff: float = 0.01,
    title: str | None = None,
) -> Path:
    """Render :func:`error_over_distance_figure` to a PNG at ``path`` (atomic)."""
    return save_figure(path, error_over_distance_figure(ref, estimates, fmt, align, max_diff, title))


def ground_truth_consistency_figure(res: dict, title: str | None = None):
    """A matplotlib Figure of :func:`lvo.eval.gt_check.ground_truth_consistency`'s result: per frame
    pair (at its first frame) the Sampson ratio and the rotation error's Mahalanobis length, each with
    its flag level dashed and the flagged pairs in red."""
    _, Figure = _plot_modules()
    fig = Figure(figsize=(8, 5))
    axes = fig.subplots(2, 1, sharex=True)
    pairs = res.get("pairs") or []
    first = np.array([p["frames"][0] for p in pairs], dtype=np.float64)
    flagged = {tuple(f) for f in res.get("flagged", [])}
    bad = np.array([tuple(p["frames"]) in flagged for p in pairs], dtype=bool)
    for ax, key, level, label in (
        (axes[0], "ratio", res.get("flag_ratio"), "Sampson ratio, ground truth / images"),
        (axes[1], "rot_z", res.get("flag_rot_z"), "rotation error / its std. error"),
    ):
        y = np.array([p[key] for p in pairs], dtype=np.float64)
        ax.plot(first, y, ".-", color=_COLORS[0], lw=0.8, ms=3)
        if bad.any():
            ax.plot(first[bad], y[bad], "o", color="red", ms=5, label="flagged")
            ax.legend(loc="best", fontsize="small")
        if level is not None:
            ax.axhline(level, color="grey", ls="--", lw=0.8)
        ax.set_ylabel(label, fontsize="small")
        ax.grid(True, alpha=0.3)
    axes[1].set_xlabel(f"first frame of the pair (gap {res.get('gap')})")
    axes[0].set_title(title or "ground truth against the images")
    return fig
