"""Plain OpenCV monocular VO, the baseline lvo is measured against.

ORB features between consecutive frames, the essential matrix with RANSAC, ``recoverPose``,
and the unit-length translations chained (so the result is up to an unknown, drifting scale;
evaluate it Sim(3)-aligned).  Frames where the essential matrix cannot be estimated repeat
the previous motion.  No map, no optimisation, no learning.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import cv2
import numpy as np

from .data.trajectory import Trajectory
from .geometry import se3

logger = logging.getLogger(__name__)


def opencv_mono_vo(frames, n_features: int = 1500, progress=None) -> tuple[Trajectory, dict]:
    """Run the baseline over an iterable of :class:`lvo.data.frames.Frame`.

    Returns the trajectory (T_w_i, first pose identity) and stats (frames, failures, seconds).
    """
    orb = cv2.ORB.create(n_features)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    poses, stamps = [np.eye(4)], []
    prev_kp: Sequence[cv2.KeyPoint] | None = None
    prev_des: np.ndarray | None = None
    last_rel = np.eye(4)
    failures = 0
    t0 = time.perf_counter()
    for k, frame in enumerate(frames):
        stamps.append(frame.timestamp)
        kp, des = orb.detectAndCompute(frame.gray, None)
        if k > 0:
            rel = None
            if des is not None and prev_kp is not None and prev_des is not None and len(kp) >= 8 and len(prev_kp) >= 8:
                matches = bf.match(prev_des, des)
                if len(matches) >= 8:
                    p0 = np.array([prev_kp[m.queryIdx].pt for m in matches], dtype=np.float64)
                    p1 = np.array([kp[m.trainIdx].pt for m in matches], dtype=np.float64)
                    K = frame.intrinsics.K
                    try:  # OpenCV's 5-point solver can assert on degenerate samples
                        E, mask = cv2.findEssentialMat(p0, p1, K, cv2.RANSAC, 0.999, 1.0)
                    except cv2.error as exc:
                        logger.debug("frame %d: no essential matrix (%s)", k, str(exc).strip())
                        E = None
                    if E is not None and E.shape == (3, 3):
                        n_in, R, t, _ = cv2.recoverPose(E, p0, p1, K, mask=mask)
                        if n_in >= 8:
                            # recoverPose maps points of frame k-1 into frame k: p_k = R p_{k-1} + t,
                            # i.e. T_k->k-1 = [R|t]; the pose of k in k-1 is its inverse.
                            rel = se3.invert(se3.make(R, t.ravel()))
            if rel is None or not np.all(np.isfinite(rel)):
                failures += 1
                rel = last_rel
            last_rel = rel
            poses.append(poses[-1] @ rel)
        prev_kp, prev_des = kp, des
        if progress is not None:
            progress.update(1)
    seconds = time.perf_counter() - t0
    traj = Trajectory(np.array(poses), np.array(stamps), name="opencv_vo")
    return traj, {"frames": len(poses), "failures": failures, "seconds": seconds}
