"""The adaptation step shared by the offline pre-pass and online adaptation.

:class:`Adaptation` holds trainable copies of a predictor's depth and pose networks, their Adam
optimizer and the guard rails:

* before a step's gradients touch the weights, its loss is checked: NaN or infinite, or a
  photometric term above ``explode_factor`` times the reference (offline: the photometric loss
  before adapting; online: the median of the recent steps'), and the
  adaptation stops, going back to the last weights whose loss was sane (the weights before the
  first step: the original model);
* weights whose loss was sane are kept (a copy on the CPU) before every optimizer step, so a
  stop never leaves half-broken networks behind.

The loss is :func:`lvo.learn.losses.window_loss` (photometric reconstruction with window
composition plus smoothness), as the networks were trained with.
"""

from __future__ import annotations

import copy
import logging
import math

import numpy as np
import torch

from ..geometry import se3_torch
from ..learn.losses import LossOptions, window_loss
from ..learn.trainer import loss_options_from
from .bank import WindowBank
from .config import AdaptConfig

logger = logging.getLogger(__name__)


def loss_options(cfg: AdaptConfig) -> LossOptions:
    """The adaptation's loss switches (no direct pose head term: the run's networks have none to adapt)."""
    return loss_options_from(cfg.loss, 0.0)


def _state(module: torch.nn.Module) -> dict:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def _copy_state(module: torch.nn.Module, into: dict) -> None:
    """``module``'s weights and buffers copied into the tensors of ``into`` (same keys and shapes): the
    kept copy is overwritten in place rather than allocated again at every step."""
    with torch.no_grad():
        for k, v in module.state_dict().items():
            into[k].copy_(v)


class Adaptation:
    """Trainable copies of ``predictor``'s networks (the predictor itself is not touched)."""

    def __init__(self, predictor, cfg: AdaptConfig):
        self.cfg = cfg
        self.device = predictor.device
        self.target = predictor.target
        self.depth = copy.deepcopy(predictor.depth_net).to(self.device).train()
        self.pose = copy.deepcopy(predictor.pose_net).to(self.device).train()
        params = list(self.depth.parameters()) + list(self.pose.parameters())
        self.params = params
        # foreach: the same arithmetic per element as the loop over tensors (bitwise the same weights), fewer calls
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), foreach=True)
        self.opts = loss_options(cfg)
        self.steps = 0
        self.good = (_state(self.depth), _state(self.pose))  # the last weights with a sane loss
        self.good_step = 0
        self.stopped: dict | None = None
        self.reference: float | None = None
        self.losses: list[float] = []
        self.last_photo: float | None = None

    # ------------------------------------------------------------------ the loss
    def loss(self, batch: dict) -> dict:
        images = batch["images"].to(self.device)
        K = batch["K"].to(self.device)
        disps = self.depth(images[:, self.target])
        adjacent, _ = self.pose(images)
        return window_loss(
            images, K, [d.float() for d in disps], se3_torch.vec_to_mat(adjacent.float()), self.target, self.opts
        )

    def photometric(self, bank: WindowBank, keys) -> float | None:
        """Mean photometric term over ``keys`` (unaugmented), no gradients; None without keys."""
        if not keys:
            return None
        was = self.depth.training
        self.depth.eval()
        self.pose.eval()
        total, count = 0.0, 0
        bs = max(1, self.cfg.batch_size)
        with torch.no_grad():
            for j in range(0, len(keys), bs):
                chunk = keys[j : j + bs]
                terms = self.loss(bank.batch(chunk, False, 1.0, False))
                total += float(terms["photo"]) * len(chunk)
                count += len(chunk)
        self.depth.train(was)
        self.pose.train(was)
        return total / count

    # ------------------------------------------------------------------ one step
    def step(self, batch: dict, lr_factor: float = 1.0) -> float | None:
        """One optimizer step on ``batch`` at ``lr_factor`` times the configured rate; its loss, or
        None when the guard rails stopped it."""
        if self.stopped is not None:
            return None
        for group in self.optimizer.param_groups:
            group["lr"] = self.cfg.lr * lr_factor
        terms = self.loss(batch)
        loss = terms["loss"]
        value = float(loss.detach())
        photo = float(terms["photo"].detach())
        why = None
        if not math.isfinite(value):
            why = "nan" if math.isnan(value) else "inf"
        elif self.reference is not None and photo > self.cfg.explode_factor * self.reference:
            why = "exploding"
            value = photo
        if why is not None:
            self._stop(why, value)
            return None
        self.last_photo = photo
        # the weights that gave this sane loss are the last good ones
        _copy_state(self.depth, self.good[0])
        _copy_state(self.pose, self.good[1])
        self.good_step = self.steps
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        self.optimizer.step()
        self.steps += 1
        self.losses.append(value)
        return value

    def _stop(self, why: str, value: float) -> None:
        self.restore_good()
        kept = "the original weights" if self.good_step == 0 else f"the weights after step {self.good_step}"
        ref = (
            f" (photometric loss over {self.cfg.explode_factor:g} x the reference {self.reference:.4g})"
            if why == "exploding"
            else ""
        )
        self.stopped = {
            "reason": why,
            "step": self.steps + 1,
            "loss": value,
            "kept_step": self.good_step,
            "message": f"loss {value:.4g} at step {self.steps + 1}{ref}: adaptation stopped, kept {kept}",
        }
        logger.warning("adaptation: %s", self.stopped["message"])

    def restore_good(self) -> None:
        self.depth.load_state_dict(self.good[0])
        self.pose.load_state_dict(self.good[1])

    def weights_finite(self) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in self.params)

    def check_final(self, photo_after: float | None) -> float | None:
        """After the last step: weights or loss not finite -> back to the last good weights (said in
        :attr:`stopped`); returns the photometric loss to report (None to recompute)."""
        if self.stopped is None and (
            not self.weights_finite() or (photo_after is not None and not np.isfinite(photo_after))
        ):
            self._stop("nan", float("nan") if photo_after is None else photo_after)
            return None
        return photo_after

    def networks(self) -> tuple[torch.nn.Module, torch.nn.Module]:
        """Inference copies (eval mode) of the current weights."""
        d, p = copy.deepcopy(self.depth).eval(), copy.deepcopy(self.pose).eval()
        for m in (d, p):
            for q in m.parameters():
                q.requires_grad_(False)
        return d, p
