"""Training windows: n consecutive frames of a sequence, at the network resolution, augmented.

A *frame source* is any sequence of frames with native intrinsics: a KITTI-odometry-layout
sequence (:class:`lvo.data.kitti.KittiOdometrySequence`, camera 2 falling back to 0; lvo's
synthetic world uses this layout) or a KITTI raw drive restricted to a frame list (the lists that
``tools/prepare_kitti_raw.py`` writes).  A *window* is n frames ``frames[j : j + n]`` of one
source's frame-index list (for KITTI odometry the list is every frame, so a window is n
consecutive frames; for a raw list with static frames removed, it is n consecutive *kept*
frames, SfMLearner's scheme).

Every frame is first resized to the network resolution (H, W) (area interpolation; intrinsics
scaled to match).  Training augmentation, one draw per window so all of its frames stay
consistent:

* random scale-crop: upscale by ``s ~ U(1, scale_max)`` (bilinear) and crop a random H x W
  window, intrinsics scaled then shifted (:meth:`Intrinsics.scaled`, :meth:`Intrinsics.cropped`);
* random horizontal flip with probability 1/2, intrinsics mirrored (:meth:`Intrinsics.flipped`).
  Flipping mirrors the scene and therefore the camera motion too (``T -> M T M`` with
  ``M = diag(-1, 1, 1, 1)``), which is again a rigid motion: the whole window is flipped.

Each item is addressed by ``(window_index, aug_seed)``: the augmentation is drawn from
``numpy.random.default_rng(aug_seed)``, so a batch depends only on the sampler's keys, not on
worker scheduling -- which makes resumed and data-parallel runs reproducible.

Items are dicts: ``images`` (n, 3, H, W) float32 RGB in [0, 1], ``K`` (3, 3) float32 at (H, W),
``source`` (int), ``start`` (int, the window's first position in the source's frame list).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..errors import InputError
from ..geometry.camera import Intrinsics
from .frames import read_image, resize_image
from .kitti import KittiOdometrySequence, KittiRawDrive, available_sequences

if TYPE_CHECKING:
    from .source import SequenceSource

logger = logging.getLogger(__name__)


@dataclass
class FrameSource:
    """Frames of one sequence: image paths in window order and their native intrinsics.

    ``indices`` are the frame numbers in the underlying sequence (for ground truth look-ups);
    ``sequence`` is the sequence object when there is one (depth / poses).  Frames are read from
    ``paths``, or through ``sequence[indices[k]]`` where ``through_sequence`` is set (inputs whose
    frames are no plain files, or must be undistorted: :func:`input_sources`).
    """

    name: str
    paths: list[Path]
    intrinsics: Intrinsics
    indices: list[int]
    sequence: SequenceSource | None = None
    through_sequence: bool = False

    def __len__(self) -> int:
        return len(self.paths)

    def read(self, position: int) -> np.ndarray:
        """Frame ``position`` as stored (or undistorted), uint8 RGB (H, W, 3) or gray (H, W)."""
        if self.through_sequence:
            assert self.sequence is not None  # through_sequence reads need the sequence
            image = self.sequence[self.indices[position]].image  # float32 = uint8 / 255: exact back
            return np.rint(image * 255.0).astype(np.uint8)
        return read_image(self.paths[position])


def input_sources(
    inputs: Sequence[str | Path], frame_range: tuple[float, float] = (0.0, 1.0), **open_kwargs
) -> list[FrameSource]:
    """Frame sources for inputs of any layout (:func:`lvo.data.source.open_input`; ``open_kwargs``
    go to it: ``camera``, ``topic``, ``stride``, ...).  Frames are read through the opened
    source, so they come undistorted with its pinhole intrinsics; ``frame_range`` as in
    :func:`odometry_sources`."""
    from .source import open_input

    out = []
    for path in inputs:
        seq = open_input(path, **open_kwargs)
        n = len(seq)
        a, b = int(np.floor(frame_range[0] * n)), int(np.floor(frame_range[1] * n))
        idx = list(range(a, b))
        out.append(
            FrameSource(
                str(seq.name), [Path(f"{seq.dir}#{i}") for i in idx], seq.intrinsics, idx, seq, through_sequence=True
            )
        )
    return out


def odometry_sources(
    root: str | Path, names: Sequence[str], camera: int | None = None, frame_range: tuple[float, float] = (0.0, 1.0)
) -> list[FrameSource]:
    """Frame sources for KITTI-odometry-layout sequences ``names`` under ``root``.

    ``frame_range`` = (a, b) keeps frames ``[floor(a N), floor(b N))`` of each sequence (a
    train / held-out split by time).  A root with no ``sequences/`` folder, or a missing name,
    raises InputError.
    """
    root = Path(root)
    avail = available_sequences(root)
    if not avail:
        raise InputError(
            "no usable sequences: the data root has no sequences/<name>/ folders "
            "(render the synthetic world with `lvo-synth ROOT --sequences 00-08` or "
            "tools/make_demo_model.py)",
            root,
        )
    out = []
    for name in names:
        if name not in avail:
            raise InputError(f"sequence {name!r} not found (available: {', '.join(avail[:20])})", root / "sequences")
        seq = KittiOdometrySequence(root, name, camera=camera)
        n = len(seq)
        a, b = int(np.floor(frame_range[0] * n)), int(np.floor(frame_range[1] * n))
        idx = list(range(a, b))
        out.append(FrameSource(name, [seq.image_paths[i] for i in idx], seq.native_intrinsics, idx, seq))
    return out


def read_frame_list(path: str | Path) -> dict[tuple[str, int], list[int]]:
    """Read a KITTI raw frame list: lines ``<date>/<drive> <camera> <frame>``.

    Returns {(date/drive, camera): [frame, ...]} in file order.  Malformed lines raise
    InputError naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("frame list not found", path)
    out: dict[tuple[str, int], list[int]] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 3:
            raise InputError("expected '<date>/<drive> <camera> <frame>'", path, lineno)
        try:
            cam, frame = int(parts[1]), int(parts[2])
        except ValueError:
            raise InputError("camera and frame must be integers", path, lineno) from None
        out.setdefault((parts[0], cam), []).append(frame)
    if not out:
        raise InputError("frame list is empty", path)
    return out


def raw_list_sources(root: str | Path, list_path: str | Path) -> list[FrameSource]:
    """Frame sources for a KITTI raw root and a frame list (see :func:`read_frame_list`)."""
    root = Path(root)
    sources = []
    for (drive_path, cam), frames in read_frame_list(list_path).items():
        date, _, drive = drive_path.partition("/")
        if not drive:
            raise InputError(f"entry {drive_path!r} is not '<date>/<drive>'", list_path)
        d = KittiRawDrive(root / date, drive, camera=cam)
        bad = [f for f in frames if not 0 <= f < len(d)]
        if bad:
            raise InputError(f"frame {bad[0]} outside {drive_path} image_{cam:02d} ({len(d)} frames)", list_path)
        sources.append(
            FrameSource(
                f"{drive_path}/image_{cam:02d}", [d.image_paths[f] for f in frames], d.native_intrinsics, list(frames)
            )
        )
    return sources


def window_starts(
    sources: Sequence[FrameSource], n_frames: int, stride: int = 1, where: str | Path | None = None
) -> list[tuple[int, int]]:
    """Every window ``(source, start)`` with ``n_frames`` frames inside its source.

    A source shorter than the window contributes none; if none contributes, InputError.
    """
    out = []
    longest = 0
    for si, src in enumerate(sources):
        longest = max(longest, len(src))
        out += [(si, j) for j in range(0, len(src) - n_frames + 1, stride)]
    if not out:
        raise InputError(
            f"window of {n_frames} frames is longer than every sequence (longest has {longest} frames)", where
        )
    return out


def _to_rgb(raw: np.ndarray) -> np.ndarray:
    return np.repeat(raw[..., None], 3, axis=2) if raw.ndim == 2 else raw


class WindowDataset(Dataset):
    """Windows of ``n_frames`` frames at (height, width); see the module docstring.

    Args:
        sources: frame sources.
        n_frames: window length.
        height, width: the network resolution.
        augment: random scale-crop and flip (training) or none (validation).
        scale_max: the largest scale-crop factor (1 = no scale-crop).
        flip: allow horizontal flips.
        cache: keep every frame, resized to (height, width), in memory as uint8 (read once).
        stride: step between window starts.
    """

    def __init__(
        self,
        sources: Sequence[FrameSource],
        n_frames: int,
        height: int,
        width: int,
        augment: bool = True,
        scale_max: float = 1.15,
        flip: bool = True,
        cache: bool = False,
        stride: int = 1,
        where: str | Path | None = None,
    ):
        self.sources = list(sources)
        self.n_frames = int(n_frames)
        self.height, self.width = int(height), int(width)
        self.augment = augment
        self.scale_max = float(scale_max)
        self.flip = flip
        self.windows = window_starts(self.sources, self.n_frames, stride, where)
        self.intrinsics = [s.intrinsics.resized(self.width, self.height) for s in self.sources]
        self._cache: list[np.ndarray] | None = None
        if cache:
            self._cache = [self._load_source(s) for s in self.sources]

    def _load_source(self, src: FrameSource) -> np.ndarray:
        arr = np.empty((len(src), self.height, self.width, 3), dtype=np.uint8)
        for i in range(len(src)):
            arr[i] = _to_rgb(resize_image(src.read(i), self.width, self.height))
        return arr

    def __len__(self) -> int:
        return len(self.windows)

    def frame(self, source: int, position: int) -> np.ndarray:
        """Frame ``position`` of source ``source`` at (H, W), uint8 RGB (H, W, 3)."""
        if self._cache is not None:
            return self._cache[source][position]
        return _to_rgb(resize_image(self.sources[source].read(position), self.width, self.height))

    def __getitem__(self, key) -> dict:
        if isinstance(key, (tuple, list)):
            index, aug_seed = int(key[0]), int(key[1])
        else:
            index, aug_seed = int(key), int(key)
        si, start = self.windows[index]
        frames = np.stack([self.frame(si, start + k) for k in range(self.n_frames)])
        intr = self.intrinsics[si]
        if self.augment:
            frames, intr = augment_window(frames, intr, np.random.default_rng(aug_seed), self.scale_max, self.flip)
        images = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)
        return {"images": images, "K": torch.from_numpy(intr.K.astype(np.float32)), "source": si, "start": start}


def augment_window(
    frames: np.ndarray, intr: Intrinsics, rng: np.random.Generator, scale_max: float = 1.15, flip: bool = True
) -> tuple[np.ndarray, Intrinsics]:
    """Scale-crop and flip a window (n, H, W, 3) uint8 consistently; returns frames and intrinsics."""
    n, H, W = frames.shape[:3]
    scale = rng.uniform(1.0, scale_max) if scale_max > 1.0 else 1.0
    do_flip = bool(flip and rng.random() < 0.5)
    if scale > 1.0:
        sh, sw = int(round(H * scale)), int(round(W * scale))
        y0 = int(rng.integers(0, sh - H + 1))
        x0 = int(rng.integers(0, sw - W + 1))
        out = np.empty_like(frames)
        for k in range(n):
            big = cv2.resize(frames[k], (sw, sh), interpolation=cv2.INTER_LINEAR)
            out[k] = big[y0 : y0 + H, x0 : x0 + W]
        frames = out
        intr = intr.resized(sw, sh).cropped(x0, y0, W, H)
    if do_flip:
        frames = frames[:, :, ::-1]
        intr = intr.flipped()
    return frames, intr


class WindowBatchSampler(Sampler):
    """Deterministic stream of batches of ``(window_index, aug_seed)`` keys, by step.

    Global sample p = step * batch_size + j comes from epoch e = p // N of a permutation drawn
    from ``default_rng([seed, e])``; its augmentation seed is ``seed * 1_000_003 + p`` hashed by
    numpy's SeedSequence.  With ``world_size > 1`` each rank yields its slice
    ``[rank::world_size]`` of every global batch.  Starts at ``start_step`` and runs for ever.
    """

    def __init__(
        self, num_windows: int, batch_size: int, seed: int = 0, start_step: int = 0, rank: int = 0, world_size: int = 1
    ):
        if batch_size % world_size:
            raise ValueError(f"batch size {batch_size} is not divisible by {world_size} processes")
        self.N = int(num_windows)
        self.B = int(batch_size)
        self.seed = int(seed)
        self.start_step = int(start_step)
        self.rank, self.world = int(rank), int(world_size)
        self._perm_epoch = -1
        self._perm: np.ndarray | None = None

    def _key(self, p: int) -> tuple[int, int]:
        e, off = divmod(p, self.N)
        if e != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, e]).permutation(self.N)
            self._perm_epoch = e
        assert self._perm is not None  # drawn above for every epoch e >= 0
        aug = int(np.random.SeedSequence([self.seed, p]).generate_state(1)[0])
        return int(self._perm[off]), aug

    def batch(self, step: int) -> list[tuple[int, int]]:
        keys = [self._key(step * self.B + j) for j in range(self.B)]
        return keys[self.rank :: self.world]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        step = self.start_step
        while True:
            yield self.batch(step)
            step += 1

    def __len__(self) -> int:  # a DataLoader asks; the stream is unbounded
        return 2**62
