"""Settings of the keyframe graph (:class:`GraphConfig`): sigmas, robust kernels, iSAM2, segments."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from lvo.config import Annotated, Check, at_least, doc, positive

__all__ = ["GraphConfig", "Kernel"]

Kernel = Literal["cauchy", "huber", "tukey", "gemanmcclure", "none"]


@dataclass(frozen=True)
class GraphConfig:
    """Settings of the keyframe graph (SI units; translations in map units in a run)."""

    rot_sigma: Annotated[float, positive("rad, one adjacent network prediction (x sqrt(k) over k steps)")] = 0.01
    trans_sigma: Annotated[float, positive("m, one adjacent network prediction")] = 0.05
    sigma_growth: Annotated[
        Literal["sqrt", "linear", "none"], doc("sigma of a pose composed over k steps: x sqrt(k), x k, or constant")
    ] = "sqrt"
    kernel: Annotated[Kernel, doc("robust kernel of the network between factors")] = "cauchy"
    kernel_param: Annotated[float | None, positive("its parameter (null: lvo.graph.noise's default)")] = None
    prior_rot_sigma: Annotated[float, positive("rad, prior on the first node")] = 1e-4
    prior_trans_sigma: Annotated[float, positive("m, prior on the first node")] = 1e-4
    pixel_sigma: Annotated[float, positive("px, reprojection factors")] = 1.0
    projection_kernel: Annotated[Kernel, doc("robust kernel of the reprojection factors")] = "huber"
    projection_kernel_param: Annotated[float | None, positive("its parameter (null: default)")] = None
    depth_sigma_a: Annotated[float, positive("m, depth prior sigma = a + b d^2")] = 0.05
    depth_sigma_b: Annotated[float, at_least(0, "1/m, depth prior sigma = a + b d^2")] = 0.003
    depth_kernel: Annotated[Kernel, doc("robust kernel of the depth priors")] = "huber"
    depth_kernel_param: Annotated[float | None, positive("its parameter (null: default)")] = None
    relinearize_threshold: Annotated[
        float, positive("iSAM2 relinearization threshold (landmarks, pose translations; map units)")
    ] = 0.1
    relinearize_rot_threshold: Annotated[
        float | None,
        positive(
            "rad: a pose whose rotation moved more than this is relinearized (null: rot_sigma, so the robust"
            " weights of the between factors are taken within a sigma of the estimate)"
        ),
    ] = None
    relinearize_skip: Annotated[int, at_least(1, "iSAM2 relinearizes every N updates")] = 10
    factorization: Annotated[
        Literal["auto", "QR", "CHOLESKY"],
        doc("iSAM2 factorization; auto: Cholesky, QR from the first indeterminate system on"),
    ] = "auto"
    batch_max_iterations: Annotated[int, at_least(1, "Levenberg-Marquardt iterations of --batch-lm")] = 100
    batch_ordering: Annotated[Literal["COLAMD", "METIS"], doc("Levenberg-Marquardt ordering")] = "COLAMD"
    orthonormal_tol: Annotated[float, positive("|R^T R - I| above this: re-orthonormalized")] = 1e-6
    orthonormal_reject: Annotated[float, positive("|R^T R - I| above this: rejected")] = 1e-2
    min_pose_projections: Annotated[int, at_least(1, "projections to known landmarks that determine a pose")] = 3
    min_landmark_projections: Annotated[int, at_least(1, "projections that determine a landmark")] = 2
    segment_frames: Annotated[
        int, Check(ge=0, doc="close the graph every N frames and continue from its last poses (0: one graph)")
    ] = 100
