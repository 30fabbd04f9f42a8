"""The training config: typed sections read from YAML (unknown keys and wrong types refused).

A config file has the sections ``data``, ``model``, ``loss``, ``optim``, ``train`` and
``validation`` (every key optional, defaults below) plus ``name`` and ``seed``.  It is loaded with
:func:`lvo.config.load_config`, which raises :class:`lvo.errors.InputError` naming the file and
the dotted key.  Checkpoints store the config as a plain dict (:func:`config_to_dict`).

Data comes from a KITTI odometry root (``kind: kitti_odometry``, ``sequences``), a KITTI raw
root with a frame list (``kind: kitti_raw``), or a list of inputs of any layout the input layer
reads (``kind: inputs``, ``inputs``: KITTI odometry sequence folders and raw drives, TUM RGB-D,
EuRoC, ROS bags, image folders, videos; see :func:`lvo.data.source.open_input`)::

    data:
      inputs:
        - ../shared/data/tum_mini/rgbd_dataset_freiburg1_rpy
        - {path: drive.mp4, camera: phone.yaml, stride: 2}

Relative input paths are taken from ``data.root`` when it is set (``--data``), else from the
working folder.  A non-empty ``inputs`` list makes the kind ``inputs``.

Command-line overrides (:func:`apply_overrides`): ``--set section.key=value`` (the value typed by
the field it sets; unknown keys refused with the dotted key) and ``--sequences``
(:func:`parse_sequence_list`).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, get_args, get_origin, get_type_hints

import yaml

from ..config import from_dict, load_config
from ..errors import InputError
from ..nets.checkpoint import MAX_INPUT_SIDE, MAX_N_FRAMES, MAX_WIDTH, MIN_INPUT_SIDE

TEST_SEQUENCES = ("09", "10")  # KITTI odometry test sequences: never trained on


@dataclass
class InputSpec:
    """One input of ``data.inputs`` (the arguments of :func:`lvo.data.source.open_input`)."""

    path: str
    camera: str | None = None  # camera YAML (replaces the layout's calibration)
    camera_name: str | None = None  # KITTI 0..3, EuRoC cam0/cam1, TUM fr1/fr2/fr3
    topic: str | None = None  # a bag's image topic
    stride: int = 1
    start: int = 0
    end: int | None = None
    max_diff: float = 0.02  # TUM/EuRoC association tolerance (s)


@dataclass
class DataConfig:
    kind: Literal["kitti_odometry", "kitti_raw", "inputs"] = "kitti_odometry"
    root: str | None = None  # data root; --data overrides
    inputs: list[str | InputSpec] = field(default_factory=list)  # kind inputs: paths of any layout
    sequences: list[str] = field(default_factory=lambda: [f"{i:02d}" for i in range(9)])
    camera: int | None = None  # None: camera 2, falling back to 0
    train_list: str | None = None  # kitti_raw: frame list (relative to the root if not absolute)
    val_list: str | None = None
    height: int = 128
    width: int = 416
    holdout_fraction: float = 0.0  # kitti_odometry: last fraction of each sequence held out for validation
    stride: int = 1  # step between window starts
    scale_max: float = 1.15  # scale-crop factor drawn from U(1, scale_max)
    flip: bool = True
    cache: bool = False  # keep the resized frames in memory
    workers: int = 2


@dataclass
class ModelConfig:
    n_frames: int = 3
    target: Literal["first", "centre"] = "first"
    depth_width: float = 1.0
    pose_width: float = 1.0
    direct: bool = False  # direct non-adjacent pose head T_0->k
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
    lr_decay_steps: list[int] = field(default_factory=list)  # multiply lr by lr_decay_factor at these steps
    lr_decay_factor: float = 0.1
    grad_clip: float | None = None


@dataclass
class TrainConfig:
    init: str | None = None  # start from this model or training checkpoint's weights (--init)
    log_every: int = 10
    checkpoint_every: int = 500
    consistency_every: int = 100  # gtsam window-consistency check interval (0 = off)
    threads: int | None = None  # torch threads per process (None: torch's default)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = True  # mixed precision on CUDA (ignored on CPU)


@dataclass
class ValidationConfig:
    every: int = 1000  # steps between validations (0 = off)
    sequences: list[str] = field(default_factory=list)  # extra held-out sequences (never 09/10 in training configs)
    depth_frames: int = 40  # frames per validation for the depth metrics
    snippets: int = 40  # 5-frame snippets for the snippet ATE
    loss_windows: int = 16  # held-out windows for the validation loss (0 = none)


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
        bad(
            "optim.batch_size must be >= 1, optim.max_steps >= 1 (0 steps would write an untrained model), optim.lr > 0"
        )
    if not 1 <= cfg.loss.num_scales <= 4:
        bad("loss.num_scales must be 1..4")
    if d.inputs and d.kind == "kitti_odometry":
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(d, kind="inputs"))
        d = cfg.data
    if d.kind == "inputs":
        if not d.inputs:
            bad("data.inputs is empty (data.kind inputs needs at least one input)")
        for i, spec in enumerate(d.inputs):
            p = Path(spec if isinstance(spec, str) else spec.path)
            if not str(p):
                bad(f"data.inputs[{i}]: empty path")
            if p.parent.name == "sequences" and p.name in TEST_SEQUENCES:
                bad(f"data.inputs[{i}]: {p} is KITTI odometry test sequence {p.name}, never trained on")
            if not isinstance(spec, str) and (spec.stride < 1 or spec.start < 0):
                bad(f"data.inputs[{i}]: stride must be >= 1 and start >= 0")
    elif d.inputs:
        bad(f"data.inputs is given but data.kind is {d.kind}: give one")
    elif d.kind == "kitti_odometry":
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


def input_spec(item: str | InputSpec) -> InputSpec:
    """An entry of ``data.inputs`` as an :class:`InputSpec` (a bare path has the defaults)."""
    return InputSpec(item) if isinstance(item, str) else item


# ----------------------------------------------------------------------------- command-line overrides
def parse_sequence_list(items: Sequence[str], where: str = "--sequences") -> list[str]:
    """``--sequences`` values -> sequence names: commas or spaces between names, ``A-B`` a numeric
    range (inclusive, zero-padded to the width of A, at least 2: ``00-08``); any other name as it is."""
    out: list[str] = []
    for item in items:
        for tok in str(item).replace(",", " ").split():
            a, sep, b = tok.partition("-")
            if sep and a.isdigit() and b.isdigit():
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise InputError(f"bad range {tok!r}: the end is before the start", where)
                width = max(2, len(a))
                out.extend(f"{k:0{width}d}" for k in range(lo, hi + 1))
            else:
                out.append(tok)
    if not out:
        raise InputError("no sequence named", where)
    return list(dict.fromkeys(out))  # first occurrence of each, in order


def _field_type(cls, name: str):
    return get_type_hints(cls, include_extras=True)[name]


def _coerce(text: str, tp, key: str, where: str):
    """The text of ``--set key=text`` as a value of the field type ``tp`` (checked afterwards by
    :func:`lvo.config.from_dict`)."""
    origin = get_origin(tp)
    if origin is Annotated:
        return _coerce(text, get_args(tp)[0], key, where)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if type(None) in get_args(tp) and text.strip().lower() in ("null", "none", "~", ""):
            return None
        for a in args:
            try:
                value = _coerce(text, a, key, where)
            except InputError:
                continue
            if _fits(value, a):
                return value
        return _coerce(text, args[0], key, where)
    if origin in (list, tuple):
        body = text.strip()
        if body.startswith("[") and body.endswith("]"):
            body = body[1:-1]
        item = get_args(tp)[0] if get_args(tp) else str
        parts = [t.strip() for t in body.split(",")] if body.strip() else []
        return [_coerce(t, item, f"{key}[{i}]", where) for i, t in enumerate(parts)]
    if dataclasses.is_dataclass(tp):
        if isinstance(text, str) and not text.lstrip().startswith("{"):
            return text if tp is InputSpec else _not_a_value(key, where)
        return yaml.safe_load(text)
    if tp is str:
        t = text.strip()
        return t[1:-1] if len(t) >= 2 and t[0] == t[-1] and t[0] in "'\"" else t
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        value = text
    if tp is float and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


def _not_a_value(key: str, where: str):
    raise InputError(f"{key} is a section: set one of its keys ({key}.KEY=VALUE)", where)


def _fits(value, tp) -> bool:
    """Whether a coerced value has the plain type ``tp`` (the member of a union to take)."""
    if get_origin(tp) is Annotated:
        tp = get_args(tp)[0]
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if dataclasses.is_dataclass(tp):
        return isinstance(value, dict)
    return True


def apply_overrides(cfg: Config, sets: Sequence[str] = (), sequences: Sequence[str] | None = None) -> Config:
    """``cfg`` with ``--set section.key=value`` overrides (in order) and ``--sequences`` applied,
    then checked as a config file is.  An unknown key is refused naming the dotted key and the
    keys that exist; a value of the wrong type or range is refused naming the key."""
    data = config_to_dict(cfg)
    for item in sets:
        where = f"--set {item}"
        key, eq, text = str(item).partition("=")
        key = key.strip()
        if not eq or not key:
            raise InputError("expected section.key=value", where)
        parts = key.split(".")
        node: dict = data
        cls: type = Config
        for depth, name in enumerate(parts):
            names = [f.name for f in dataclasses.fields(cls)]
            if name not in names:
                prefix = ".".join(parts[:depth])
                raise InputError(
                    f"unknown key {key} (known{' in ' + prefix if prefix else ''}: {', '.join(names)})", where
                )
            tp = _field_type(cls, name)
            if depth < len(parts) - 1:
                if not dataclasses.is_dataclass(tp):
                    raise InputError(f"{'.'.join(parts[: depth + 1])} is a value, not a section", where)
                node, cls = node[name], typing.cast(type, tp)
            else:
                if dataclasses.is_dataclass(tp):
                    _not_a_value(key, where)
                node[name] = _coerce(text, tp, key, where)
        cfg = config_from_dict(data, where)
        data = config_to_dict(cfg)
    if sequences is not None:
        names = parse_sequence_list(sequences)
        if cfg.data.kind != "kitti_odometry":
            raise InputError(
                f"--sequences selects KITTI odometry sequences; data.kind is {cfg.data.kind}", "--sequences"
            )
        data["data"]["sequences"] = names
        cfg = config_from_dict(data, "--sequences " + ",".join(names))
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
