"""Checkpoints: build the networks from an architecture dict, save atomically, load safely.

Two formats, both plain dicts of tensors, strings, numbers, lists and dicts, loaded with
``torch.load(weights_only=True)`` (no pickled code runs):

* training checkpoint (``format: "lvo-train-1"``): ``version`` (lvo), ``step`` (optimizer steps
  done), ``config`` (the full training config as a dict), ``depth`` / ``pose`` (state dicts),
  ``optimizer`` (state dict), ``rng`` (torch / numpy / python RNG states as tensors);
* model checkpoint (``format: "lvo-model-1"``), what inference needs: ``version``,
  ``architecture`` (see :func:`architecture`), ``input`` (``{"height", "width"}``), ``depth``,
  ``pose``.

A checkpoint is untrusted input.  A file that is empty, does not load (truncated, or holding
objects ``weights_only=True`` refuses: torch's whole message is kept), is not one of these, whose
architecture or input size lies outside the bounds below, or whose stored weights do not have
the shapes that architecture implies raises :class:`lvo.errors.InputError` naming the file and
the key.  The sizes are checked before any network is allocated: the expected weight shapes
come from networks built on torch's ``meta`` device (no memory), so a checkpoint can never make
lvo allocate more than the weights the file itself holds.

Bounds: ``n_frames`` in [2, :data:`MAX_N_FRAMES`], ``depth_width`` / ``pose_width`` in
(0, :data:`MAX_WIDTH`], ``0 < min_depth < max_depth`` (finite), ``target`` first|centre,
``direct`` a bool, input height and width in [:data:`MIN_INPUT_SIDE`, :data:`MAX_INPUT_SIDE`].
"""

from __future__ import annotations

import io
import math
import pickle
import random
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from .. import __version__
from ..errors import InputError, float_in_range, int_in_range
from ..fileio import atomic_write_bytes
from .depth import DispNet
from .pose import PoseNet

TRAIN_FORMAT = "lvo-train-1"
MODEL_FORMAT = "lvo-model-1"
ARCH_KEYS = ("n_frames", "target", "depth_width", "pose_width", "direct", "min_depth", "max_depth")
MAX_N_FRAMES = 16  # pose windows of the paper are 3 or 5 frames
MAX_WIDTH = 4.0  # channel multiplier: 4 is a 505M-parameter depth net (2 GB)
MIN_INPUT_SIDE = 8
MAX_INPUT_SIDE = 4096  # 3.3x KITTI's full width


def architecture(model_cfg) -> dict:
    """The architecture dict of a model config (a dataclass or a dict with at least ARCH_KEYS)."""
    src = model_cfg if isinstance(model_cfg, dict) else vars(model_cfg)
    return {k: src[k] for k in ARCH_KEYS}


def build_networks(arch: dict) -> tuple[DispNet, PoseNet]:
    """(depth net, pose net) for an architecture dict."""
    depth = DispNet(arch["depth_width"], arch["min_depth"], arch["max_depth"])
    pose = PoseNet(arch["n_frames"], arch["pose_width"], arch["direct"])
    return depth, pose


def save(path: str | Path, payload: dict) -> None:
    """torch.save ``payload`` to ``path`` atomically (temporary file, then rename)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def _one_line(exc: BaseException) -> str:
    """An exception's whole message on one line (every non-empty line kept, in order)."""
    text = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"{exc.__class__.__name__}: {text}" if text else exc.__class__.__name__


def load(path: str | Path, map_location="cpu") -> dict:
    """Load a checkpoint with ``weights_only=True``; anything wrong -> InputError naming the file."""
    path = Path(path)
    if path.is_dir():
        raise InputError("checkpoint is a folder, not a file", path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"checkpoint cannot be read ({exc.strerror})", path) from None
    if size == 0:
        raise InputError("checkpoint is empty (0 bytes): not a checkpoint, or a write that never completed", path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many kinds (UnpicklingError, RuntimeError, EOFError, ...)
        if isinstance(exc, pickle.UnpicklingError):
            raise InputError(
                "refused: the checkpoint holds objects that safe loading (weights_only=True) does "
                f"not allow, and lvo never runs code from a checkpoint ({_one_line(exc)})",
                path,
            ) from None
        raise InputError(
            f"not a loadable checkpoint, truncated or corrupt? ({size} bytes; {_one_line(exc)})", path
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") not in (TRAIN_FORMAT, MODEL_FORMAT):
        raise InputError(f"not an lvo checkpoint (expected format {TRAIN_FORMAT} or {MODEL_FORMAT})", path)
    return ckpt


def validate_architecture(arch: Any, path: str | Path, prefix: str = "architecture") -> dict:
    """Check an architecture dict read from a file against the bounds (module docstring).

    Returns it with plain Python types; InputError naming ``path`` and the key
    (``prefix.key``) otherwise.
    """
    if not isinstance(arch, dict):
        raise InputError(f"checkpoint key {prefix} is not a mapping", path)
    missing = [k for k in ARCH_KEYS if k not in arch]
    if missing:
        raise InputError(f"checkpoint key {prefix} lacks {', '.join(missing)}", path)
    key = lambda k: f"checkpoint key {prefix}.{k}"  # noqa: E731
    out = {
        "n_frames": int_in_range(arch["n_frames"], 2, MAX_N_FRAMES, key("n_frames"), path),
        "target": arch["target"],
        "depth_width": float_in_range(arch["depth_width"], 0.0, MAX_WIDTH, key("depth_width"), path, lo_open=True),
        "pose_width": float_in_range(arch["pose_width"], 0.0, MAX_WIDTH, key("pose_width"), path, lo_open=True),
        "direct": arch["direct"],
        "min_depth": float_in_range(arch["min_depth"], 0.0, math.inf, key("min_depth"), path, lo_open=True),
        "max_depth": float_in_range(arch["max_depth"], 0.0, math.inf, key("max_depth"), path, lo_open=True),
    }
    if out["target"] not in ("first", "centre"):
        raise InputError(f"{key('target')} must be 'first' or 'centre', got {arch['target']!r}", path)
    if not isinstance(out["direct"], bool):
        raise InputError(f"{key('direct')} must be true or false, got {arch['direct']!r}", path)
    if not out["min_depth"] < out["max_depth"]:
        raise InputError(
            f"{key('min_depth')} ({out['min_depth']}) must be below {key('max_depth')} ({out['max_depth']})", path
        )
    return out


def validate_input_size(height, width, path: str | Path, prefix: str = "input") -> tuple[int, int]:
    """Network input size read from a file, bounded to [MIN_INPUT_SIDE, MAX_INPUT_SIDE] each."""
    return (
        int_in_range(height, MIN_INPUT_SIDE, MAX_INPUT_SIDE, f"checkpoint key {prefix}.height", path),
        int_in_range(width, MIN_INPUT_SIDE, MAX_INPUT_SIDE, f"checkpoint key {prefix}.width", path),
    )


def checkpoint_architecture(ckpt: dict, path: str | Path) -> tuple[dict, tuple[int, int]]:
    """(architecture dict, (height, width)) stored in a loaded checkpoint, checked against the
    bounds (InputError naming the file and the key)."""
    if ckpt["format"] == TRAIN_FORMAT:
        cfg = ckpt.get("config")
        if not isinstance(cfg, dict) or not isinstance(cfg.get("model"), dict) or not isinstance(cfg.get("data"), dict):
            raise InputError("checkpoint key config lacks its model and data sections", path)
        arch = validate_architecture(cfg["model"], path, "config.model")
        data = cfg["data"]
        if "height" not in data or "width" not in data:
            raise InputError("checkpoint key config.data lacks height/width", path)
        return arch, validate_input_size(data["height"], data["width"], path, "config.data")
    arch = validate_architecture(ckpt.get("architecture"), path, "architecture")
    size = ckpt.get("input")
    if not isinstance(size, dict) or "height" not in size or "width" not in size:
        raise InputError("checkpoint key input lacks height/width", path)
    return arch, validate_input_size(size["height"], size["width"], path, "input")


def expected_shapes(arch: dict) -> dict[str, dict[str, tuple[int, ...]]]:
    """{"depth": {name: shape}, "pose": {...}}: the state-dict shapes of ``arch``'s networks,
    from networks built on the meta device (nothing allocated)."""
    with torch.device("meta"):
        depth, pose = build_networks(arch)
    return {
        "depth": {k: tuple(v.shape) for k, v in depth.state_dict().items()},
        "pose": {k: tuple(v.shape) for k, v in pose.state_dict().items()},
    }


def check_weights(ckpt: dict, arch: dict, path: str | Path) -> None:
    """Refuse stored weights whose names or shapes differ from what ``arch`` implies, before any
    network is built (InputError naming the file and the first offending key)."""
    shapes = expected_shapes(arch)
    for what in ("depth", "pose"):
        state = ckpt.get(what)
        if not isinstance(state, dict):
            raise InputError(f"checkpoint has no {what} weights", path)
        want = shapes[what]
        missing = [k for k in want if k not in state]
        extra = [k for k in state if k not in want]
        if missing or extra:
            parts = ([f"missing {', '.join(missing[:3])}"] if missing else []) + (
                [f"unexpected {', '.join(map(str, extra[:3]))}"] if extra else []
            )
            raise InputError(
                f"{what} weights in the checkpoint: the names do not match its architecture ({'; '.join(parts)})", path
            )
        for k, shape in want.items():
            v = state[k]
            if not torch.is_tensor(v):
                raise InputError(f"checkpoint key {what}.{k} is not a tensor", path)
            if tuple(v.shape) != shape:
                raise InputError(
                    f"checkpoint key {what}.{k} has shape {tuple(v.shape)}, which does not match "
                    f"the {shape} its architecture needs",
                    path,
                )


def load_weights(net: torch.nn.Module, state: Any, path: str | Path, what: str) -> None:
    """Load a state dict strictly; a mismatch (missing / unexpected / mis-shaped) -> InputError."""
    if not isinstance(state, dict):
        raise InputError(f"checkpoint has no {what} weights", path)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(
            f"{what} network in the checkpoint does not match the architecture: {_one_line(exc)}", path
        ) from None


def check_architecture(stored: dict, expected: dict, path: str | Path) -> None:
    """Refuse a checkpoint whose architecture differs from the config's."""
    diff = [
        f"{k}: checkpoint {stored.get(k)!r}, config {expected.get(k)!r}"
        for k in ARCH_KEYS
        if stored.get(k) != expected.get(k)
    ]
    if diff:
        raise InputError("checkpoint architecture does not match the config (" + "; ".join(diff) + ")", path)


def model_payload(arch: dict, size: tuple[int, int], depth: torch.nn.Module, pose: torch.nn.Module) -> dict:
    """A model checkpoint (inference only) for the given networks."""
    return {
        "format": MODEL_FORMAT,
        "version": __version__,
        "architecture": dict(arch),
        "input": {"height": int(size[0]), "width": int(size[1])},
        "depth": {k: v.detach().cpu().clone() for k, v in depth.state_dict().items()},
        "pose": {k: v.detach().cpu().clone() for k, v in pose.state_dict().items()},
    }


def rng_state() -> dict:
    """torch, numpy and python RNG states as tensors (weights_only-loadable)."""
    np_state = cast(tuple, np.random.get_state())  # the legacy tuple form
    py_state = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": torch.tensor([np_state[2], np_state[3]], dtype=torch.int64),
        "numpy_gauss": torch.tensor([np_state[4]], dtype=torch.float64),
        "python": torch.tensor(list(py_state[1]), dtype=torch.int64),
        "python_version": torch.tensor([py_state[0]], dtype=torch.int64),
    }


def set_rng_state(state: dict) -> None:
    """Restore the states saved by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    pos, has_gauss = (int(v) for v in state["numpy_pos"])
    np.random.set_state(
        ("MT19937", state["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss, float(state["numpy_gauss"][0]))
    )
    py = tuple(int(v) for v in state["python"])
    random.setstate((int(state["python_version"][0]), py, None))
