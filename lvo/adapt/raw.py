"""The pose network's raw trajectory over a sequence, chained as the run chains it.

The run (:class:`lvo.pipeline.networks.PoseWindows`) slides an n-frame window one frame at a time
over frames resized once each, and takes for every pair (i, i+1) the prediction of the first
window that holds it; :func:`raw_chain` does the same without the rest of the pipeline, so
before/after figures of an adaptation cost one pass of the pose network.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from ..geometry import se3

logger = logging.getLogger(__name__)


def raw_chain(predictor, seq, count: int | None = None, images=None) -> np.ndarray:
    """Poses ``T_w_i`` (N, 4, 4) of the raw network chain over the first ``count`` frames of ``seq``
    (the first pose the identity; pairs a non-finite window left out are the identity).
    ``images``: the frames' prepared tensors when already at hand (:meth:`prepare_images`)."""
    n = predictor.n_frames
    N = len(seq) if count is None else min(len(seq), int(count))
    buf: deque = deque(maxlen=n)
    adj: dict[int, np.ndarray] = {}
    for t in range(N):
        x = images[t] if images is not None else predictor.prepare_images(seq[t].image[None])[0]
        buf.append(x)
        if len(buf) < n:
            continue
        T = predictor.predict_poses_prepared(list(buf))
        if not np.all(np.isfinite(T)):
            continue
        first = t - n + 1
        for k in range(n - 1):
            adj.setdefault(first + k, T[k])
    return se3.chain(np.array([adj.get(i, np.eye(4)) for i in range(N - 1)]))
