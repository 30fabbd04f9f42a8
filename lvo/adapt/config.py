"""Settings of test-time adaptation (typed: :func:`lvo.config.from_dict` refuses unknown keys and bad values).

The loss and batches are those of the demo model's recipe (``configs/synthetic_cpu.yaml``):
L1 photometric error over 4 scales, mean-normalised second-order smoothness with weight 0.01,
batches of 4 windows with its augmentation (scale-crop up to 1.15, flips), Adam with beta1 0.9.

The schedule was measured on the sample data (``tools/bench_adapt.py``; seq1 of kitti_mini, 500
steps): a constant 2e-4 (the paper's rate) left the raw network at ATE 0.27 m / snippet ATE
0.021 after 600 steps; 1e-3 learned faster but its figures jumped from one checkpoint to the
next (snippet ATE 0.012-0.020); 2e-3 falling linearly to 0 over the budget ends on settled
weights and learned most (0.19-0.23 m, 0.013-0.015 over three seeds); 3e-3 was worse again.
SSIM with the per-pixel minimum and auto-masking (at 5e-4) was worse on seq1 (0.45 m) and twice as slow.
The same settings improved the synthetic 09/10 and TUM figures too (see the bench).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Annotated, Literal

from ..config import at_least, doc, fraction, from_dict, load_config, positive, validate
from ..errors import InputError
from ..nets.checkpoint import MAX_INPUT_SIDE, MIN_INPUT_SIDE

logger = logging.getLogger(__name__)

#: optimizer steps when neither a step count nor a time budget is given
DEFAULT_STEPS = 500


@dataclass
class AdaptLoss:
    smooth_weight: Annotated[float, at_least(0.0, "disparity smoothness weight")] = 0.01
    normalize_smoothness: Annotated[bool, doc("smoothness on the mean-normalised disparity")] = True
    smooth_scale_decay: Annotated[float, positive("smoothness weight factor per scale")] = 1.0
    num_scales: Annotated[int, at_least(1, "pyramid scales in the loss (1..4)")] = 4
    ssim: Annotated[bool, doc("SSIM + L1 photometric error instead of L1")] = False
    min_reprojection: Annotated[bool, doc("per-pixel minimum over the source frames")] = False
    automask: Annotated[bool, doc("leave out pixels the unwarped sources explain (static)")] = False
    edge_aware_smoothness: Annotated[bool, doc("first-order edge-aware smoothness")] = False


@dataclass
class AdaptConfig:
    steps: Annotated[int | None, at_least(1, "optimizer steps (None: 500 unless seconds is set)")] = None
    seconds: Annotated[float | None, positive("time budget of the optimizer steps, seconds")] = None
    lr: Annotated[float, positive("Adam learning rate (at the start)")] = 2e-3
    lr_decay: Annotated[Literal["linear", "none"], doc("linear: the rate falls to 0 over the step or time budget")] = (
        "linear"
    )
    beta1: Annotated[float, fraction("Adam beta1")] = 0.9
    beta2: Annotated[float, fraction("Adam beta2")] = 0.999
    batch_size: Annotated[int, at_least(1, "windows per step")] = 4
    max_windows: Annotated[int, at_least(1, "windows sampled across the sequence (bounds memory and reading)")] = 256
    eval_windows: Annotated[int, at_least(1, "evenly spaced windows for the photometric loss before/after")] = 32
    scale_max: Annotated[float, at_least(1.0, "scale-crop augmentation factor U(1, scale_max)")] = 1.15
    flip: Annotated[bool, doc("random horizontal flips")] = True
    grad_clip: Annotated[float | None, positive("gradient norm clip (None: off)")] = None
    explode_factor: Annotated[
        float, positive("a batch's photometric loss above this multiple of the reference stops adapting")
    ] = 5.0
    threads: Annotated[int | None, at_least(1, "torch threads while adapting (None: leave as set)")] = None
    height: Annotated[
        int | None, at_least(MIN_INPUT_SIDE, "network input height to adapt (and run) at; None: the model's")
    ] = None
    width: Annotated[int | None, at_least(MIN_INPUT_SIDE, "network input width, with height")] = None
    loss: AdaptLoss = field(default_factory=AdaptLoss)

    def budget(self) -> tuple[int | None, float | None]:
        """(steps, seconds): the steps default to DEFAULT_STEPS when neither is set."""
        if self.steps is None and self.seconds is None:
            return DEFAULT_STEPS, None
        return self.steps, self.seconds


def _check(cfg: AdaptConfig, where: str) -> AdaptConfig:
    if not 1 <= cfg.loss.num_scales <= 4:
        raise InputError(f"loss.num_scales must be 1..4, got {cfg.loss.num_scales}", where)
    if (cfg.height is None) != (cfg.width is None):
        raise InputError("height and width go together (both, or neither: the model's input size)", where)
    for key in ("height", "width"):
        v = getattr(cfg, key)
        if v is not None and v > MAX_INPUT_SIDE:
            raise InputError(f"{key} must be at most {MAX_INPUT_SIDE}, got {v}", where)
    return cfg


def load_adapt_config(path) -> AdaptConfig:
    """Adaptation settings from a YAML file (every key optional; ``configs/adapt_default.yaml``
    lists them all with their meaning); InputError naming the file and the key."""
    return _check(load_config(path, AdaptConfig), str(path))


def adapt_config(values: dict | AdaptConfig | None = None, where: str = "adaptation settings", **over) -> AdaptConfig:
    """An :class:`AdaptConfig` from a dict (or a config), with keyword overrides; checked."""
    if isinstance(values, AdaptConfig):
        base = {k: getattr(values, k) for k in values.__dataclass_fields__}
        base["loss"] = vars(values.loss).copy()
    else:
        base = dict(values or {})
    base.update({k: v for k, v in over.items()})
    if isinstance(base.get("loss"), AdaptLoss):
        base["loss"] = vars(base["loss"]).copy()
    cfg = from_dict(AdaptConfig, base, where)
    validate(cfg, where)
    return _check(cfg, where)
