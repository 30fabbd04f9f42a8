"""Is a depth network's output usable at all?  (Before asking whether it is accurate.)

The start-up domain check (:mod:`lvo.pipeline.domain`) measures how well the predicted depth
localizes the next frames; depth maps that are NaN or constant give it nothing to measure, and
it used to let them through.  :func:`depth_is_usable` refuses them first:

* *valid*: the fraction of pixels with a finite, positive depth, over all maps, must be at least
  ``min_valid_fraction`` (a network's depth is bounded and finite wherever it works; NaN or
  infinite values mean broken weights or inputs);
* *varying*: the median over the maps of the spread of log-depth (95th minus 5th percentile over
  the valid pixels) must be at least ``min_log_spread``.  A constant map has spread 0; real
  scenes have spreads near 1 or more (a street from 5 to 50 m: 2.3), and even an untrained
  network's output varies by about 0.2, so the default 0.01 (a 1 % change across the image)
  catches only maps that carry no depth.

Network depth only: a depth sensor's maps have holes (0 = no value) by design.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

MIN_VALID_FRACTION = 0.9
MIN_LOG_SPREAD = 0.01


@dataclass(frozen=True)
class DepthUsability:
    """The verdict of :func:`depth_is_usable`; true in a boolean context when usable."""

    usable: bool
    reason: str  # "" when usable
    valid_fraction: float  # finite, positive pixels over all maps
    log_spread: float | None  # median over the maps of (p95 - p5) of log depth; None without valid pixels

    def __bool__(self) -> bool:
        return self.usable

    def as_dict(self) -> dict:
        return {
            "depth_usable": self.usable,
            "depth_unusable_reason": self.reason or None,
            "depth_valid_fraction": self.valid_fraction,
            "depth_log_spread": self.log_spread,
        }


def depth_is_usable(
    depth_maps, min_valid_fraction: float = MIN_VALID_FRACTION, min_log_spread: float = MIN_LOG_SPREAD
) -> DepthUsability:
    """Whether predicted depth maps (one (H, W) map, a list of them or an (N, H, W) stack) carry
    depth; see the module docstring for the two tests and their defaults."""
    maps = (
        [np.asarray(depth_maps, dtype=np.float64)]
        if np.ndim(depth_maps) == 2
        else [np.asarray(m, dtype=np.float64) for m in depth_maps]
    )
    if not maps or any(m.ndim != 2 or m.size == 0 for m in maps):
        raise ValueError("depth_is_usable needs (H, W) depth maps")
    total = sum(m.size for m in maps)
    valid_masks = [np.isfinite(m) & (m > 0) for m in maps]
    valid = sum(int(v.sum()) for v in valid_masks) / total
    spreads = []
    for m, v in zip(maps, valid_masks):
        if v.sum() >= 2:
            logd = np.log(m[v])
            p5, p95 = np.percentile(logd, [5, 95])
            spreads.append(float(p95 - p5))
    spread = float(np.median(spreads)) if spreads else None
    if valid < min_valid_fraction:
        bad = 1.0 - valid
        why = (
            f"{bad:.0%} of the predicted depth is NaN, infinite or not positive "
            f"(at most {1 - min_valid_fraction:.0%} allowed)"
        )
        return DepthUsability(False, why, valid, spread)
    if spread is None or spread < min_log_spread:
        why = (
            f"the predicted depth is constant (log-depth spread {spread if spread is not None else 0:.3g} "
            f"< {min_log_spread:g})"
        )
        return DepthUsability(False, why, valid, spread)
    return DepthUsability(True, "", valid, spread)
