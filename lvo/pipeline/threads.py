"""Thread settings of a run: the BLAS libraries (numpy's and scipy's OpenBLAS) on one thread.

A run calls BLAS with small products only (epipolar distances of a few hundred features, 3-D
points by 3x3 rotations), too small to share, and OpenBLAS's worker threads busy-wait between
calls: on two cores shared with other processes a 600x3 by 3x650 product took 26 ms with two
threads and 0.5 ms with one, and the spinning threads took CPU from the rest of the run
(docs/experiments.md).  :func:`one_blas_thread` limits every BLAS library loaded in the process
(through threadpoolctl); torch's threads are set apart (:func:`lvo.pipeline.load_predictor`).
"""

from __future__ import annotations

import logging

logger = logging.getLogger(__name__)

__all__ = ["one_blas_thread"]


def one_blas_thread() -> None:
    """One thread for each BLAS library loaded now (process-wide, kept until changed; call again
    after loading another)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
