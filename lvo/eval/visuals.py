"""What the run saw: predicted depth maps beside their input frames, and ORB features on a few frames.

The pipeline keeps no images, so these are made afterwards from the sequence itself: a few frames
are read again (:func:`pick_frames` chooses them: the run's keyframes where its statistics list
them, else evenly spaced), the depth network is run on them (any object with the
``predict_depth((B, H, W, 3)) -> (B, H, W)`` of :class:`lvo.pipeline.types.Predictor`), and ORB
features are detected with the front end's own detector and settings
(:class:`lvo.frontend.features.OrbDetector`, :func:`~lvo.frontend.features.prepare_frame`),
matched to the next frame by descriptor (:func:`~lvo.frontend.features.match_descriptors`) and
checked against the epipolar geometry (:func:`lvo.frontend.geometry.essential_ransac`).  The
features drawn are therefore what the front end detects, not the subset the tracker kept.

Depth is colour-mapped on one logarithmic scale for the whole strip (near bright, far dark, as
monodepth-style tools show it), between the 2nd and 98th percentile of the valid depths, so the
frames can be compared with each other.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .plots import SAVE_DPI

logger = logging.getLogger(__name__)

__all__ = [
    "DepthView",
    "FeatureView",
    "Visuals",
    "pick_frames",
    "depth_views",
    "feature_views",
    "depth_strip_figure",
    "features_figure",
    "collect_visuals",
]

#: the statistics key the pipeline would list its keyframe indices under
KEYFRAMES_KEY = "keyframes_list"


@dataclass
class DepthView:
    """One frame of the depth strip: the input image (H, W, 3) in [0, 1], the predicted depth
    (H, W) in the network's unit and, where the source has it, the dataset's depth in metres
    (a depth sensor's, or a renderer's ground truth: :attr:`lvo.data.frames.Frame.depth`)."""

    index: int
    image: np.ndarray
    depth: np.ndarray
    sensor: np.ndarray | None = None


@dataclass
class FeatureView:
    """ORB features of frame ``index`` (front-end resolution) and their matches into ``next_index``.

    ``uv``: (N, 2) every keypoint; ``uv_from`` / ``uv_to``: (K, 2) the matched keypoints in this
    frame and in the next; ``inliers``: (K,) bool, consistent with the essential matrix."""

    index: int
    next_index: int
    gray: np.ndarray
    uv: np.ndarray
    uv_from: np.ndarray
    uv_to: np.ndarray
    inliers: np.ndarray


@dataclass
class Visuals:
    """The images of one sequence (empty lists where nothing could be made) and why not."""

    depth: list[DepthView] = field(default_factory=list)
    features: list[FeatureView] = field(default_factory=list)
    keyframes_known: bool = False
    notes: list[str] = field(default_factory=list)


def pick_frames(n_frames: int, k: int, keyframes: Sequence[int] | None = None, last: int | None = None) -> list[int]:
    """Up to ``k`` frame indices in ``[0, last]`` (default ``n_frames - 1``), evenly spread: over
    ``keyframes`` where given (those in range), else over all frames.  Sorted, distinct."""
    last = n_frames - 1 if last is None else min(int(last), n_frames - 1)
    if last < 0 or k <= 0:
        return []
    pool = np.arange(last + 1)
    if keyframes:
        kf = np.unique(np.asarray([int(i) for i in keyframes], dtype=np.int64))
        kf = kf[(kf >= 0) & (kf <= last)]
        if len(kf):
            pool = kf
    if len(pool) <= k:
        return [int(i) for i in pool]
    pos = np.unique(np.linspace(0, len(pool) - 1, k).round().astype(np.int64))
    return [int(pool[p]) for p in pos]


def depth_views(frames: list, predictor) -> list[DepthView]:
    """The predicted depth of each frame (one batch through ``predictor.predict_depth``)."""
    if not frames:
        return []
    images = np.stack([np.asarray(f.image, np.float32) for f in frames])
    depths = np.asarray(predictor.predict_depth(images), dtype=np.float32)
    return [
        DepthView(
            int(f.index),
            np.asarray(f.image),
            depths[i],
            None if getattr(f, "depth", None) is None else np.asarray(f.depth, np.float32),
        )
        for i, f in enumerate(frames)
    ]


def feature_views(pairs: list[tuple], frontend=None) -> list[FeatureView]:
    """ORB features of each ``(frame, next_frame)`` pair and their verified matches (the front
    end's detector and matching settings, ``frontend``: a FrontendConfig, default its defaults)."""
    from ..frontend.features import FrontendConfig, OrbDetector, match_descriptors, prepare_frame
    from ..frontend.geometry import essential_ransac
    from ..frontend.initializer import InitConfig

    cfg = frontend if frontend is not None else FrontendConfig()
    det = OrbDetector(cfg)
    threshold = InitConfig().essential_threshold_px
    out = []
    for fa, fb in pairs:
        a, b = prepare_frame(fa, cfg, det), prepare_frame(fb, cfg, det)
        m = match_descriptors(
            a.features.descriptors,
            b.features.descriptors,
            ratio=cfg.ratio,
            max_hamming=cfg.max_hamming,
            cross_check=cfg.cross_check,
        )
        uv_from, uv_to = a.features.uv[m[:, 0]], b.features.uv[m[:, 1]]
        _, inl = essential_ransac(uv_from, uv_to, a.intrinsics.K, threshold)
        out.append(FeatureView(int(fa.index), int(fb.index), a.gray, a.features.uv, uv_from, uv_to, inl))
    return out


def collect_visuals(
    seq, stats: dict, predictor=None, frontend=None, depth_frames: int = 4, feature_frames: int = 3
) -> Visuals:
    """Read a few frames of ``seq`` again and make its :class:`Visuals`.

    ``stats``: the run's statistics (``frames``: how many frames the run used; ``keyframes_list``,
    where the pipeline gives it, to show true keyframes); ``predictor``: the networks (None: no
    depth strip).  A frame that cannot be read is left out with a note, never an error."""
    n = int(stats.get("frames") or len(seq))
    n = min(n, len(seq))
    kf = stats.get(KEYFRAMES_KEY)
    vis = Visuals(keyframes_known=bool(kf))
    cache: dict[int, object] = {}

    def frame(i: int):
        if i not in cache:
            cache[i] = seq[i]
        return cache[i]

    try:
        if predictor is not None:
            frames = [frame(i) for i in pick_frames(n, depth_frames, kf)]
            vis.depth = depth_views(frames, predictor)
        else:
            vis.notes.append("no depth network in this run (geometry only): no depth maps")
        picks = pick_frames(n, feature_frames, kf, last=n - 2)
        vis.features = feature_views([(frame(i), frame(i + 1)) for i in picks], frontend)
    except (InputError, OSError, ValueError, RuntimeError, IndexError) as exc:
        # the report must not fail because a frame cannot be read again (moved since the run)
        logger.warning("report images of %s: %s", getattr(seq, "name", "?"), exc)
        vis.notes.append(f"frames could not be read again for the images ({exc.__class__.__name__}: {exc})")
    return vis


# --------------------------------------------------------------------------- drawing
#: the width of a report page's content, inches at the saved resolution
_PAGE_IN = 11.0


def _figure(w_in: float, h_in: float):
    from .plots import _plot_modules

    _, Figure = _plot_modules()
    return Figure(figsize=(w_in, h_in), layout="constrained")


def _depth_norm(maps: list[np.ndarray]):
    from matplotlib.colors import LogNorm

    vals = np.concatenate([m[np.isfinite(m) & (m > 0)].ravel() for m in maps]) if maps else np.zeros(0)
    if len(vals) == 0:
        return LogNorm(0.1, 1.0)
    lo, hi = np.percentile(vals, [2, 98])
    lo = max(float(lo), 1e-6)
    hi = max(float(hi), lo * 1.01)
    return LogNorm(lo, hi)


def _masked(depth: np.ndarray) -> np.ndarray:
    return np.ma.masked_where(~(np.isfinite(depth) & (depth > 0)), depth)


def depth_strip_figure(views: list[DepthView], title: str | None = None):
    """A matplotlib Figure: each view's input frame beside its predicted depth (and the dataset's);
    wide frames one per row, others one per column; one colour bar per kind of depth."""
    kinds = ["input frame", "predicted depth"] + (["dataset depth"] if any(v.sensor is not None for v in views) else [])
    h, w = views[0].image.shape[:2]
    wide = w / h >= 1.6
    rows, cols = (len(views), len(kinds)) if wide else (len(kinds), len(views))
    cell_w = min(_PAGE_IN / cols, w / SAVE_DPI)  # never magnified: no blur, no bloated PNG
    fig = _figure(cols * cell_w, rows * (cell_w * h / w + 0.25) + 0.9)
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False))
    grid = axes if wide else axes.T  # grid[view, kind]
    norm_pred = _depth_norm([v.depth for v in views])
    norm_sensor = _depth_norm([v.sensor for v in views if v.sensor is not None])
    mappables: dict[str, object] = {}
    for i, v in enumerate(views):
        for j, kind in enumerate(kinds):
            ax = grid[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if kind == "input frame":
                img = np.clip(np.asarray(v.image, np.float32), 0, 1)
                ax.imshow(img if img.ndim == 3 else img, cmap=None if img.ndim == 3 else "gray")
                ax.set_title(f"frame {v.index}", fontsize=9)
            elif kind == "predicted depth":
                mappables[kind] = ax.imshow(_masked(v.depth), cmap="magma_r", norm=norm_pred)
                ax.set_title(f"frame {v.index}: predicted depth", fontsize=9)
            elif v.sensor is not None:
                mappables[kind] = ax.imshow(_masked(v.sensor), cmap="magma_r", norm=norm_sensor)
                ax.set_title(f"frame {v.index}: the dataset's depth", fontsize=9)
            else:
                ax.set_axis_off()
    for kind, m in mappables.items():
        j = kinds.index(kind)
        label = "predicted depth [network unit]" if kind == "predicted depth" else "the dataset's depth [m]"
        fig.colorbar(
            m,
            ax=list(grid[:, j]),
            orientation="horizontal" if wide else "vertical",
            fraction=0.05,
            shrink=0.8,
            label=label,
        )
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def features_figure(views: list[FeatureView], title: str | None = None):
    """A matplotlib Figure: each frame's ORB keypoints (small dots) and the matches into the next
    frame as motion vectors, green where consistent with the epipolar geometry, red where not."""
    from matplotlib.collections import LineCollection

    h, w = views[0].gray.shape[:2]
    wide = w / h >= 1.6
    rows, cols = (len(views), 1) if wide else (1, len(views))
    cell_w = min(_PAGE_IN / cols, 1.5 * w / SAVE_DPI)  # magnified at most 1.5 times, to see the vectors
    fig = _figure(cols * cell_w, rows * (cell_w * h / w + 0.3))
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, v in zip(axes, views):
        ax.imshow(v.gray, cmap="gray", vmin=0, vmax=255)
        if len(v.uv):
            ax.scatter(v.uv[:, 0], v.uv[:, 1], s=3, c="#4fc3f7", linewidths=0, alpha=0.8)
        for mask, color in ((~v.inliers, "#ff5252"), (v.inliers, "#69f0ae")):
            if mask.any():
                seg = np.stack([v.uv_from[mask], v.uv_to[mask]], axis=1)
                ax.add_collection(LineCollection(list(seg), colors=color, linewidths=1.0))
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(
            f"frame {v.index}: {len(v.uv)} ORB features, {len(v.uv_from)} matched to frame "
            f"{v.next_index}, {int(v.inliers.sum())} consistent with the epipolar geometry",
            fontsize=9,
        )
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
