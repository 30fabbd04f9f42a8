"""Noise models for the keyframe graph: sigmas of composed poses and robust kernels by name.

All 6-vectors of sigmas are in gtsam's tangent order ``[rot_x, rot_y, rot_z, t_x, t_y, t_z]``
(radians, metres), rotation FIRST.  Robust kernels use gtsam's block reweighting: the weight
depends on the norm of the whole whitened residual, so the kernel parameter ``k`` is in
units of "sigmas of the whole vector" (a 6-D inlier has a whitened norm around sqrt(6) = 2.4).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import gtsam
import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "ROBUST_KERNELS",
    "DEFAULT_KERNEL_PARAMS",
    "between_sigmas",
    "make_robust",
    "diagonal_noise",
]

#: Kernel names accepted by :func:`make_robust` (case-insensitive; "none" = plain Gaussian).
ROBUST_KERNELS = ("cauchy", "huber", "tukey", "gemanmcclure", "none")

#: Default ``k`` per kernel, on the whitened residual norm.
DEFAULT_KERNEL_PARAMS = {"cauchy": 3.0, "huber": 2.5, "tukey": 6.0, "gemanmcclure": 3.0}


def between_sigmas(steps: int, rot_sigma: float, trans_sigma: float, growth: str = "sqrt") -> np.ndarray:
    """Sigmas (6,) ``[rot]*3 + [trans]*3`` of a relative pose composed from ``steps`` adjacent ones.

    ``rot_sigma`` (rad) and ``trans_sigma`` (m) are the sigmas of one adjacent prediction.
    ``growth``: ``"sqrt"`` multiplies them by ``sqrt(steps)`` (independent errors adding up, a
    random walk), ``"linear"`` by ``steps`` (fully correlated errors), ``"none"`` keeps them.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    factor = {"sqrt": math.sqrt(steps), "linear": float(steps), "none": 1.0}.get(growth)
    if factor is None:
        raise ValueError(f"unknown sigma growth {growth!r} (sqrt, linear, none)")
    return np.array([rot_sigma] * 3 + [trans_sigma] * 3, dtype=np.float64) * factor


def diagonal_noise(sigmas) -> gtsam.noiseModel.Diagonal:
    """A diagonal gtsam noise model from sigmas (all finite and > 0)."""
    s = np.asarray(sigmas, dtype=np.float64).ravel()
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"sigmas must be finite and positive, got {s}")
    return gtsam.noiseModel.Diagonal.Sigmas(s)


def make_robust(base: gtsam.noiseModel.Base, kernel: str | None = "cauchy", k: float | None = None):
    """Wrap ``base`` in a robust kernel by name: cauchy (default), huber, tukey, gemanmcclure, none.

    ``k`` defaults to :data:`DEFAULT_KERNEL_PARAMS`.  ``kernel`` None or "none" returns ``base``.
    """
    name = "none" if kernel is None else str(kernel).lower().replace("_", "").replace("-", "")
    if name == "none":
        return base
    if name not in DEFAULT_KERNEL_PARAMS:
        raise ValueError(f"unknown robust kernel {kernel!r}; choose one of {', '.join(ROBUST_KERNELS)}")
    k = DEFAULT_KERNEL_PARAMS[name] if k is None else float(k)
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"robust kernel parameter must be finite and > 0, got {k}")
    est = gtsam.noiseModel.mEstimator
    create: dict[str, Callable[[float], gtsam.noiseModel.mEstimator.Base]] = {
        "cauchy": est.Cauchy.Create,
        "huber": est.Huber.Create,
        "tukey": est.Tukey.Create,
        "gemanmcclure": est.GemanMcClure.Create,
    }
    return gtsam.noiseModel.Robust.Create(create[name](k), base)
