"""The networks' stage: the pose network over a sliding window, the depth network on demand.

The pose network sees the last n frames and predicts the n-1 adjacent poses ``T_i->i+1``; each
frame is resized for it once (:meth:`Predictor.prepare_images`).  The *raw* trajectory chains,
for every pair (i, i+1), the prediction of the first window that holds it.  The n-1 windows that
hold a pair each predict it; :func:`fuse_predictions` gives their mean and spread, which the graph
takes as the pair's rotation and its uncertainty (``fusion.network_rotations: pairs``).  The depth
network runs only when the front end or the landmarks ask (:class:`DepthCache`).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import Any

import numpy as np

from ..geometry import se3
from ..recent import Recent
from .types import Predictor

logger = logging.getLogger(__name__)

__all__ = ["DepthCache", "NetInputs", "PoseWindows", "SensorDepth", "fuse_predictions"]


def fuse_predictions(preds) -> tuple[np.ndarray, float, float]:
    """The mean of several predictions ``(m, 4, 4)`` of one relative pose and their spread.

    Returns ``(T, rot_spread, trans_spread)``: T's rotation is the chordal L2 mean (the rotation
    nearest the sum of the rotation matrices), its translation the mean; ``rot_spread`` (rad) is the
    rms angle of the predictions' rotations about T's, ``trans_spread`` the rms distance of their
    translations from T's (NaN for both with one prediction).

    The pose network predicts nearly the same motion for every pair of a window, so where the motion
    changes inside a window (a turn begins or ends) the windows holding a pair disagree, and they err:
    on the synthetic 4,541-frame drive the mean's rotation error is 0.03 deg rms where the spread is
    under 0.02 deg and 0.87 deg where it is over 0.7 deg (docs/experiments.md, 2026-12-25).
    """
    P = np.asarray(preds, dtype=np.float64)
    U, _, Vt = np.linalg.svd(P[:, :3, :3].sum(0))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    R = U @ D @ Vt
    t = P[:, :3, 3].mean(0)
    if len(P) < 2:
        return se3.make(R, t), float("nan"), float("nan")
    ang = np.array([np.linalg.norm(se3.so3_log(R.T @ Rk)) for Rk in P[:, :3, :3]])
    rot = float(np.sqrt(np.mean(ang**2)))
    trans = float(np.sqrt(np.mean(np.sum((P[:, :3, 3] - t) ** 2, axis=1))))
    return se3.make(R, t), rot, trans


class DepthCache:
    """The depth network as the front end's ``depth_fn``, remembering its last outputs by image."""

    def __init__(self, predictor: Predictor, keep: int = 4):
        self.predictor = predictor
        self.cache: deque = deque(maxlen=keep)
        self.calls = 0
        self.seconds = 0.0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        for key, depth in self.cache:
            if key is image:
                return depth
        t0 = time.perf_counter()
        depth = self.predictor.predict_depth(np.asarray(image, np.float32)[None])[0]
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        self.cache.append((image, depth))
        return depth


class SensorDepth:
    """The sensor's depth as the front end's ``depth_fn``: the depth of the recent frame with that image."""

    def __init__(self, keep: int = 8):
        self.frames: deque = deque(maxlen=keep)
        self.calls = 0

    def add(self, frame) -> None:
        if frame.depth is None:
            raise ValueError(f"frame {frame.index} has no sensor depth")
        self.frames.append((frame.image, frame.depth))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        self.calls += 1
        for img, depth in reversed(self.frames):
            if img is image:
                return depth
        raise KeyError("no sensor depth for this image (not one of the recent frames)")


class NetInputs:
    """The pose network's input of each recent image (:meth:`Predictor.prepare_images`), remembered
    by image object, so the start-up check and the sliding window resize each frame once."""

    def __init__(self, predictor: Predictor, keep: int = 32):
        # id(image) -> (image, input); the image held keeps its id from being reused
        self._items: Recent[int, tuple[np.ndarray, Any]] = Recent(keep)
        self.predictor = predictor
        self.calls = 0

    def __call__(self, image: np.ndarray) -> Any:
        hit = self._items.get(id(image))
        if hit is not None and hit[0] is image:
            return hit[1]
        self.calls += 1
        x = self.predictor.prepare_images(image[None])[0]
        self.put(image, x)
        return x

    def put(self, image: np.ndarray, x: Any) -> None:
        """Remember ``x`` as the input of ``image`` (also one computed ahead: :mod:`lvo.pipeline.prefetch`)."""
        self._items.put(id(image), (image, x))

    def trim(self, keep: int) -> None:
        """Remember at most ``keep`` images from now on (the oldest go first)."""
        self._items.trim(keep)


class PoseWindows:
    """Feeds the pose network frame by frame; remembers the raw chain.  ``inputs``: a shared
    :class:`NetInputs` of ``predictor`` (default: each frame prepared here)."""

    def __init__(self, predictor: Predictor, inputs: NetInputs | None = None, ahead: dict | None = None):
        self.predictor = predictor
        # frame -> the adjacent poses of the window ending there, predicted ahead (lvo.pipeline.prefetch)
        self.ahead: dict[int, np.ndarray] = ahead if ahead is not None else {}
        self.inputs = inputs if inputs is not None else NetInputs(predictor, keep=predictor.n_frames)
        self.n = predictor.n_frames
        self.buffer: deque = deque(maxlen=self.n)
        self.raw_adj: dict[int, np.ndarray] = {}
        self.pair_preds: dict[int, list[np.ndarray]] = {}  # pair i -> the windows' predictions of T_i->i+1
        self.failures = 0
        self.seconds = 0.0

    def push(self, t: int, image: np.ndarray) -> np.ndarray | None:
        """Add frame ``t``; the window's adjacent poses ``(n-1, 4, 4)`` once it is full and finite."""
        t0 = time.perf_counter()
        self.buffer.append(self.inputs(image))
        ready = self.ahead.pop(t, None)
        first = t - self.n + 1
        for i in [i for i in self.pair_preds if i < first]:  # due at an earlier frame and not taken then
            del self.pair_preds[i]
        if len(self.buffer) < self.n:
            return None
        if ready is not None:
            adj = ready
        else:
            adj = self.predictor.predict_poses_prepared(list(self.buffer))
            self.seconds += time.perf_counter() - t0
        if not np.all(np.isfinite(adj)):
            self.failures += 1
            logger.debug("pose network: non-finite window ending at frame %d", t)
            return None
        for k in range(self.n - 1):
            self.raw_adj.setdefault(first + k, adj[k])
            self.pair_preds.setdefault(first + k, []).append(adj[k])
        return adj

    def take_pair(self, i: int) -> tuple[np.ndarray, float, float] | None:
        """Pair ``(i, i+1)``'s predictions so far, fused (:func:`fuse_predictions`) and forgotten:
        ``(T, rot_spread, trans_spread)``, or None where no window predicted it.  After frame
        ``i + n - 1`` no window brings another; a pair not taken by the next frame is forgotten."""
        preds = self.pair_preds.pop(i, None)
        return fuse_predictions(preds) if preds else None

    def pending_pairs(self) -> list[int]:
        """Pairs with predictions not yet taken, oldest first."""
        return sorted(self.pair_preds)

    def raw_chain(self, n: int) -> np.ndarray | None:
        """The raw trajectory ``(n, 4, 4)`` (identity where no window gave a pair), or None."""
        if not self.raw_adj:
            return None
        return se3.chain(np.array([self.raw_adj.get(i, np.eye(4)) for i in range(n - 1)]))
