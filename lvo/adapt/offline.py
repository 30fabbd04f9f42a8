"""Offline adaptation: fine-tune the depth and pose networks on the sequence about to be run.

:func:`adapt` reads a bounded sample of the sequence's windows (:mod:`lvo.adapt.bank`), takes
optimizer steps on the self-supervised loss (:mod:`lvo.adapt.loop`) until the step count or the
time budget is reached, and returns an :class:`AdaptResult`: the adapted
:class:`~lvo.nets.inference.NetworkPredictor`, the model payload (an ``lvo-model-1`` checkpoint
with an ``adaptation`` record) and the record itself.  :func:`save_adapted` writes the payload
atomically; the file loads with ``--checkpoint`` like any model.

Deterministic for a seed: the windows kept, the batches and their augmentation are functions of
the seed and the step (no global RNG is touched), and the networks have no random layers.  A
time budget makes the step count depend on the machine; the record says how many were taken.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from .. import __version__
from ..errors import InputError
from ..nets import checkpoint as ckpt_mod
from ..nets.inference import NetworkPredictor
from .bank import WindowBank
from .config import AdaptConfig, adapt_config
from .loop import Adaptation

logger = logging.getLogger(__name__)

#: key of the adaptation record in an adapted model checkpoint
RECORD_KEY = "adaptation"


@dataclass
class AdaptResult:
    """What :func:`adapt` returns.  ``record``: plain data (JSON-ready), see :func:`adapt`."""

    predictor: NetworkPredictor
    payload: dict
    record: dict


def as_predictor(checkpoint_or_predictor, device: str = "cpu") -> NetworkPredictor:
    """A predictor from a checkpoint path (None: the demo model) or a predictor as it is."""
    if isinstance(checkpoint_or_predictor, NetworkPredictor):
        return checkpoint_or_predictor
    return NetworkPredictor.from_checkpoint(checkpoint_or_predictor, device=device, threads=0)


def sequence_description(seq) -> dict:
    """What a sequence is, for the record: name, path, layout, frames."""
    return {
        "name": str(getattr(seq, "name", "")),
        "path": str(getattr(seq, "dir", "")),
        "layout": str(getattr(seq, "layout", "") or type(seq).__name__),
        "frames": int(len(seq)),
    }


def _source_of(checkpoint_or_predictor) -> str:
    if isinstance(checkpoint_or_predictor, NetworkPredictor):
        return "predictor"
    if checkpoint_or_predictor is None:
        return "demo model"
    return str(checkpoint_or_predictor)


def adapt(
    seq,
    checkpoint_or_predictor=None,
    steps: int | None = None,
    seconds: float | None = None,
    seed: int = 0,
    progress: bool = True,
    config: AdaptConfig | dict | None = None,
    bank: WindowBank | None = None,
) -> AdaptResult:
    """Fine-tune the networks self-supervised on ``seq`` (any :class:`lvo.data.source.SequenceSource`).

    Args:
        seq: the sequence (``len``, ``seq[i] -> Frame``; ``name``/``dir`` for messages).
        checkpoint_or_predictor: a model or training checkpoint path (None: the demo model), or a
            :class:`NetworkPredictor` (left untouched: the result holds new networks).
        steps, seconds: stop after this many optimizer steps, or once this many seconds of steps
            have run, whichever comes first (neither: :data:`~lvo.adapt.config.DEFAULT_STEPS`).
        seed: windows, batches and augmentation are drawn from it.
        progress: a tqdm bar (loss, steps/s).
        config: other settings (:class:`~lvo.adapt.config.AdaptConfig` or a dict of its keys).
        bank: windows already read (:meth:`WindowBank.from_sequence`), to adapt twice on one read.

    Returns an :class:`AdaptResult` whose ``record`` holds ``steps``, ``seconds`` (the optimizer
    steps), ``read_seconds`` (reading the frames), ``photometric_before``/``photometric_after``
    (the mean photometric loss over evenly spaced unaugmented windows), ``loss_first``/``loss_last``
    (the training batches' losses), ``windows``/``windows_total``, ``sequence`` (what it was adapted
    on), ``source`` (the model it started from), ``seed``, ``settings`` and ``stopped`` (None, or the
    reason the guard rails stopped it and which weights were kept).

    A sequence shorter than one window raises InputError (exit 2 in a CLI).
    """
    over: dict = {}
    if steps is not None:
        over["steps"] = steps
    if seconds is not None:
        over["seconds"] = seconds
    cfg = adapt_config(config, "adaptation settings", **over)
    n_steps, budget = cfg.budget()
    pred = as_predictor(checkpoint_or_predictor)
    if cfg.height is not None and cfg.width is not None and (cfg.height, cfg.width) != (pred.height, pred.width):
        # the same networks fed at another size (they are convolutional); the adapted model keeps it
        pred = NetworkPredictor(
            pred.depth_net, pred.pose_net, cfg.height, cfg.width, pred.architecture, pred.device, threads=0
        )
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_read = time.perf_counter()
    if bank is None:
        bank = WindowBank.from_sequence(seq, pred, cfg.max_windows, seed, progress)
    read_s = time.perf_counter() - t_read
    ad = Adaptation(pred, cfg)
    eval_keys = bank.evaluation_keys(cfg.eval_windows)
    before = ad.photometric(bank, eval_keys)
    ad.reference = before
    sampler = bank.sampler(cfg.batch_size, seed)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=n_steps, desc=f"adapt {getattr(seq, 'name', '')}", unit="step", dynamic_ncols=True, mininterval=1.0
        )
    t0 = time.perf_counter()
    step = 0
    while n_steps is None or step < n_steps:
        if budget is not None and time.perf_counter() - t0 >= budget:
            break
        batch = bank.batch(sampler.batch(step), True, cfg.scale_max, cfg.flip)
        value = ad.step(batch, _lr_factor(cfg, step, n_steps, time.perf_counter() - t0, budget))
        if value is None:
            break
        step += 1
        if bar is not None:
            bar.update(1)
            if step % 10 == 0:
                el = time.perf_counter() - t0
                bar.set_postfix(loss=f"{value:.4f}", steps_s=f"{step / el:.1f}" if el > 0 else "-", refresh=False)
    seconds_used = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    after = ad.check_final(ad.photometric(bank, eval_keys))
    if after is None:
        after = ad.photometric(bank, eval_keys)
    depth, pose = ad.networks()
    adapted = NetworkPredictor(depth, pose, pred.height, pred.width, pred.architecture, pred.device, threads=0)
    record: dict = {
        "version": __version__,
        "sequence": sequence_description(seq),
        "source": _source_of(checkpoint_or_predictor),
        "steps": ad.steps,
        "seconds": seconds_used,
        "read_seconds": read_s,
        "photometric_before": before,
        "photometric_after": after,
        "loss_first": ad.losses[0] if ad.losses else None,
        "loss_last": ad.losses[-1] if ad.losses else None,
        "windows": len(bank),
        "windows_total": max(0, len(seq) - pred.n_frames + 1),
        "seed": int(seed),
        "settings": asdict(cfg),
        "stopped": ad.stopped,
    }
    payload = ckpt_mod.model_payload(pred.architecture, (pred.height, pred.width), depth, pose)
    payload[RECORD_KEY] = record
    logger.info(
        "adapted on %s: %d steps in %.1f s, photometric loss %.4f -> %.4f%s",
        record["sequence"]["name"],
        ad.steps,
        seconds_used,
        before,
        after,
        "" if ad.stopped is None else f" ({ad.stopped['message']})",
    )
    return AdaptResult(adapted, payload, record)


def _lr_factor(cfg: AdaptConfig, step: int, n_steps: int | None, elapsed: float, budget: float | None) -> float:
    """Linear decay: 1 at the start, falling to 0 at the end of the step or time budget (whichever
    is nearer its end)."""
    if cfg.lr_decay == "none":
        return 1.0
    done = max(step / n_steps if n_steps else 0.0, elapsed / budget if budget else 0.0)
    return max(0.0, 1.0 - done)


def save_adapted(path: str | Path, result: AdaptResult) -> Path:
    """Write the adapted model to ``path`` atomically (temporary file, then rename); it loads with
    ``--checkpoint`` / :meth:`NetworkPredictor.from_checkpoint`, and :func:`adaptation_record`
    reads back what it was adapted on."""
    path = Path(path)
    if path.is_dir():
        raise InputError("the adapted model's path is a folder", path)
    if not path.parent.is_dir():
        raise InputError("the folder for the adapted model does not exist", path.parent)
    ckpt_mod.save(path, result.payload)
    return path


def adaptation_record(path: str | Path) -> dict | None:
    """The adaptation record of a model checkpoint (None for a model that was not adapted)."""
    ckpt = ckpt_mod.load(path)
    rec = ckpt.get(RECORD_KEY)
    return rec if isinstance(rec, dict) else None
