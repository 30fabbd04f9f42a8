"""Differentiable inverse warp (torch): sample a source image into the target view.

Given the target's depth ``D_t``, intrinsics ``K`` and the relative pose ``T_t->s`` (frame s
expressed in frame t, see :mod:`lvo.geometry`), each target pixel back-projects to
``p_t = D_t K^-1 [u v 1]^T``, maps into the source camera by ``p_s = (T_t->s)^-1 p_t`` and
projects to ``K p_s``.  The source is sampled there bilinearly
(``grid_sample(align_corners=True)``, matching the pixel-centre convention of
:mod:`lvo.geometry.camera`).  The validity mask is false where the point falls behind the
source camera or outside the source image.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F

from . import se3_torch

logger = logging.getLogger(__name__)

_MIN_DEPTH = 1e-3


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(3, H*W) homogeneous pixel coordinates (u, v, 1), row-major."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], 0)


def backproject_depth(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Depth (B, 1, H, W), K^-1 (B, 3, 3) -> camera points (B, 3, H*W)."""
    B, _, H, W = depth.shape
    pix = pixel_grid(H, W, depth.dtype, depth.device)
    rays = K_inv @ pix.unsqueeze(0)
    return rays * depth.reshape(B, 1, H * W)


def project_points(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera points (B, 3, N) -> pixels (B, 2, N) and depth z (B, 1, N)."""
    z = points[:, 2:3]
    proj = K @ points
    pix = proj[:, :2] / z.clamp(min=_MIN_DEPTH)
    return pix, z


def inverse_warp(
    source: torch.Tensor,
    target_depth: torch.Tensor,
    T_target_source: torch.Tensor,
    K: torch.Tensor,
    padding_mode: str = "zeros",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp ``source`` (B, C, H, W) into the target view.

    Args:
        source: source image (B, C, H, W).
        target_depth: target depth (B, 1, H, W), same resolution as ``source``.
        T_target_source: T_t->s (B, 4, 4), the source frame expressed in the target frame.
        K: intrinsics (B, 3, 3) at this resolution.
    Returns:
        warped (B, C, H, W) and a float validity mask (B, 1, H, W).
    """
    B, C, H, W = source.shape
    points_t = backproject_depth(target_depth, torch.linalg.inv(K))
    T_s_t = se3_torch.invert(T_target_source)
    points_s = T_s_t[:, :3, :3] @ points_t + T_s_t[:, :3, 3:4]
    pix, z = project_points(points_s, K)
    u, v = pix[:, 0], pix[:, 1]
    valid = (z[:, 0] > _MIN_DEPTH) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    grid = torch.stack([2.0 * u / (W - 1) - 1.0, 2.0 * v / (H - 1) - 1.0], -1).reshape(B, H, W, 2)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    return warped, valid.reshape(B, 1, H, W).to(source.dtype)
