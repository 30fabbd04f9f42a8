"""Online adaptation: keep adapting the networks on a rolling buffer of the run's recent windows.

The run feeds every frame to :meth:`OnlineAdapter.observe`; the adapter keeps the last
``buffer_windows`` windows of n consecutive frames (uint8, at the networks' input resolution:
memory bounded whatever the drive's length).  Optimizer steps are taken either

* between frames, when the caller asks: :meth:`OnlineAdapter.step_budget` (``steps=`` and/or
  ``seconds=``), deterministic for a seed and a sequence of calls; or
* in a background thread (:meth:`start` / :meth:`stop`), as fast as the machine allows beside
  the run (not deterministic: how many steps land between two frames depends on timing).

After every ``swap_every`` steps the adapted weights replace the ones the run's predictor uses:
``predictor.depth_net`` and ``predictor.pose_net`` are each rebound to a fresh inference copy (one
attribute assignment, so a prediction running in another thread uses either the old or the new
network, never a half-copied one).

Guard rails as offline (:mod:`lvo.adapt.loop`): a NaN, infinite or exploding loss stops the
adaptation and puts the last good weights back into the predictor; "exploding" is measured
against the median photometric loss of the recent steps (the scene changes along a drive, so the
reference moves with it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from .. import __version__
from ..nets import checkpoint as ckpt_mod
from ..nets.inference import NetworkPredictor
from .bank import WindowBank, to_uint8
from .config import AdaptConfig, adapt_config
from .loop import Adaptation
from .offline import RECORD_KEY, AdaptResult

logger = logging.getLogger(__name__)

#: recent photometric losses the exploding-loss reference is the median of
REFERENCE_STEPS = 50

#: the online learning rate unless the settings give one: constant, as nothing marks an end.  Measured
#: on synthetic 09 (400 frames, one step between frames, tools/bench_adapt.py): the raw chain as the
#: run predicted it had ATE 4.09 m at 2e-4, 5.22 at 5e-4 and 9.19 at 2e-3 (8.05 unadapted): a high
#: constant rate keeps chasing the last windows.
ONLINE_LR = 2e-4


class OnlineAdapter:
    """Adapts ``predictor`` (the run's own, whose networks it swaps) on the frames it is shown.

    Args:
        predictor: the run's :class:`~lvo.nets.inference.NetworkPredictor`.
        config: :class:`~lvo.adapt.config.AdaptConfig` or a dict (``lr``, ``batch_size``, loss,
            augmentation, ``explode_factor``, ``grad_clip``; ``lr_decay`` is ignored: the rate is
            constant online; a dict without ``lr``, or None, takes :data:`ONLINE_LR`).
        buffer_windows: how many of the most recent windows batches are drawn from.
        min_windows: no step before the buffer holds this many windows.
        swap_every: steps between two swaps of the predictor's weights.
        seed: batches and augmentation are drawn from ``(seed, step)``.
    """

    def __init__(
        self,
        predictor: NetworkPredictor,
        config: AdaptConfig | dict | None = None,
        *,
        buffer_windows: int = 64,
        min_windows: int = 1,
        swap_every: int = 1,
        seed: int = 0,
    ):
        if config is None or (isinstance(config, dict) and "lr" not in config):
            config = {**(config or {}), "lr": ONLINE_LR}
        self.cfg = adapt_config(config, "online adaptation settings")
        if buffer_windows < 1 or min_windows < 1 or swap_every < 1:
            raise ValueError("buffer_windows, min_windows and swap_every must be >= 1")
        self.predictor = predictor
        self.buffer_windows = int(buffer_windows)
        self.min_windows = int(min_windows)
        self.swap_every = int(swap_every)
        self.seed = int(seed)
        self.adaptation = Adaptation(predictor, self.cfg)
        self.bank: WindowBank | None = None
        self.frames_seen = 0
        self.swaps = 0
        self.seconds = 0.0
        self.first_frame: int | None = None
        self._recent: deque = deque(maxlen=REFERENCE_STEPS)
        self._lock = threading.Lock()  # the buffer: observe() against batch drawing
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._since_swap = 0
        self.sequence: dict = {}

    # ------------------------------------------------------------------ frames in
    def observe(self, frame, prepared=None) -> None:
        """Add the run's next frame (a :class:`lvo.data.frames.Frame`); ``prepared``: its
        network input tensor when the caller has it (:meth:`NetworkPredictor.prepare_images`)."""
        p = self.predictor
        x = prepared if prepared is not None else p.prepare_images(frame.image[None])[0]
        img = to_uint8(x)
        with self._lock:
            if self.bank is None:
                self.bank = WindowBank(p.n_frames, frame.intrinsics.resized(p.width, p.height), p.height, p.width)
                self.first_frame = int(frame.index)
            self.bank.add_frame(int(frame.index), img, self.buffer_windows)
            self.frames_seen += 1

    @property
    def windows(self) -> int:
        """Windows in the buffer now."""
        return 0 if self.bank is None else len(self.bank)

    @property
    def ready(self) -> bool:
        return self.windows >= self.min_windows and self.adaptation.stopped is None

    @property
    def stopped(self) -> dict | None:
        """None while adapting; else why the guard rails stopped it (see :mod:`lvo.adapt.loop`)."""
        return self.adaptation.stopped

    # ------------------------------------------------------------------ steps
    def _batch(self, step: int) -> dict:
        rng = np.random.default_rng([self.seed, step])
        with self._lock:
            assert self.bank is not None
            idx = rng.integers(0, len(self.bank), size=self.cfg.batch_size)
            augs = rng.integers(0, 2**63 - 1, size=self.cfg.batch_size)
            return self.bank.batch(list(zip(idx.tolist(), augs.tolist())), True, self.cfg.scale_max, self.cfg.flip)

    def _one_step(self) -> bool:
        ad = self.adaptation
        if self._recent:
            ad.reference = float(np.median(self._recent))
        elif ad.reference is None:
            assert self.bank is not None  # ready: there are windows
            with self._lock:
                keys = self.bank.evaluation_keys(self.cfg.batch_size)
                ad.reference = ad.photometric(self.bank, keys)
        t0 = time.perf_counter()
        value = ad.step(self._batch(ad.steps))
        self.seconds += time.perf_counter() - t0
        if value is None:  # stopped: the last good weights go back into the run
            self.swap()
            return False
        self._recent.append(ad.last_photo)
        self._since_swap += 1
        if self._since_swap >= self.swap_every:
            self.swap()
        return True

    def step_budget(self, steps: int | None = 1, seconds: float | None = None) -> int:
        """Take optimizer steps now (between two frames): up to ``steps`` (None: no count limit),
        stopping once ``seconds`` have passed (None: no time limit; at least one of the two must
        be given).  Returns the steps taken (0 while the buffer is short of ``min_windows`` or
        after the guard rails stopped the adaptation).  The predictor's weights are swapped every
        ``swap_every`` steps and after the last one."""
        if steps is None and seconds is None:
            raise ValueError("step_budget needs steps or seconds")
        if self._thread is not None:
            raise RuntimeError("the adapter runs in its own thread; stop() it before stepping by hand")
        done = 0
        t0 = time.perf_counter()
        while self.ready and (steps is None or done < steps):
            if seconds is not None and time.perf_counter() - t0 >= seconds:
                break
            if not self._one_step():
                break
            done += 1
        if done and self._since_swap:
            self.swap()
        return done

    # ------------------------------------------------------------------ in a thread
    def start(self) -> None:
        """Keep stepping in a background thread until :meth:`stop` (or the guard rails)."""
        if self._thread is not None:
            return
        self._stop_event.clear()

        def loop():
            while not self._stop_event.is_set():
                if not self.ready:
                    if self.adaptation.stopped is not None:
                        return
                    self._stop_event.wait(0.01)
                    continue
                if not self._one_step():
                    return

        self._thread = threading.Thread(target=loop, name="lvo-online-adapt", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the background thread (after the step in progress) and swap in the last weights."""
        if self._thread is None:
            return
        self._stop_event.set()
        self._thread.join()
        self._thread = None
        if self._since_swap:
            self.swap()

    # ------------------------------------------------------------------ weights out
    def swap(self) -> None:
        """Rebind the predictor's networks to inference copies of the adapted weights."""
        depth, pose = self.adaptation.networks()
        self.predictor.depth_net = depth
        self.predictor.pose_net = pose
        self.swaps += 1
        self._since_swap = 0

    @property
    def record(self) -> dict:
        """What the adaptation did so far (plain data)."""
        ad = self.adaptation
        return {
            "version": __version__,
            "mode": "online",
            "sequence": dict(self.sequence),
            "steps": ad.steps,
            "seconds": self.seconds,
            "frames": self.frames_seen,
            "first_frame": self.first_frame,
            "buffer_windows": self.buffer_windows,
            "windows": self.windows,
            "swaps": self.swaps,
            "loss_first": ad.losses[0] if ad.losses else None,
            "loss_last": ad.losses[-1] if ad.losses else None,
            "seed": self.seed,
            "stopped": ad.stopped,
        }

    def result(self) -> AdaptResult:
        """The adapted model as offline adaptation returns it (for ``save_adapted``): the run's
        predictor (holding the adapted weights), its model payload and :attr:`record`."""
        p = self.predictor
        record = self.record
        payload = ckpt_mod.model_payload(p.architecture, (p.height, p.width), p.depth_net, p.pose_net)
        payload[RECORD_KEY] = record
        return AdaptResult(p, payload, record)
