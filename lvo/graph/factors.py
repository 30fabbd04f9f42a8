"""Custom gtsam factors: the learned depth prior.

The depth network predicts, for the pixel where keyframe ``kf`` observed landmark ``lm``, a
depth ``d`` (metres along the camera's z axis, x right / y down / z forward).  The factor on
``(X(kf), L(lm))`` has the 1-D residual::

    r = z_kf(p) - d              z_kf(p) = (T_w_kf^-1 p_w)_z, the landmark's depth in the keyframe

The noise is a 1-D Gaussian with

    sigma = a + b * d**2

(absolute ``a`` metres plus a term growing with the square of the depth, like a stereo/learned
depth error), optionally wrapped in a robust kernel.  The Jacobians are always filled when gtsam
asks for them: an unfilled Jacobian in a Python ``CustomFactor`` crashes the optimizer.
"""

from __future__ import annotations

import logging
from functools import partial

import gtsam
import numpy as np

from lvo.graph.noise import make_robust

logger = logging.getLogger(__name__)

__all__ = ["depth_sigma", "depth_prior_error", "depth_prior_factor"]


def depth_sigma(depth: float, a: float = 0.05, b: float = 0.01) -> float:
    """sigma = a + b * depth**2 (metres)."""
    return float(a + b * depth * depth)


def depth_prior_error(depth: float, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """CustomFactor error function: ``[z_cam - depth]``; fills ``H`` (1x6, 1x3) whenever asked.

    Keys of ``this``: ``(pose, point)``.  The pose Jacobian is with respect to gtsam's
    right-perturbation tangent ``[rot, trans]`` of ``T_w_kf``.
    """
    keys = this.keys()
    T = values.atPose3(keys[0])
    p = values.atPoint3(keys[1])
    H_pose = np.zeros((3, 6), order="F")
    H_point = np.zeros((3, 3), order="F")
    p_cam = T.transformTo(p, H_pose, H_point)
    if H is not None:
        H[0] = np.ascontiguousarray(H_pose[2:3, :])
        H[1] = np.ascontiguousarray(H_point[2:3, :])
    return np.array([p_cam[2] - depth], dtype=np.float64)


def depth_prior_factor(
    pose_key: int,
    point_key: int,
    depth: float,
    sigma: float | None = None,
    *,
    a: float = 0.05,
    b: float = 0.01,
    kernel: str | None = None,
    kernel_param: float | None = None,
) -> gtsam.CustomFactor:
    """A depth-prior ``CustomFactor`` on ``(pose_key, point_key)``.

    ``depth``: the network's depth (> 0, finite) at the pixel where the pose's camera sees the
    point.  ``sigma``: the residual's standard deviation in metres; default ``a + b * depth**2``.
    ``kernel``: optional robust kernel name (:func:`lvo.graph.noise.make_robust`).
    """
    depth = float(depth)
    if not (np.isfinite(depth) and depth > 0):
        raise ValueError(f"depth must be finite and > 0, got {depth}")
    sigma = depth_sigma(depth, a, b) if sigma is None else float(sigma)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"depth sigma must be finite and > 0, got {sigma}")
    noise = make_robust(gtsam.noiseModel.Isotropic.Sigma(1, sigma), kernel, kernel_param)
    return gtsam.CustomFactor(noise, [pose_key, point_key], partial(depth_prior_error, depth))
