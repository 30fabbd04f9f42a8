"""The next frames prepared on a second core while the pipeline runs the current one.

A run's per-frame work splits in two.  What depends only on the frames (reading the image, the
ORB detection, the pose network's input and its prediction over the window the frame ends, the
two-view rotation of the frame pair that ends there, the rotation gain's reference in
:class:`~lvo.pipeline.rotation_gain.PairRotations`) can run ahead; what depends on the run's state
(tracking, the graph) cannot.
:class:`Prefetch` does the first part of frames ``t+1 .. t+k`` (``k``: the run config's
``prefetch_frames``) in one worker thread while the main thread runs frame ``t``.  OpenCV and
torch release the GIL in their kernels, so on two cores the two parts overlap; iSAM2's update
holds it (gtsam's bindings do not release it), so the worker waits during updates, which the
main thread's share of a frame leaves time for.  The two threads share the pose network's window
and the rotation pair of each frame: the worker computes them while it keeps ahead, and leaves them
to the main thread when the main thread last had to wait for it (which computes whatever was not
computed ahead), so neither idles while the other is the slower on a given input.

The worker computes exactly what the stages would: the same functions on the same inputs, with its
own ORB detector (OpenCV objects are not shared between threads).  The results go into the stages'
caches (:class:`~lvo.frontend.features.FrameFeatures`, :class:`~lvo.pipeline.networks.NetInputs`,
:class:`~lvo.pipeline.networks.PoseWindows`) before the frame is pushed, so a run's trajectories
are the same with and without it.  The depth network's map is not prepared ahead: only keyframes
read it, and which frames they are is known only after tracking; preparing it for every frame cost
more than it saved (TUM fr1/rpy, 300 frames: 20.6 s against 17.1 s without, the serial run 21.2 s).
Not with online adaptation: the weights change between frames, and a prediction made ahead would be
made with the previous ones.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque
from collections.abc import Generator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..frontend.features import FrontFrame, OrbDetector, prepare_frame
from .types import Sequence

if TYPE_CHECKING:
    from .run import Pipeline

logger = logging.getLogger(__name__)

__all__ = ["Prefetch", "Prepared", "prepare"]


@dataclass
class Prepared:
    """One frame and what was computed from it ahead of the pipeline (None: not computed)."""

    frame: Any
    features: FrontFrame
    net_input: Any = None
    window: np.ndarray | None = None  # the pose network's adjacent poses over the window ending here


def prepare(frame: Any, pipe: Pipeline, detector: OrbDetector) -> Prepared:
    """What the pipeline's stages would compute from ``frame`` alone: its front-end features (with
    ``detector``, the calling thread's own) and the pose network's input (also ``lvo-serve``'s
    sessions, :mod:`lvo.serve.session`)."""
    out = Prepared(frame, prepare_frame(frame, pipe.config.frontend, detector))
    if pipe.predictor is not None:
        out.net_input = pipe.predictor.prepare_images(frame.image[None])[0]
    return out


class Prefetch:
    """Frames ``0..n-1`` of ``seq`` for ``pipe``, each prepared in a worker thread ``ahead`` frames
    before it is pushed (:meth:`frames` yields them in order, their results already in the caches)."""

    def __init__(self, seq: Sequence, n: int, pipe: Pipeline, ahead: int = 1):
        if ahead < 1:
            raise ValueError(f"ahead must be at least 1, got {ahead}")
        self.seq, self.n, self.pipe, self.ahead = seq, int(n), pipe, int(ahead)
        self.predictor = pipe.predictor
        self.pair_rotations = pipe.pair_rotations
        self.detector = OrbDetector(pipe.config.frontend)
        self._inputs: deque = deque(maxlen=self.predictor.n_frames if self.predictor is not None else 1)
        # whether the pipeline last had to wait for this worker: the worker then leaves the pose
        # network's window and the rotation pair of the frame to the pipeline's thread (which computes
        # what was not computed ahead), so the two threads share the work whichever is the slower
        self.behind = False
        # where the time went, for the run's statistics (Pipeline.prefetch_balance)
        self.worker_seconds = 0.0  # the worker preparing frames
        self.wait_seconds = 0.0  # the pipeline waiting for a frame the worker had not finished
        self.left_to_pipeline = 0  # frames whose window and rotation pair the worker left to the pipeline

    def _prepare(self, i: int) -> Prepared:
        t0 = time.perf_counter()
        try:
            return self._prepare_frame(i)
        finally:
            self.worker_seconds += time.perf_counter() - t0

    def _prepare_frame(self, i: int) -> Prepared:
        frame = self.seq[i]
        if frame.index != i:  # the stages index frames by their position in the stream
            frame = dataclasses.replace(frame, index=i)
        out = prepare(frame, self.pipe, self.detector)
        behind = self.behind  # read once: the pipeline's thread sets it meanwhile, and both go or stay together
        self.left_to_pipeline += int(behind)
        pairs = self.pair_rotations
        if pairs is not None:  # the rotation gain's two-view pair ending here, on this core while it keeps ahead
            pairs.add(i, out.features)
            if not behind:
                pairs.measure(i)
        p = self.predictor
        if p is not None:
            self._inputs.append(out.net_input)
            if len(self._inputs) == self._inputs.maxlen and not behind:
                out.window = p.predict_poses_prepared(list(self._inputs))
        return out

    def frames(self) -> Generator[Any, None, None]:
        """The frames in order; each one's prepared results handed to the pipeline as it is yielded."""
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="lvo-prefetch") as pool:
            pending: deque[Future] = deque()
            nxt = 0
            try:
                for _ in range(self.n):
                    while nxt < self.n and len(pending) <= self.ahead:
                        pending.append(pool.submit(self._prepare, nxt))
                        nxt += 1
                    head = pending.popleft()
                    self.behind = not head.done()
                    t0 = time.perf_counter()
                    prepared = head.result()
                    self.wait_seconds += time.perf_counter() - t0
                    self.pipe.accept(prepared)
                    yield prepared.frame
            finally:
                for f in pending:
                    f.cancel()
                self.pipe.prefetch_balance = {
                    "worker_s": round(self.worker_seconds, 3),
                    "waited_s": round(self.wait_seconds, 3),
                    "left_to_pipeline": self.left_to_pipeline,
                }
