"""Windows of the sequence being adapted on, held in memory at the network's resolution.

A sequence of N frames has N - n + 1 windows of n consecutive frames.  A long drive is not read
whole: at most ``max_windows`` windows are kept, one drawn at random in each of ``max_windows``
equal strata of the window starts (so the whole sequence is covered and the draw depends only on
the seed), and only their frames are read.  Frames are stored as uint8 images of exactly the
networks' input (:meth:`NetworkPredictor.prepare_images`, the resize the run itself uses), so
memory is bounded by ``max_windows * n * 3 * height * width`` bytes, whatever the sequence's length.

Batches are drawn by :class:`lvo.data.windows.WindowBatchSampler` (a function of the seed and the
step) and augmented like training windows (:func:`lvo.data.windows.augment_window`: scale-crop
and flip, one draw per window).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch

from ..data.windows import WindowBatchSampler, augment_window
from ..errors import InputError
from ..geometry.camera import Intrinsics

logger = logging.getLogger(__name__)


def sample_starts(num_frames: int, n_frames: int, max_windows: int, seed: int) -> list[int]:
    """Window starts over a sequence of ``num_frames`` frames: all of them when there are at most
    ``max_windows``, else one drawn uniformly in each of ``max_windows`` equal strata."""
    total = num_frames - n_frames + 1
    if total <= 0:
        return []
    if total <= max_windows:
        return list(range(total))
    rng = np.random.default_rng([int(seed), 0xADA])
    edges = np.linspace(0, total, max_windows + 1)
    lo, hi = np.ceil(edges[:-1]).astype(int), np.ceil(edges[1:]).astype(int)
    return sorted({int(rng.integers(a, max(a + 1, b))) for a, b in zip(lo, hi)})


def to_uint8(prepared: torch.Tensor) -> np.ndarray:
    """A prepared frame (3, h, w) float in [0, 1] -> uint8 (h, w, 3)."""
    arr = prepared.detach().float().clamp(0, 1).mul(255.0).round().to(torch.uint8).permute(1, 2, 0)
    return arr.cpu().numpy()


class WindowBank:
    """Frames (uint8, network resolution) and the windows over them; see the module docstring.

    ``frames``: {frame index: (h, w, 3) uint8}; ``starts``: window starts (each window is
    frames ``start .. start + n - 1``); ``intrinsics``: at the network resolution.
    """

    def __init__(self, n_frames: int, intrinsics: Intrinsics, height: int, width: int):
        self.n = int(n_frames)
        self.height, self.width = int(height), int(width)
        self.intrinsics = intrinsics
        self.frames: OrderedDict[int, np.ndarray] = OrderedDict()
        self.starts: list[int] = []

    @classmethod
    def from_sequence(cls, seq, predictor, max_windows: int, seed: int, progress: bool = False) -> WindowBank:
        """Read the windows of ``seq`` that :func:`sample_starts` picks (see the module docstring).
        A sequence shorter than one window -> InputError naming it."""
        n = predictor.n_frames
        N = len(seq)
        if N < n:
            raise InputError(
                f"the sequence has {N} frames, fewer than one {n}-frame window of the pose network: "
                "nothing to adapt on",
                getattr(seq, "dir", getattr(seq, "name", None)),
            )
        starts = sample_starts(N, n, max_windows, seed)
        needed = sorted({s + k for s in starts for k in range(n)})
        bank = None
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=len(needed), desc="adapt: reading frames", unit="frame", dynamic_ncols=True, mininterval=1.0
            )
        for i in needed:
            frame = seq[i]
            if bank is None:
                bank = cls(
                    n, frame.intrinsics.resized(predictor.width, predictor.height), predictor.height, predictor.width
                )
            bank.frames[i] = to_uint8(predictor.prepare_images(frame.image[None])[0])
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        assert bank is not None
        bank.starts = starts
        return bank

    # ------------------------------------------------------------------ rolling use (online)
    def add_frame(self, index: int, image_u8: np.ndarray, keep_windows: int) -> None:
        """Append frame ``index`` (consecutive after the last one), forming the window that ends on it;
        keep the last ``keep_windows`` windows and drop frames no kept window uses."""
        if self.frames and index != next(reversed(self.frames)) + 1:
            # a gap: start the windows afresh
            self.frames.clear()
            self.starts = []
        self.frames[index] = image_u8
        start = index - self.n + 1
        if start in self.frames:
            self.starts.append(start)
            if len(self.starts) > keep_windows:
                self.starts = self.starts[-keep_windows:]
        first = self.starts[0] if self.starts else index - self.n + 1
        while self.frames and next(iter(self.frames)) < first:
            self.frames.popitem(last=False)

    # ------------------------------------------------------------------ batches
    def __len__(self) -> int:
        return len(self.starts)

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.frames.values()))

    def window(self, w: int) -> np.ndarray:
        s = self.starts[w]
        return np.stack([self.frames[s + k] for k in range(self.n)])

    def batch(self, keys: Sequence[tuple[int, int]], augment: bool, scale_max: float, flip: bool) -> dict:
        """``images`` (B, n, 3, h, w) float in [0, 1] and ``K`` (B, 3, 3) for windows ``keys``
        = [(window, augmentation seed)]."""
        imgs, Ks = [], []
        for w, aug in keys:
            frames, intr = self.window(w), self.intrinsics
            if augment:
                frames, intr = augment_window(frames, intr, np.random.default_rng(aug), scale_max, flip)
            imgs.append(np.ascontiguousarray(frames))
            Ks.append(intr.K)
        images = torch.from_numpy(np.stack(imgs)).permute(0, 1, 4, 2, 3).float().div_(255.0)
        return {"images": images, "K": torch.from_numpy(np.stack(Ks).astype(np.float32))}

    def sampler(self, batch_size: int, seed: int, start_step: int = 0) -> WindowBatchSampler:
        return WindowBatchSampler(len(self), batch_size, seed, start_step)

    def evaluation_keys(self, count: int) -> list[tuple[int, int]]:
        """Up to ``count`` evenly spaced windows (no augmentation)."""
        if not self.starts:
            return []
        idx = sorted(set(np.linspace(0, len(self) - 1, min(count, len(self))).round().astype(int).tolist()))
        return [(i, 0) for i in idx]
