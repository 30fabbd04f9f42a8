"""The training config: typed sections read from YAML (unknown keys and wrong types refused).

A config file has the sections ``data``, ``model``, ``loss``, ``optim``, ``train`` and
``validation`` (every key optional, defaults below) plus ``name`` and ``seed``.  It is loaded with
:func:`lvo.config.load_config`, which raises :class:`lvo.errors.InputError` naming the file and
the dotted key.  Checkpoints store the config as a plain dict (:func:`config_to_dict`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..config import from_dict, load_config
from ..errors import InputError
from ..nets.checkpoint import MAX_INPUT_SIDE, MAX_N_FRAMES, MAX_WIDTH, MIN_INPUT_SIDE

TEST_SEQUENCES = ("09", "10")  # KITTI odometry test sequences: never trained on


@dataclass
class DataConfig:
    kind: Literal["kitti_odometry", "kitti_raw"] = "kitti_odometry"
    root: str | None = None            # data root; --data overrides
    sequences: list[str] = field(default_factory=lambda: [f"{i:02d}" for i in range(9)])
    camera: int | None = None          # None: camera 2, falling back to 0
    train_list: str | None = None      # kitti_raw: frame list (relative to the root if not absolute)
    val_list: str | None = None
    height: int = 128
    width: int = 416
    holdout_fraction: float = 0.0         # kitti_odometry: last fraction of each sequence held out for validation
    stride: int = 1                       # step between window starts
    scale_max: float = 1.15               # scale-crop factor drawn from U(1, scale_max)
    flip: bool = True
    cache: bool = False                   # keep the resized frames in memory
    workers: int = 2


@dataclass
class ModelConfig:
    n_frames: int = 3
    target: Literal["first", "centre"] = "first"
    depth_width: float = 1.0
    pose_width: float = 1.0
    direct: bool = False                  # direct non-adjacent pose head T_0->k
    min_depth: float = 0.1
    max_depth: float = 100.0


@dataclass
class LossConfig:
    smooth_weight: float = 0.5
    smooth_scale_decay: float = 1.0
    num_scales: int = 4
    ssim: bool = False
    min_reprojection: bool = False
    automask: bool = False
    edge_aware_smoothness: bool = False
    normalize_smoothness: bool = False
    direct_weight: float = 1.0


@dataclass
class OptimConfig:
    lr: float = 2e-4
    beta1: float = 0.9
    beta2: float = 0.999
    batch_size: int = 4
    max_steps: int = 200000
    lr_decay_steps: list[int] = field(default_factory=list)   # multiply lr by lr_decay_factor at these steps
    lr_decay_factor: float = 0.1
    grad_clip: float | None = None


@dataclass
class TrainConfig:
    log_every: int = 10
    checkpoint_every: int = 500
    consistency_every: int = 100          # gtsam window-consistency check interval (0 = off)
    threads: int | None = None         # torch threads per process (None: torch's default)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = True                      # mixed precision on CUDA (ignored on CPU)


@dataclass
class ValidationConfig:
    every: int = 1000                     # steps between validations (0 = off)
    sequences: list[str] = field(default_factory=list)  # extra held-out sequences (never 09/10 in training configs)
    depth_frames: int = 40                # frames per validation for the depth metrics
    snippets: int = 40                    # 5-frame snippets for the snippet ATE
    loss_windows: int = 16                # held-out windows for the validation loss (0 = none)


@dataclass
class Config:
    name: str = "run"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)

    @property
    def target_index(self) -> int:
        return 0 if self.model.target == "first" else self.model.n_frames // 2


def _check_values(cfg: Config, where: str) -> Config:
    def bad(msg):
        raise InputError(msg, where)

    m, d, o = cfg.model, cfg.data, cfg.optim
    if not 2 <= m.n_frames <= MAX_N_FRAMES:
        bad(f"model.n_frames: a window needs 2..{MAX_N_FRAMES} frames, got {m.n_frames}")
    if not (0 < m.depth_width <= MAX_WIDTH and 0 < m.pose_width <= MAX_WIDTH):
        bad(f"model.depth_width / model.pose_width must be in (0, {MAX_WIDTH:g}]")
    if not (0 < m.min_depth < m.max_depth):
        bad("model.min_depth must be positive and below model.max_depth")
    if not (MIN_INPUT_SIDE <= d.height <= MAX_INPUT_SIDE and MIN_INPUT_SIDE <= d.width <= MAX_INPUT_SIDE):
        bad(f"data.height/width must be in [{MIN_INPUT_SIDE}, {MAX_INPUT_SIDE}] each, got {d.height}x{d.width}")
    if d.scale_max < 1.0:
        bad("data.scale_max must be >= 1")
    if not 0.0 <= d.holdout_fraction < 1.0:
        bad("data.holdout_fraction must be in [0, 1)")
    if d.stride < 1 or d.workers < 0:
        bad("data.stride must be >= 1 and data.workers >= 0")
    if o.batch_size < 1 or o.max_steps < 1 or not o.lr > 0:
        bad("optim.batch_size must be >= 1, optim.max_steps >= 1 (0 steps would write an untrained model), "
            "optim.lr > 0")
    if not 1 <= cfg.loss.num_scales <= 4:
        bad("loss.num_scales must be 1..4")
    if d.kind == "kitti_odometry":
        leak = sorted(set(d.sequences) & set(TEST_SEQUENCES))
        if leak:
            bad(f"data.sequences: {', '.join(leak)} are KITTI odometry test sequences and are never trained on")
        if not d.sequences:
            bad("data.sequences is empty")
    elif d.train_list is None:
        bad("data.train_list is required for data.kind: kitti_raw")
    for key in ("log_every", "checkpoint_every", "consistency_every"):
        if getattr(cfg.train, key) < 0:
            bad(f"train.{key} must be >= 0")
    return cfg


def load_train_config(path: str | Path) -> Config:
    """Read and check a training config (InputError naming the file and key on any problem)."""
    cfg = load_config(path, Config)
    return _check_values(cfg, str(path))


def config_from_dict(data: dict, where: str = "<checkpoint config>") -> Config:
    return _check_values(from_dict(Config, data, where), where)


def config_to_dict(cfg: Config) -> dict:
    """Plain nested dict (strings, numbers, bools, lists, None) for YAML and checkpoints."""
    return dataclasses.asdict(cfg)
