"""What the keyframe graph keeps in Python: validated poses and one small record type per factor kind.

:func:`clean_pose` validates a rigid transform before gtsam sees it; :func:`to_calibration` makes
the camera of the projection factors.  Each record (:class:`PriorRecord`, :class:`BetweenRecord`,
:class:`ProjectionRecord`, :class:`DepthRecord`, :class:`PointPriorRecord`) holds a validated
factor's data, its keys and, once committed, its index in iSAM2, and builds its gtsam factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from gtsam import Pose3

from lvo.geometry import se3
from lvo.graph.factors import depth_prior_factor
from lvo.graph.noise import make_robust

if TYPE_CHECKING:
    from lvo.graph.smoother import KeyframeGraph

__all__ = [
    "clean_pose",
    "to_calibration",
    "PriorRecord",
    "BetweenRecord",
    "ProjectionRecord",
    "DepthRecord",
    "PointPriorRecord",
]


def clean_pose(T, tol: float = 1e-6, reject: float = 1e-2):
    """Validate a 4x4 rigid transform.  Returns ``(T_clean, status)``.

    ``status`` is "ok", "orthonormalized" (rotation drift in (tol, reject] re-projected onto
    SO(3) by SVD) or a rejection reason ("bad_shape", "non_finite", "not_rigid",
    "not_rotation"), in which case ``T_clean`` is None.
    """
    try:
        A = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return None, "bad_shape"
    if A.shape != (4, 4):
        return None, "bad_shape"
    if not np.isfinite(A).all():
        return None, "non_finite"
    if abs(A[3, 0]) > 1e-6 or abs(A[3, 1]) > 1e-6 or abs(A[3, 2]) > 1e-6 or abs(A[3, 3] - 1.0) > 1e-6:
        return None, "not_rigid"
    R = A[:3, :3]
    D = R.T @ R
    D[0, 0] -= 1.0
    D[1, 1] -= 1.0
    D[2, 2] -= 1.0
    err = math.sqrt(float((D * D).sum()))
    det = (
        R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
        - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
        + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0])
    )
    if err > reject or det <= 0:
        return None, "not_rotation"
    if err > tol:
        out = A.copy()
        out[:3, :3] = se3.orthonormalize(R)
        out[3] = [0.0, 0.0, 0.0, 1.0]
        return out, "orthonormalized"
    return A, "ok"


def to_calibration(c) -> gtsam.Cal3_S2:
    """A ``gtsam.Cal3_S2`` from an ``Intrinsics`` (lvo.geometry.camera), a 3x3 K or a Cal3_S2."""
    if isinstance(c, gtsam.Cal3_S2):
        return c
    if hasattr(c, "fx") and hasattr(c, "cy"):
        return gtsam.Cal3_S2(float(c.fx), float(c.fy), 0.0, float(c.cx), float(c.cy))
    K = np.asarray(c, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"calibration must be Intrinsics, a finite 3x3 K or Cal3_S2, got shape {K.shape}")
    return gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])


@dataclass(eq=False, kw_only=True)
class _Record:
    """A validated factor kept in Python: its keys and, once committed, its index in iSAM2."""

    handle: int
    keys: tuple[int, ...]
    isam_index: int | None = None
    kind = ""

    def build(self, graph: KeyframeGraph) -> gtsam.NonlinearFactor:
        raise NotImplementedError


@dataclass(eq=False, kw_only=True)
class PriorRecord(_Record):
    T: np.ndarray
    sigmas: np.ndarray
    kind = "prior"

    def build(self, graph: KeyframeGraph) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorPose3(self.keys[0], Pose3(self.T), gtsam.noiseModel.Diagonal.Sigmas(self.sigmas))


@dataclass(eq=False, kw_only=True)
class BetweenRecord(_Record):
    T: np.ndarray
    sigmas: np.ndarray
    sigma_scale: float
    kernel: str
    kernel_param: float | None
    source: str
    kind = "between"

    def build(self, graph: KeyframeGraph) -> gtsam.NonlinearFactor:
        noise = make_robust(
            gtsam.noiseModel.Diagonal.Sigmas(self.sigmas * self.sigma_scale), self.kernel, self.kernel_param
        )
        return gtsam.BetweenFactorPose3(self.keys[0], self.keys[1], Pose3(self.T), noise)


@dataclass(eq=False, kw_only=True)
class ProjectionRecord(_Record):
    uv: np.ndarray
    sigma: float
    kernel: str
    kernel_param: float | None
    kind = "projection"

    def build(self, graph: KeyframeGraph) -> gtsam.NonlinearFactor:
        noise = make_robust(gtsam.noiseModel.Isotropic.Sigma(2, self.sigma), self.kernel, self.kernel_param)
        assert graph.calibration is not None  # add_projection refuses without one; it is never unset
        return gtsam.GenericProjectionFactorCal3_S2(self.uv, noise, self.keys[0], self.keys[1], graph.calibration)


@dataclass(eq=False, kw_only=True)
class DepthRecord(_Record):
    depth: float
    sigma: float
    kind = "depth"

    def build(self, graph: KeyframeGraph) -> gtsam.NonlinearFactor:
        cfg = graph.config
        return depth_prior_factor(
            self.keys[0],
            self.keys[1],
            self.depth,
            self.sigma,
            kernel=cfg.depth_kernel,
            kernel_param=cfg.depth_kernel_param,
        )


@dataclass(eq=False, kw_only=True)
class PointPriorRecord(_Record):
    point: np.ndarray
    sigma: float
    kind = "point_prior"

    def build(self, graph: KeyframeGraph) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorPoint3(self.keys[0], self.point, gtsam.noiseModel.Isotropic.Sigma(3, self.sigma))
