"""Checkpoints: build the networks from an architecture dict, save atomically, load safely.

Two formats, both plain dicts of tensors, strings, numbers, lists and dicts, loaded with
``torch.load(weights_only=True)`` (no pickled code runs):

* training checkpoint (``format: "lvo-train-1"``): ``version`` (lvo), ``step`` (optimizer steps
  done), ``config`` (the full training config as a dict), ``depth`` / ``pose`` (state dicts),
  ``optimizer`` (state dict), ``rng`` (torch / numpy / python RNG states as tensors);
* model checkpoint (``format: "lvo-model-1"``), what inference needs: ``version``,
  ``architecture`` (see :func:`architecture`), ``input`` (``{"height", "width"}``), ``depth``,
  ``pose``.

A file that does not load, is not one of these, or whose weights do not fit the architecture
raises :class:`lvo.errors.InputError` naming the file.
"""
from __future__ import annotations

import io
import random
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..errors import InputError
from ..fileio import atomic_write_bytes
from .depth import DispNet
from .pose import PoseNet

TRAIN_FORMAT = "lvo-train-1"
MODEL_FORMAT = "lvo-model-1"
ARCH_KEYS = ("n_frames", "target", "depth_width", "pose_width", "direct", "min_depth", "max_depth")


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


def load(path: str | Path, map_location="cpu") -> dict:
    """Load a checkpoint with ``weights_only=True``; anything wrong -> InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many kinds (UnpicklingError, RuntimeError, EOFError, ...)
        raise InputError(f"not a loadable checkpoint ({exc.__class__.__name__}: {str(exc).splitlines()[0][:200]})",
                         path) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") not in (TRAIN_FORMAT, MODEL_FORMAT):
        raise InputError(f"not an lvo checkpoint (expected format {TRAIN_FORMAT} or {MODEL_FORMAT})", path)
    return ckpt


def checkpoint_architecture(ckpt: dict, path: str | Path) -> tuple[dict, tuple[int, int]]:
    """(architecture dict, (height, width)) stored in a loaded checkpoint."""
    try:
        if ckpt["format"] == TRAIN_FORMAT:
            cfg = ckpt["config"]
            return architecture(cfg["model"]), (int(cfg["data"]["height"]), int(cfg["data"]["width"]))
        return architecture(ckpt["architecture"]), (int(ckpt["input"]["height"]), int(ckpt["input"]["width"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"checkpoint lacks its architecture ({exc!r})", path) from None


def load_weights(net: torch.nn.Module, state: dict, path: str | Path, what: str) -> None:
    """Load a state dict strictly; a mismatch (missing / unexpected / mis-shaped) -> InputError."""
    if not isinstance(state, dict):
        raise InputError(f"checkpoint has no {what} weights", path)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()
        detail = " ".join(s.strip() for s in first[:3])[:300]
        raise InputError(f"{what} network in the checkpoint does not match the architecture: {detail}", path) from None


def check_architecture(stored: dict, expected: dict, path: str | Path) -> None:
    """Refuse a checkpoint whose architecture differs from the config's."""
    diff = [f"{k}: checkpoint {stored.get(k)!r}, config {expected.get(k)!r}" for k in ARCH_KEYS
            if stored.get(k) != expected.get(k)]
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
    np_state = np.random.get_state()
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
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss,
                         float(state["numpy_gauss"][0])))
    py = tuple(int(v) for v in state["python"])
    random.setstate((int(state["python_version"][0]), py, None))
