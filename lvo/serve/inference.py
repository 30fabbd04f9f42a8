"""One set of networks for every session of a server.

Each session runs its own :class:`~lvo.pipeline.Pipeline` on its own thread; they share one
predictor through one of these wrappers, which offer the :class:`~lvo.pipeline.types.Predictor`
protocol:

* :class:`SharedPredictor`: calls one at a time under a lock.  On a CPU one small image is fast
  (a few ms) and a second concurrent call gains nothing on the same cores, so serializing costs
  nothing and keeps torch from running two intra-op pools at once.
* :class:`BatchingPredictor`: calls from several sessions that arrive within ``wait_s`` of each
  other are run as one batch (depth images of one size stacked, pose windows stacked).  For a GPU,
  where a batch of B costs little more than one; results equal the single calls up to the
  floating-point reordering of a batched kernel.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["SharedPredictor", "BatchingPredictor", "share_predictor"]


class SharedPredictor:
    """A predictor used by many threads, one call at a time (see the module docstring)."""

    def __init__(self, predictor: Any):
        self.predictor = predictor
        self.n_frames = int(predictor.n_frames)
        self._lock = threading.Lock()
        self.calls = 0
        self.seconds = 0.0

    def __getattr__(self, name: str) -> Any:  # height, width, device, architecture, ...
        if name == "predictor":
            raise AttributeError(name)
        return getattr(self.predictor, name)

    def _call(self, fn, *args):
        with self._lock:
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self.calls += 1
                self.seconds += time.perf_counter() - t0

    def predict_depth(self, images: np.ndarray) -> np.ndarray:
        return self._call(self.predictor.predict_depth, images)

    def predict_poses_batch(self, windows: np.ndarray) -> np.ndarray:
        return self._call(self.predictor.predict_poses_batch, windows)

    def prepare_images(self, images: np.ndarray) -> Any:
        return self._call(self.predictor.prepare_images, images)

    def predict_poses_prepared(self, window: list) -> np.ndarray:
        return self._call(self.predictor.predict_poses_prepared, window)

    def stats(self) -> dict:
        return {"kind": "lock", "calls": self.calls, "seconds": self.seconds}

    def close(self) -> None:
        pass


def _poses_prepared_batch(predictor: Any, windows: list[list]) -> np.ndarray:
    """B windows of n prepared frames -> (B, n-1, 4, 4) adjacent poses, in one network call
    where the predictor allows it (``predict_poses_prepared_batch``, or the pose network of a
    :class:`~lvo.nets.inference.NetworkPredictor`), else one call per window."""
    fn = getattr(predictor, "predict_poses_prepared_batch", None)
    if fn is not None:
        return np.asarray(fn(windows))
    net = getattr(predictor, "pose_net", None)
    if net is None or len(windows) == 1:
        return np.stack([predictor.predict_poses_prepared(w) for w in windows])
    import torch

    from ..geometry import se3_torch

    x = torch.stack([torch.stack(list(w)) for w in windows])
    expected = (predictor.n_frames, 3, predictor.height, predictor.width)
    if tuple(x.shape[1:]) != expected:
        raise ValueError(f"windows must be {expected}, got {tuple(x.shape[1:])}")
    with torch.inference_mode():
        adjacent, _ = net(x)
        return se3_torch.vec_to_mat(adjacent.double()).cpu().numpy()


class _Request:
    __slots__ = ("kind", "arg", "future")

    def __init__(self, kind: str, arg: Any):
        self.kind, self.arg = kind, arg
        self.future: Future = Future()


class BatchingPredictor(SharedPredictor):
    """Depth and pose-window calls batched across sessions (see the module docstring).

    ``max_batch``: most requests in one network call; ``wait_s``: how long the first request of a
    batch waits for others.  ``prepare_images`` and ``predict_poses_batch`` (the start-up check)
    run directly, under the same lock as the batches.
    """

    def __init__(self, predictor: Any, max_batch: int = 8, wait_s: float = 0.002):
        super().__init__(predictor)
        self.max_batch = max(1, int(max_batch))
        self.wait_s = max(0.0, float(wait_s))
        self._requests: queue.Queue = queue.Queue()
        self.batches = 0
        self.batched_requests = 0
        self._closed = False
        self._thread = threading.Thread(target=self._worker, name="lvo-batcher", daemon=True)
        self._thread.start()

    def _submit(self, kind: str, arg: Any) -> Any:
        if self._closed:
            raise RuntimeError("the batching predictor is closed")
        req = _Request(kind, arg)
        self._requests.put(req)
        return req.future.result()

    def predict_depth(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images, dtype=np.float32)
        if images.ndim != 4 or len(images) != 1:  # already a batch: run it as it is
            return self._call(self.predictor.predict_depth, images)
        return self._submit("depth", images)

    def predict_poses_prepared(self, window: list) -> np.ndarray:
        return self._submit("poses", list(window))

    # ------------------------------------------------------------------ the worker
    def _gather(self, first: _Request) -> list[_Request]:
        batch = [first]
        deadline = time.perf_counter() + self.wait_s
        while len(batch) < self.max_batch:
            left = deadline - time.perf_counter()
            try:
                req = self._requests.get(timeout=left) if left > 0 else self._requests.get_nowait()
            except queue.Empty:
                break
            if req is None:
                self._requests.put(None)
                break
            batch.append(req)
        return batch

    def _worker(self) -> None:
        while True:
            first = self._requests.get()
            if first is None:
                return
            batch = self._gather(first)
            groups: dict[Any, list[_Request]] = {}
            for req in batch:
                key = ("depth", req.arg.shape[1:]) if req.kind == "depth" else ("poses",)
                groups.setdefault(key, []).append(req)
            for key, reqs in groups.items():
                try:
                    with self._lock:
                        t0 = time.perf_counter()
                        if key[0] == "depth":
                            out = self.predictor.predict_depth(np.concatenate([r.arg for r in reqs]))
                            results = [out[i : i + 1] for i in range(len(reqs))]
                        else:
                            out = _poses_prepared_batch(self.predictor, [r.arg for r in reqs])
                            results = [out[i] for i in range(len(reqs))]
                        self.seconds += time.perf_counter() - t0
                        self.calls += 1
                    self.batches += 1
                    self.batched_requests += len(reqs)
                    for r, res in zip(reqs, results):
                        r.future.set_result(res)
                except BaseException as exc:  # every waiting session gets the error, the worker goes on
                    for r in reqs:
                        if not r.future.done():
                            r.future.set_exception(exc)

    def stats(self) -> dict:
        mean = self.batched_requests / self.batches if self.batches else None
        return {
            "kind": "batch",
            "calls": self.calls,
            "seconds": self.seconds,
            "batches": self.batches,
            "mean_batch": mean,
            "max_batch": self.max_batch,
        }

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._requests.put(None)
            self._thread.join(timeout=5)


def share_predictor(
    predictor: Any | None, batch: str = "auto", max_batch: int = 8, wait_s: float = 0.002
) -> SharedPredictor | None:
    """Wrap ``predictor`` for many sessions: ``batch`` "on", "off" or "auto" (on where the
    networks run on a GPU)."""
    if predictor is None:
        return None
    if batch not in ("auto", "on", "off"):
        raise ValueError(f"batch must be auto, on or off, got {batch!r}")
    device = getattr(predictor, "device", None)
    on_gpu = getattr(device, "type", "cpu") == "cuda"
    if batch == "on" or (batch == "auto" and on_gpu):
        return BatchingPredictor(predictor, max_batch, wait_s)
    return SharedPredictor(predictor)
