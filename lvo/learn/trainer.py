"""The training loop: single process or ``torch.distributed`` data-parallel.

``train(cfg, out_dir, ...)`` runs steps ``start .. max_steps-1``; each step:

1. the batch of windows for this step (a deterministic function of the seed and the step, see
   :class:`lvo.data.windows.WindowBatchSampler`; each rank takes its slice of the global batch);
2. depth of the target frame at 4 scales and the window's adjacent poses (mixed precision on
   CUDA; the geometry and the loss run in float32);
3. the loss (:func:`lvo.learn.losses.window_loss`); a NaN or infinite loss on any rank stops
   training with :class:`TrainingDiverged` naming the step, before the optimizer touches the
   weights, so the last checkpoint on disk stays the last good one;
4. backward (DDP averages the gradients across ranks), Adam step.

Around the steps: a JSONL log ``out/log.jsonl`` (one object per line: ``event`` = ``train`` with
every loss term, ``consistency``, ``validation``), a tqdm bar with the loss and steps/s,
periodic validation (depth metrics and snippet ATE where ground truth exists, plus the
validation loss), the gtsam window-consistency check every ``train.consistency_every`` steps,
and atomic checkpoints ``out/checkpoint.pt`` every ``train.checkpoint_every`` steps and at the
end, plus ``out/model.pt`` (inference only) at the end.  ``resume=True`` restores model,
optimizer, step and RNG states from ``out/checkpoint.pt`` and continues as if uninterrupted.

Nothing is lost and nothing is mixed:

* A fresh run refuses a non-empty ``out`` unless ``overwrite`` (which replaces only an earlier
  run folder, holding nothing but :data:`RUN_NAMES`); it writes into a hidden staging
  folder beside ``out`` (:class:`lvo.outdir.StagedFolder`) that is moved into place at the first
  checkpoint, so ``out`` is absent (or, with ``overwrite``, still the old run) until there is
  something to resume, and from then on always holds a checkpoint.
* Each checkpoint is written atomically and the one before it is kept as
  ``checkpoint.prev.pt``; ``resume`` falls back to it when ``checkpoint.pt`` is empty, truncated
  or otherwise unloadable (the bad file is kept as ``checkpoint.bad.pt``).
* On resume a truncated last line of ``log.jsonl`` (a write cut short by a kill) is dropped and
  the log rewritten; any other malformed line is refused naming the file and line.
* SIGINT (Ctrl-C) during the loop finishes the step in progress, writes a checkpoint and then
  raises KeyboardInterrupt (exit 130 in ``lvo-train``); a second SIGINT interrupts at once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import yaml
from tqdm import tqdm

from .. import __version__
from ..data.windows import WindowBatchSampler, WindowDataset, input_sources, odometry_sources, raw_list_sources
from ..errors import InputError
from ..eval.snippet import mean_motion
from ..fileio import atomic_write_text
from ..geometry import se3_torch
from ..nets import checkpoint as ckpt_mod
from ..nets.inference import NetworkPredictor
from ..outdir import StagedFolder, check_output_folder
from . import consistency
from .config import Config, config_to_dict
from .losses import LossOptions, window_loss
from .validate import evaluate_depth, evaluate_snippets, evenly_spaced

logger = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
PREV_CHECKPOINT_NAME = "checkpoint.prev.pt"  # the checkpoint before checkpoint.pt
BAD_CHECKPOINT_NAME = "checkpoint.bad.pt"  # an unloadable checkpoint.pt set aside on resume
CONFIG_NAME = "config.yaml"
MODEL_NAME = "model.pt"
LOG_NAME = "log.jsonl"
# everything a run folder holds: what --overwrite may replace
RUN_NAMES = (CHECKPOINT_NAME, PREV_CHECKPOINT_NAME, BAD_CHECKPOINT_NAME, MODEL_NAME, LOG_NAME, CONFIG_NAME)


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite at ``step``; the last good checkpoint is left in place."""

    def __init__(self, step: int, value: float, checkpoint: Path | None, checkpoint_step: int | None):
        self.step = step
        where = (
            f"last good checkpoint: {checkpoint} (step {checkpoint_step})"
            if checkpoint is not None
            else "no checkpoint was written"
        )
        super().__init__(f"loss is {value} at step {step}; training stopped; {where}")


class Networks(nn.Module):
    """Depth and pose networks in one module (one DDP wrapper, one state)."""

    def __init__(self, depth: nn.Module, pose: nn.Module, target: int):
        super().__init__()
        self.depth = depth
        self.pose = pose
        self.target = target

    def forward(self, images: torch.Tensor):
        disps = self.depth(images[:, self.target])
        adjacent, direct = self.pose(images)
        return disps, adjacent, direct


def loss_options_from(L, direct_weight: float) -> LossOptions:
    """The loss switches of a config's ``loss`` section (training's or adaptation's) as LossOptions."""
    return LossOptions(
        smooth_weight=L.smooth_weight,
        smooth_scale_decay=L.smooth_scale_decay,
        num_scales=L.num_scales,
        ssim=L.ssim,
        min_reprojection=L.min_reprojection,
        automask=L.automask,
        edge_aware_smoothness=L.edge_aware_smoothness,
        normalize_smoothness=L.normalize_smoothness,
        direct_weight=direct_weight,
    )


def loss_options(cfg: Config) -> LossOptions:
    return loss_options_from(cfg.loss, cfg.loss.direct_weight if cfg.model.direct else 0.0)


def amp_dtype(device: torch.device, enabled: bool) -> torch.dtype | None:
    """Mixed-precision dtype: bfloat16 on CUDA where supported, else float16; None = off (CPU)."""
    if not enabled or device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def compute_loss(
    nets: nn.Module, batch: dict, cfg: Config, opts: LossOptions, device: torch.device, amp: torch.dtype | None
) -> tuple[dict, torch.Tensor, torch.Tensor | None]:
    """Forward pass and loss of one batch: (terms dict, adjacent (B, n-1, 4, 4), direct | None).

    The networks run under autocast with dtype ``amp`` (None: full precision); their outputs are
    cast to float32 before the geometry and the loss.
    """
    images = batch["images"].to(device, non_blocking=True)
    K = batch["K"].to(device, non_blocking=True)
    with torch.autocast(device_type=device.type, dtype=amp or torch.float32, enabled=amp is not None):
        disps, adj_vec, direct_vec = nets(images)
    disps = [d.float() for d in disps]
    adjacent = se3_torch.vec_to_mat(adj_vec.float())
    direct = se3_torch.vec_to_mat(direct_vec.float()) if direct_vec is not None else None
    terms = window_loss(images, K, disps, adjacent, cfg.target_index, opts, direct)
    return terms, adjacent, direct


# ----------------------------------------------------------------------------- distributed
def dist_info() -> tuple[int, int, int]:
    """(rank, world size, local rank) from the torchrun environment (1 process when unset)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


def pick_device(cfg: Config, local_rank: int) -> torch.device:
    want = cfg.train.device
    if want == "cuda" and not torch.cuda.is_available():
        raise InputError("train.device is cuda but no CUDA device is available")
    if want == "cuda" or (want == "auto" and torch.cuda.is_available()):
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


# ----------------------------------------------------------------------------- data
class _ValidationView:
    """An opened input as validation reads it: its ground truth only where it holds one pose per
    frame (TUM/EuRoC motion capture covers a subset of the frames: no snippet ATE there)."""

    def __init__(self, seq):
        self._seq = seq
        gt = seq.ground_truth
        self.ground_truth = gt if gt is not None and "frames" not in gt.meta and len(gt) == len(seq) else None
        self.has_depth = bool(getattr(seq, "has_depth", False))
        self.name = seq.name

    def depth(self, i):
        return self._seq.depth(i) if self.has_depth else None

    def __len__(self) -> int:
        return len(self._seq)

    def __getitem__(self, i):
        return self._seq[i]


def _input_sources(cfg: Config, root: Path | None, frame_range: tuple[float, float]):
    """Frame sources of ``data.inputs`` (paths relative to ``root`` when it is given)."""
    from .config import input_spec

    out = []
    for item in cfg.data.inputs:
        spec = input_spec(item)
        path = Path(spec.path)
        if not path.is_absolute() and root is not None:
            path = root / path
        out += input_sources(
            [path],
            frame_range,
            camera=spec.camera,
            camera_name=spec.camera_name,
            topic=spec.topic,
            stride=spec.stride,
            start=spec.start,
            end=spec.end,
            max_diff=spec.max_diff,
        )
    return out


def build_datasets(cfg: Config, root: Path | None) -> tuple[WindowDataset, WindowDataset | None, list, list]:
    """(training windows, held-out windows or None, validation sequences [(sequence, lo, hi)],
    training ground-truth trajectories (N, 4, 4) for the mean-odometry baseline)."""
    d = cfg.data
    n = cfg.model.n_frames
    val_sources: list = []
    val: list = []
    trajs: list = []
    hi = 1.0 - d.holdout_fraction
    if d.kind != "inputs" and root is None:
        raise InputError("no data root: pass --data ROOT or set data.root in the config")
    if d.kind in ("kitti_odometry", "inputs"):
        if d.kind == "kitti_odometry":
            assert root is not None
            sources = odometry_sources(root, d.sequences, d.camera, (0.0, hi))
        else:
            sources = _input_sources(cfg, root, (0.0, hi))
        for s in sources:
            if len(s) < n:
                raise InputError(
                    f"window of {n} frames is longer than sequence {s.name} ({len(s)} training frames)",
                    s.sequence.dir if s.sequence is not None else s.name,
                )
        if d.holdout_fraction > 0:
            val_sources = (
                odometry_sources(root, d.sequences, d.camera, (hi, 1.0))
                if d.kind == "kitti_odometry" and root is not None
                else _input_sources(cfg, root, (hi, 1.0))
            )
            for s in sources:
                seq = s.sequence if d.kind == "kitti_odometry" else _ValidationView(s.sequence)
                assert seq is not None  # odometry and input sources carry their sequence
                N = len(seq)
                val.append((seq, int(np.floor(hi * N)), N))
        for s in sources:
            whole = s.sequence
            gt = whole.ground_truth if whole is not None else None
            if whole is not None and gt is not None and "frames" not in gt.meta and len(gt) == len(whole):
                trajs.append(gt.poses[: len(s)])
    else:
        assert root is not None

        def _resolve(p):
            p = Path(p)
            return p if p.is_absolute() else root / p

        sources = raw_list_sources(root, _resolve(d.train_list))
        if d.val_list is not None:
            val_sources = raw_list_sources(root, _resolve(d.val_list))
    for name in cfg.validation.sequences:
        if root is None:
            raise InputError(
                "validation.sequences name KITTI odometry sequences under data.root: set data.root (--data)",
                "validation.sequences",
            )
        src = odometry_sources(root, [name], d.camera)
        val_sources += src
        seq = src[0].sequence
        assert seq is not None  # odometry sources always carry their sequence
        val.append((seq, 0, len(seq)))
    first = (d.inputs[0] if isinstance(d.inputs[0], str) else d.inputs[0].path) if d.inputs else None
    where: Path | str | None = root if root is not None else first
    ds = WindowDataset(
        sources,
        n,
        d.height,
        d.width,
        augment=True,
        scale_max=d.scale_max,
        flip=d.flip,
        cache=d.cache,
        stride=d.stride,
        where=where,
    )
    val_sources = [s for s in val_sources if len(s) >= n]
    val_ds = None
    if val_sources and cfg.validation.loss_windows > 0:
        val_ds = WindowDataset(val_sources, n, d.height, d.width, augment=False, where=where)
    return ds, val_ds, val, trajs


def load_init_weights(path: str | Path, cfg: Config, nets: Networks) -> dict:
    """Load the depth and pose weights of a model or training checkpoint into ``nets`` (``--init``).

    The checkpoint's architecture must equal the config's (``model`` section); nothing else is
    taken from it (no optimizer state, no step, no RNG state: a fresh run from these weights).
    A different input size is allowed (the networks are convolutional) and logged.  Returns what
    the run records about it (``init``, ``init_format``, ``init_step``, ``init_input``)."""
    path = Path(path)
    ckpt = ckpt_mod.load(path)
    arch, size = ckpt_mod.checkpoint_architecture(ckpt, path)
    ckpt_mod.check_architecture(arch, ckpt_mod.architecture(cfg.model), path)
    ckpt_mod.check_weights(ckpt, arch, path)
    ckpt_mod.load_weights(nets.depth, ckpt["depth"], path, "depth")  # present: check_weights
    ckpt_mod.load_weights(nets.pose, ckpt["pose"], path, "pose")
    if tuple(size) != (cfg.data.height, cfg.data.width):
        logger.warning(
            "%s: trained at %dx%d input, fine-tuned here at %dx%d",
            path,
            size[0],
            size[1],
            cfg.data.height,
            cfg.data.width,
        )
    step = ckpt.get("step") if ckpt["format"] == ckpt_mod.TRAIN_FORMAT else None
    return {
        "init": str(path),
        "init_format": ckpt["format"],
        "init_step": None if step is None else int(step),
        "init_input": [int(size[0]), int(size[1])],
    }


# ----------------------------------------------------------------------------- logging
def read_log(path: Path) -> tuple[list[dict], bool]:
    """Parse a training log: (records, whether a truncated last line was dropped).

    Every non-empty line must be a JSON object with a numeric ``step`` (when present); only the
    last line may be cut short (a write interrupted by a kill), and is then dropped.  Any other
    bad line raises InputError naming the file and the line.
    """
    lines = path.read_bytes().decode("utf-8", errors="replace").split("\n")
    numbered = [(i, ln) for i, ln in enumerate(lines, 1) if ln.strip()]
    records, dropped = [], False
    for j, (i, ln) in enumerate(numbered):
        try:
            rec = json.loads(ln)
            ok = isinstance(rec, dict) and isinstance(rec.get("step", 0), (int, float))
        except json.JSONDecodeError:
            ok = False
        if ok:
            records.append(rec)
        elif j == len(numbered) - 1:
            dropped = True
        else:
            raise InputError(
                "not a JSON object with a numeric step: the log was edited or damaged (only a "
                "truncated last line is repaired); fix or remove the line",
                path,
                i,
            )
    return records, dropped


class JsonlLog:
    """Append-only JSONL log (flushed per line); on resume, entries after the checkpoint are dropped
    and a truncated last line (a write cut short) is repaired (see :func:`read_log`)."""

    def __init__(self, path: Path, enabled: bool, keep_until_step: int | None):
        self.path = path
        self.enabled = enabled
        self.fh = None
        if not enabled:
            return
        if keep_until_step is not None and path.is_file():
            records, dropped = read_log(path)
            if dropped:
                logger.warning("%s: dropped a truncated last line (a write cut short); the log is repaired", path)
            kept = [r for r in records if r.get("step", 0) <= keep_until_step]
            atomic_write_text(path, "".join(json.dumps(r, default=float) + "\n" for r in kept))
        elif path.exists():
            path.unlink()
        self.fh = open(path, "a")

    def write(self, record: dict) -> None:
        if self.fh is not None:
            self.fh.write(json.dumps(record, default=float) + "\n")
            self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None


def _scalars(terms: dict) -> dict:
    return {k: float(v.detach()) for k, v in terms.items() if k != "per_sample" and torch.is_tensor(v) and v.dim() == 0}


# ----------------------------------------------------------------------------- validation
def validation_loss(nets: Networks, cfg: Config, val_ds: WindowDataset, device: torch.device) -> dict:
    """Mean loss terms over up to ``validation.loss_windows`` evenly spaced held-out windows."""
    idx = evenly_spaced(0, len(val_ds), cfg.validation.loss_windows)
    opts = loss_options(cfg)
    sums: dict[str, float] = {}
    bs = max(1, cfg.optim.batch_size)
    with torch.no_grad():
        for j in range(0, len(idx), bs):
            batch = torch.utils.data.default_collate([val_ds[i] for i in idx[j : j + bs]])
            terms, _, _ = compute_loss(nets, batch, cfg, opts, device, None)
            for k in ("loss", "photo", "smooth"):
                sums[k] = sums.get(k, 0.0) + float(terms[k]) * len(batch["images"])
    return {f"val_{k}": v / len(idx) for k, v in sums.items()}


def run_validation(
    nets: Networks, cfg: Config, val: list, trajs: list, device: torch.device, val_ds: WindowDataset | None = None
) -> dict:
    """Validation loss, depth metrics and snippet ATE on the held-out frames (rank 0 only)."""
    was_training = nets.training
    nets.eval()
    out: dict = validation_loss(nets, cfg, val_ds, device) if val_ds is not None else {}
    pred = NetworkPredictor(
        nets.depth, nets.pose, cfg.data.height, cfg.data.width, ckpt_mod.architecture(cfg.model), device, threads=0
    )
    motion = mean_motion(trajs) if trajs else None
    depth_rows, snip_net, snip_mean = [], [], []
    per_seq_depth = max(1, cfg.validation.depth_frames // max(1, len(val)))
    per_seq_snip = max(1, cfg.validation.snippets // max(1, len(val)))
    for seq, lo, hi in val:
        dm = evaluate_depth(pred, seq, evenly_spaced(lo, hi, per_seq_depth))
        if dm is not None:
            depth_rows.append(dm)
        sm = evaluate_snippets(pred, seq, evenly_spaced(lo, max(lo, hi - 4), per_seq_snip), motion)
        if sm is not None and sm["net"]["count"]:
            snip_net.append(sm["net"])
            if "mean_odometry" in sm:
                snip_mean.append(sm["mean_odometry"])
    if depth_rows:
        w = np.array([r["count"] for r in depth_rows], float)
        for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
            out[f"depth_{k}"] = float(np.average([r[k] for r in depth_rows], weights=w))
    if snip_net:
        w = np.array([r["count"] for r in snip_net], float)
        out["snippet_ate"] = float(np.average([r["mean"] for r in snip_net], weights=w))
        if snip_mean:
            out["snippet_ate_mean_odometry"] = float(np.average([r["mean"] for r in snip_mean], weights=w))
    nets.train(was_training)
    return out


# ----------------------------------------------------------------------------- checkpoints
def _payload(cfg: Config, step: int, nets: Networks, optimizer: torch.optim.Optimizer) -> dict:
    return {
        "format": ckpt_mod.TRAIN_FORMAT,
        "version": __version__,
        "step": int(step),
        "config": config_to_dict(cfg),
        "depth": {k: v.detach().cpu() for k, v in nets.depth.state_dict().items()},
        "pose": {k: v.detach().cpu() for k, v in nets.pose.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "rng": ckpt_mod.rng_state(),
    }


def find_resume_checkpoint(out: Path) -> tuple[Path, dict, list[str]]:
    """The newest loadable checkpoint in ``out``: ``checkpoint.pt``, else ``checkpoint.prev.pt``.

    Returns (its path, the loaded checkpoint, why newer ones were skipped).  Only files that do
    not load fall back (empty, truncated, not an lvo checkpoint); none left -> InputError.
    """
    present = [p for p in (out / CHECKPOINT_NAME, out / PREV_CHECKPOINT_NAME) if p.exists()]
    if not present:
        raise InputError("--resume: no checkpoint to resume from", out / CHECKPOINT_NAME)
    skipped: list[str] = []
    for path in present:
        try:
            return path, ckpt_mod.load(path), skipped
        except InputError as exc:
            skipped.append(str(exc))
    if len(present) == 1:
        skipped.append(f"no {PREV_CHECKPOINT_NAME} to fall back to")
    raise InputError("--resume: no usable checkpoint (" + "; ".join(skipped) + ")", present[0])


def load_training_checkpoint(path: Path, cfg: Config, nets: Networks, optimizer, ckpt: dict | None = None) -> int:
    """Restore nets, optimizer and RNG states from a training checkpoint (``ckpt``: already loaded
    from ``path``); returns its step."""
    ckpt = ckpt_mod.load(path) if ckpt is None else ckpt
    if ckpt.get("format") != ckpt_mod.TRAIN_FORMAT:
        raise InputError("not a training checkpoint (cannot resume from an inference model)", path)
    arch, size = ckpt_mod.checkpoint_architecture(ckpt, path)
    ckpt_mod.check_architecture(arch, ckpt_mod.architecture(cfg.model), path)
    ckpt_mod.check_weights(ckpt, arch, path)
    ckpt_mod.load_weights(nets.depth, ckpt.get("depth"), path, "depth")
    ckpt_mod.load_weights(nets.pose, ckpt.get("pose"), path, "pose")
    try:
        step = int(ckpt["step"])
        optimizer.load_state_dict(ckpt["optimizer"])
        ckpt_mod.set_rng_state(ckpt["rng"])
    except (KeyError, ValueError, TypeError, RuntimeError, IndexError, AttributeError) as exc:
        raise InputError(
            f"checkpoint optimizer/RNG state does not fit ({exc.__class__.__name__}: {exc})", path
        ) from None
    if step < 0:
        raise InputError(f"checkpoint key step must be >= 0, got {step}", path)
    for group in optimizer.param_groups:
        for param in group["params"]:
            for key, value in optimizer.state.get(param, {}).items():
                if key in ("exp_avg", "exp_avg_sq") and tuple(value.shape) != tuple(param.shape):
                    raise InputError(
                        f"checkpoint key optimizer.state: {key} has shape {tuple(value.shape)}, "
                        f"its parameter {tuple(param.shape)}",
                        path,
                    )
    return step


def save_training_checkpoint(folder: Path, payload: dict) -> Path:
    """Write ``folder/checkpoint.pt`` atomically, keeping the one it replaces as
    ``checkpoint.prev.pt`` (a hard link renamed into place, so both names always hold a whole
    checkpoint); returns the path."""
    path, prev = folder / CHECKPOINT_NAME, folder / PREV_CHECKPOINT_NAME
    if path.is_file():
        tmp = folder / f".{PREV_CHECKPOINT_NAME}.{os.getpid()}.tmp"
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        try:
            os.link(path, tmp)
        except OSError:
            shutil.copyfile(path, tmp)
        os.replace(tmp, prev)
    ckpt_mod.save(path, payload)
    return path


def _remove_temporaries(folder: Path) -> None:
    """Remove temporary files of atomic writes in ``folder`` cut short by a kill (``.NAME.*.tmp``)."""
    for entry in folder.glob(".*.tmp"):
        with contextlib.suppress(OSError):
            entry.unlink()


class _StopRequest:
    """SIGINT during the training loop: the first asks the loop to stop after the step in progress
    (a checkpoint is written, then KeyboardInterrupt); a second interrupts at once.  Installed only
    in the main thread, and not where SIGINT is ignored (a background job)."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            current = signal.getsignal(signal.SIGINT)
            if current is not signal.SIG_IGN:
                self._previous = current if current is not None else signal.SIG_DFL
                signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def _lr_at(cfg: Config, step: int) -> float:
    k = sum(1 for s in cfg.optim.lr_decay_steps if step >= s)
    return cfg.optim.lr * cfg.optim.lr_decay_factor**k


# ----------------------------------------------------------------------------- the loop
def train(
    cfg: Config,
    out_dir: str | Path,
    data_root: str | Path | None = None,
    max_steps: int | None = None,
    resume: bool = False,
    progress: bool = True,
    return_networks: bool = False,
    overwrite: bool = False,
    init: str | Path | None = None,
):
    """Train ``cfg``; returns a summary dict (``step``, last ``loss``, ``checkpoint``, ``validation``,
    ``model``, and ``init`` when fine-tuning), or ``(summary, networks)`` with ``return_networks``
    (this process's :class:`Networks`).

    ``data_root`` overrides ``cfg.data.root``; ``max_steps`` (>= 1) overrides ``cfg.optim.max_steps``;
    ``init`` overrides ``cfg.train.init``: a fresh run starts from that checkpoint's weights
    (:func:`load_init_weights`; a fresh optimizer, step 0).  With ``resume`` the run's own
    checkpoint is what counts: ``init`` is refused, ``train.init`` of the config ignored.
    A fresh run refuses a non-empty ``out_dir`` unless ``overwrite`` (the old folder is replaced
    at the first checkpoint of the new run); ``resume`` continues the run in ``out_dir`` from its
    newest loadable checkpoint.  Bad input (no usable sequences, a window longer than every
    sequence, an unusable checkpoint or output folder) raises InputError before any output is
    written; a NaN/inf loss raises :class:`TrainingDiverged`; SIGINT writes a checkpoint and
    raises KeyboardInterrupt.
    """
    rank, world, local_rank = dist_info()
    if max_steps is not None:
        if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
            raise InputError(
                f"--max-steps must be >= 1 (0 steps would write an untrained model), got {max_steps}", "--max-steps"
            )
        cfg = replace(cfg, optim=replace(cfg.optim, max_steps=int(max_steps)))
    if cfg.optim.max_steps < 1:
        raise InputError(
            f"optim.max_steps must be >= 1 (0 steps would write an untrained model), got {cfg.optim.max_steps}",
            "optim.max_steps",
        )
    if cfg.data.inputs and cfg.data.kind == "kitti_odometry":  # a list of inputs makes the kind (as in a file)
        cfg = replace(cfg, data=replace(cfg.data, kind="inputs"))
    root = data_root if data_root is not None else cfg.data.root
    if root is None and cfg.data.kind != "inputs":
        raise InputError("no data root: pass --data ROOT or set data.root in the config")
    root = Path(root) if root is not None else None
    cfg = replace(cfg, data=replace(cfg.data, root=None if root is None else str(root)))
    if init is not None:
        if resume:
            raise InputError(
                "--init starts a fresh run from a model's weights and --resume continues this run "
                "from its own checkpoint: give one",
                str(init),
            )
        cfg = replace(cfg, train=replace(cfg.train, init=str(init)))
    if cfg.optim.batch_size % world:
        raise InputError(f"optim.batch_size {cfg.optim.batch_size} is not divisible by {world} processes")
    out = Path(out_dir)
    ckpt_path = out / CHECKPOINT_NAME
    resume_from, resume_ckpt = None, None
    if resume:
        if overwrite:
            raise InputError("--resume continues the run in this folder and --overwrite replaces it: give one", out)
        if out.exists() and not out.is_dir():
            raise InputError("output exists and is not a folder", out)
        resume_from, resume_ckpt, skipped = find_resume_checkpoint(out)
        for why in skipped:
            logger.warning("%s; resuming from %s", why, resume_from)
    else:
        if ckpt_path.is_file() and not overwrite:
            raise InputError(
                "output folder already holds a checkpoint; pass --resume to continue it, --overwrite "
                "to replace it, or choose another --out",
                ckpt_path,
            )
        check_output_folder(out, overwrite, own_names=RUN_NAMES)

    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    device = pick_device(cfg, local_rank)
    distributed = world > 1
    own_group = distributed and not dist.is_initialized()
    if own_group:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    amp = amp_dtype(device, cfg.train.amp)
    scaler = torch.amp.GradScaler("cuda") if amp == torch.float16 else None

    dataset, val_ds, val, trajs = build_datasets(cfg, root)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    depth, pose = ckpt_mod.build_networks(ckpt_mod.architecture(cfg.model))
    nets = Networks(depth, pose, cfg.target_index)
    init_info = None
    if cfg.train.init is not None and not resume:
        init_info = load_init_weights(cfg.train.init, cfg, nets)
    elif cfg.train.init is not None:
        logger.info("resuming: train.init (%s) is not used, the run's checkpoint holds its weights", cfg.train.init)
    nets = nets.to(device)
    optimizer = torch.optim.Adam(nets.parameters(), lr=cfg.optim.lr, betas=(cfg.optim.beta1, cfg.optim.beta2))
    total = cfg.optim.max_steps
    start = 0
    if resume:
        assert resume_from is not None  # resume: find_resume_checkpoint found one or raised
        start = load_training_checkpoint(resume_from, cfg, nets, optimizer, resume_ckpt)
        if start > total:
            raise InputError(
                f"checkpoint is at step {start}, beyond the {total} steps asked for (--max-steps / optim.max_steps)",
                resume_from,
            )
    opts = loss_options(cfg)
    unused = cfg.model.direct and opts.direct_weight == 0.0
    model = nn.parallel.DistributedDataParallel(nets, find_unused_parameters=unused) if distributed else nets
    is_main = rank == 0
    stage = None  # a fresh run: the staging folder, moved into place at the first checkpoint
    run_dir = out
    if is_main:
        if resume:
            _remove_temporaries(out)
            if resume_from is not None and resume_from.name != CHECKPOINT_NAME and ckpt_path.exists():
                os.replace(ckpt_path, out / BAD_CHECKPOINT_NAME)  # keep the bad file; never rotate it into prev
                logger.warning("kept the unloadable %s as %s", ckpt_path, out / BAD_CHECKPOINT_NAME)
        else:
            stage = StagedFolder(out, overwrite, own_names=RUN_NAMES)
            run_dir = stage.path
        atomic_write_text(run_dir / CONFIG_NAME, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    log = JsonlLog(run_dir / LOG_NAME, is_main, start if resume else None)

    sampler = WindowBatchSampler(len(dataset), cfg.optim.batch_size, cfg.seed, start, rank, world)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=cfg.data.workers,
        pin_memory=device.type == "cuda",
        persistent_workers=False,
        prefetch_factor=4 if cfg.data.workers > 0 else None,
        worker_init_fn=_worker_init,
    )
    summary: dict = {
        "step": start,
        "loss": None,
        "checkpoint": str(resume_from) if resume else None,
        "validation": None,
    }
    if init_info is not None:
        summary.update(init_info)
    last_ckpt_step = start if resume else None
    bar = tqdm(
        total=total,
        initial=start,
        disable=not (progress and is_main),
        desc=cfg.name,
        dynamic_ncols=True,
        mininterval=1.0,
    )
    t_last, n_last = time.perf_counter(), start
    rate = 0.0

    def checkpoint(done: int) -> None:
        """Write the checkpoint of ``done`` steps (rank 0) and publish a fresh run's folder."""
        nonlocal run_dir, last_ckpt_step
        if is_main:
            save_training_checkpoint(run_dir, _payload(cfg, done, nets, optimizer))
            if stage is not None and not stage.published:
                run_dir = stage.publish()
        if distributed:
            dist.barrier()
        last_ckpt_step = done
        summary["checkpoint"] = str(out / CHECKPOINT_NAME)

    def interrupted(done: int):
        if last_ckpt_step != done and done > 0:
            checkpoint(done)
        if is_main:
            bar.write(
                f"interrupted after step {done}; "
                + (
                    f"checkpoint {out / CHECKPOINT_NAME} (step {last_ckpt_step}): continue with --resume"
                    if last_ckpt_step is not None
                    else "no step completed, nothing written"
                ),
                file=sys.stderr,
            )
        return KeyboardInterrupt()

    nets.train()
    try:
        with _StopRequest() as stop:
            it = iter(loader) if start < total else None
            for step in range(start, total):
                try:
                    assert it is not None  # the loop runs only when start < total
                    batch = next(it)
                except Exception:
                    if stop.requested:  # loader workers stopped by the same Ctrl-C
                        raise interrupted(step) from None
                    raise
                for g in optimizer.param_groups:
                    g["lr"] = _lr_at(cfg, step)
                terms, adjacent, direct = compute_loss(model, batch, cfg, opts, device, amp)
                loss = terms["loss"]
                bad = torch.tensor([0.0 if torch.isfinite(loss.detach()) else 1.0], device=device)
                if distributed:
                    dist.all_reduce(bad, op=dist.ReduceOp.MAX)
                if bad.item() > 0:
                    raise TrainingDiverged(
                        step + 1,
                        float(loss.detach()),
                        out / CHECKPOINT_NAME if last_ckpt_step is not None else None,
                        last_ckpt_step,
                    )
                optimizer.zero_grad(set_to_none=True)
                if scaler is not None:  # float16 autocast: scaled gradients
                    scaler.scale(loss).backward()
                    scaler.unscale_(optimizer)
                else:
                    loss.backward()
                if cfg.optim.grad_clip:
                    torch.nn.utils.clip_grad_norm_(nets.parameters(), cfg.optim.grad_clip)
                if scaler is not None:
                    scaler.step(optimizer)
                    scaler.update()
                else:
                    optimizer.step()
                done = step + 1
                summary["step"], summary["loss"] = done, float(loss.detach())
                now = time.perf_counter()
                if now - t_last > 2.0:
                    rate = (done - n_last) / (now - t_last)
                    t_last, n_last = now, done
                bar.update(1)
                bar.set_postfix(loss=f"{summary['loss']:.4f}", steps_s=f"{rate:.2f}", refresh=False)
                if cfg.train.log_every and (done % cfg.train.log_every == 0 or done == total):
                    log.write(
                        {
                            "event": "train",
                            "step": done,
                            "lr": optimizer.param_groups[0]["lr"],
                            "steps_per_s": rate,
                            **_scalars(terms),
                        }
                    )
                if is_main and cfg.train.consistency_every and done % cfg.train.consistency_every == 0:
                    check = consistency.window_check(adjacent, cfg.target_index, direct)
                    log.write({"event": "consistency", "step": done, **check})
                if cfg.validation.every and done % cfg.validation.every == 0 and (val or val_ds is not None):
                    if is_main:
                        summary["validation"] = run_validation(nets, cfg, val, trajs, device, val_ds)
                        log.write({"event": "validation", "step": done, **summary["validation"]})
                        bar.write(
                            f"step {done}: " + ", ".join(f"{k} {v:.4f}" for k, v in summary["validation"].items())
                        )
                    if distributed:
                        dist.barrier()
                if (cfg.train.checkpoint_every and done % cfg.train.checkpoint_every == 0) or done == total:
                    checkpoint(done)
                stopping = stop.requested
                if distributed:  # every rank stops after the same step
                    flag = torch.tensor([1.0 if stopping else 0.0], device=device)
                    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                    stopping = flag.item() > 0
                if stopping and done < total:
                    raise interrupted(done)
        if is_main and summary["step"] >= total:
            ckpt_mod.save(
                run_dir / MODEL_NAME,
                ckpt_mod.model_payload(
                    ckpt_mod.architecture(cfg.model), (cfg.data.height, cfg.data.width), nets.depth, nets.pose
                ),
            )
            summary["model"] = str(out / MODEL_NAME)
    finally:
        bar.close()
        log.close()
        del loader
        if stage is not None:
            stage.discard()  # nothing happens once published
        if own_group:
            dist.destroy_process_group()
    return (summary, nets) if return_networks else summary


def _worker_init(worker_id: int) -> None:
    torch.set_num_threads(1)
