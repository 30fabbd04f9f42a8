"""Depth evaluation on the Eigen protocol (as SfMLearner / Monodepth2 evaluate KITTI depth).

Per image, with ground truth ``gt`` (H, W) metres (0 = no value) and a prediction ``pred`` (h, w):

1. the prediction is resized bilinearly to (H, W);
2. valid pixels: ``min_depth < gt < max_depth`` (1e-3, 80 m) inside the Garg crop, rows
   [0.40810811 H, 0.99189189 H), cols [0.03594771 W, 0.96405229 W) (bounds truncated to int);
3. per-image median scaling: ``pred *= median(gt) / median(pred)`` over the valid pixels;
4. the scaled prediction is clamped to [min_depth, max_depth];
5. abs_rel = mean(|gt - pred| / gt), sq_rel = mean((gt - pred)^2 / gt), rmse, rmse_log (natural
   log), a1/a2/a3 = fraction with max(gt/pred, pred/gt) < 1.25, 1.25^2, 1.25^3.

The figures are computed per image and averaged over images.  :func:`depth_metrics` is pure
numpy (for a trainer's validation); :func:`evaluate_depth_dirs` reads files and raises
:class:`lvo.errors.InputError` naming the file for anything wrong.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from ..data.frames import read_depth_png
from ..errors import InputError

logger = logging.getLogger(__name__)

METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)  # rows top/bottom, cols left/right (fractions)
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """Boolean (H, W) mask of the Garg crop."""
    top, bottom, left, right = (np.array(GARG_CROP) * [height, height, width, width]).astype(np.int32)
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def resize_prediction(pred: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of a depth prediction (h, w) to (H, W), float32."""
    pred = np.asarray(pred, dtype=np.float32)
    if pred.shape == (height, width):
        return pred
    return cv2.resize(pred, (width, height), interpolation=cv2.INTER_LINEAR)


def image_depth_errors(
    gt: np.ndarray,
    pred: np.ndarray,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    crop: bool = True,
    median_scaling: bool = True,
) -> dict:
    """Eigen-protocol errors of one image: gt (H, W) metres (0 = none), pred (h, w) metres.

    Returns the seven metrics plus ``ratio`` (the median scale applied, 1 without scaling) and
    ``pixels`` (valid pixel count).  No valid pixel, or a prediction whose median over the valid
    pixels is not positive -> ValueError.
    """
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 2:
        raise ValueError(f"ground-truth depth must be (H, W), got shape {gt.shape}")
    pred = np.squeeze(np.asarray(pred, dtype=np.float32))
    if pred.ndim != 2:
        raise ValueError(f"predicted depth must be (H, W), got shape {pred.shape}")
    if not np.all(np.isfinite(pred)):
        raise ValueError("predicted depth has non-finite values")
    H, W = gt.shape
    pred = resize_prediction(pred, H, W).astype(np.float64)
    mask = (gt > min_depth) & (gt < max_depth)
    if crop:
        mask &= garg_crop_mask(H, W)
    if not np.any(mask):
        raise ValueError("no valid ground-truth pixel")
    g, p = gt[mask], pred[mask]
    ratio = 1.0
    if median_scaling:
        med = float(np.median(p))
        if not med > 0:
            raise ValueError(f"predicted depth has a non-positive median ({med}) over the valid pixels")
        ratio = float(np.median(g)) / med
        p = p * ratio
    p = np.clip(p, min_depth, max_depth)
    thresh = np.maximum(g / p, p / g)
    out = {
        "abs_rel": float(np.mean(np.abs(g - p) / g)),
        "sq_rel": float(np.mean((g - p) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((g - p) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }
    out["ratio"] = ratio
    out["pixels"] = int(mask.sum())
    return out


def average_errors(per_image: Iterable[dict]) -> dict:
    """Mean of per-image metrics; adds ``count`` and the median scale ratios' median and std."""
    rows = list(per_image)
    if not rows:
        raise ValueError("no image to average")
    out = {k: float(np.mean([r[k] for r in rows])) for k in METRIC_KEYS}
    ratios = np.array([r["ratio"] for r in rows])
    out["count"] = len(rows)
    out["ratio_median"] = float(np.median(ratios))
    out["ratio_std"] = float(np.std(ratios))
    return out


def depth_metrics(
    gt, pred, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH, crop: bool = True, median_scaling: bool = True
) -> dict:
    """Eigen-protocol depth metrics, computed per image and averaged.

    ``gt``: one (H, W) map or a sequence / (N, H, W) stack in metres (0 = none); ``pred``: the
    matching (h, w) predictions (any size, resized bilinearly; (N, 1, h, w) is accepted).
    ``crop=False`` drops the Garg crop, ``median_scaling=False`` the per-image scaling.
    Returns abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, count, ratio_median, ratio_std.
    """

    def as_list(x):
        if isinstance(x, np.ndarray):
            return [x] if x.ndim == 2 else list(x)
        x = list(x)
        return [np.asarray(x)] if x and np.ndim(x[0]) == 1 else x  # a nested list holding one map

    gts, preds = as_list(gt), as_list(pred)
    if len(gts) != len(preds):
        raise ValueError(f"{len(gts)} ground-truth maps but {len(preds)} predictions")
    return average_errors(
        image_depth_errors(g, p, min_depth, max_depth, crop, median_scaling) for g, p in zip(gts, preds)
    )


# --- directories -----------------------------------------------------------------------------------

PRED_SUFFIXES = (".png", ".npy")


def read_prediction(path: str | Path) -> np.ndarray:
    """A predicted depth map: 16-bit PNG (metres x 256) or ``.npy`` (H, W) / (1, H, W) / (H, W, 1)."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        return read_depth_png(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"unreadable .npy depth ({exc.__class__.__name__})", path) from None
    arr = np.squeeze(arr)
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
        raise InputError(f"a depth .npy must hold one (H, W) map, found {arr.dtype} with shape {arr.shape}", path)
    return arr.astype(np.float32)


def _list(dir_: Path, suffixes: tuple[str, ...], role: str) -> dict[str, Path]:
    if not dir_.is_dir():
        raise InputError(f"{role} directory not found", dir_)
    out: dict[str, Path] = {}
    for p in sorted(dir_.iterdir()):
        if p.is_file() and p.suffix.lower() in suffixes:
            if p.stem in out:
                raise InputError(f"two {role} files share the name {p.stem!r} ({out[p.stem].name})", p)
            out[p.stem] = p
    if not out:
        raise InputError(f"no {role} depth files ({' or '.join(suffixes)}) in directory", dir_)
    return out


def match_depth_files(pred_dir: str | Path, gt_dir: str | Path) -> list[tuple[Path, Path]]:
    """Pairs (prediction, ground truth) matched by file stem; GT files are 16-bit PNGs.

    Every GT file needs a prediction and every prediction a GT file, else InputError naming the
    file without a partner.
    """
    preds = _list(Path(pred_dir), PRED_SUFFIXES, "prediction")
    gts = _list(Path(gt_dir), (".png",), "ground-truth")
    for stem, g in gts.items():
        if stem not in preds:
            raise InputError(f"no prediction {stem}.png or {stem}.npy for this ground truth in {pred_dir}", g)
    for stem, p in preds.items():
        if stem not in gts:
            raise InputError(f"no ground truth {stem}.png for this prediction in {gt_dir}", p)
    return [(preds[s], gts[s]) for s in sorted(gts)]


#: ground-truth depth PNG conventions: units per metre, depth cap (m), Garg crop
DEPTH_PROTOCOLS = {"kitti": (256.0, 80.0, True), "tum": (5000.0, 10.0, False)}


def evaluate_depth_dirs(
    pred_dir: str | Path,
    gt_dir: str | Path,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    crop: bool = True,
    median_scaling: bool = True,
    progress: bool = True,
    gt_per_metre: float = 256.0,
) -> dict:
    """Eigen-protocol metrics over a directory of predictions against a directory of GT PNGs.

    ``gt_per_metre``: the ground truth's PNG units per metre (KITTI 256; TUM RGB-D's Kinect 5000)."""
    from tqdm import tqdm

    if not (max_depth > min_depth):
        raise InputError(f"--max-depth must exceed {min_depth}, got {max_depth}")
    pairs = match_depth_files(pred_dir, gt_dir)
    rows = []
    if not (np.isfinite(gt_per_metre) and gt_per_metre > 0):
        raise InputError(f"the ground truth's units per metre must be positive, got {gt_per_metre}")
    for pred_path, gt_path in tqdm(pairs, desc="depth", unit="img", disable=not progress, leave=False):
        gt = read_depth_png(gt_path) * np.float32(256.0 / gt_per_metre)
        pred = read_prediction(pred_path)
        try:
            rows.append(image_depth_errors(gt, pred, min_depth, max_depth, crop, median_scaling))
        except ValueError as exc:
            culprit = gt_path if "ground-truth" in str(exc) else pred_path
            raise InputError(str(exc), culprit) from None
    return average_errors(rows)
