"""SE(3) in torch, batched and differentiable.  Same conventions as :mod:`lvo.geometry.se3`.

Shapes: poses ``(..., 4, 4)``, pose vectors ``(..., 6)`` = ``[tx ty tz rx ry rz]``.
"""

from __future__ import annotations

import logging
from typing import cast

import torch

logger = logging.getLogger(__name__)


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3)."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _coefficients(theta2: torch.Tensor):
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3 with Taylor series near zero (gradient-safe)."""
    small = theta2 < 1e-8
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(safe2)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(t)) / safe2)
    c = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (t - torch.sin(t)) / (safe2 * t))
    return a, b, c


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) -> rotation (..., 3, 3), Rodrigues."""
    theta2 = (w * w).sum(-1)[..., None, None]
    a, b, _ = _coefficients(theta2)
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(W.shape)
    return eye + a * W + b * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) -> axis-angle (..., 3); accurate away from a rotation of pi."""
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) / 2.0).clamp(-1.0 + 1e-7, 1.0 - 1e-7)
    theta = torch.acos(cos)
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    scale = torch.where(small, 0.5 + theta**2 / 12.0, safe / (2.0 * torch.sin(safe)))
    return scale[..., None] * vee


def make(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)


def vec_to_mat(vec: torch.Tensor) -> torch.Tensor:
    """``[tx ty tz rx ry rz]`` (..., 6) -> (..., 4, 4)."""
    return make(so3_exp(vec[..., 3:]), vec[..., :3])


def mat_to_vec(T: torch.Tensor) -> torch.Tensor:
    return torch.cat([T[..., :3, 3], so3_log(T[..., :3, :3])], -1)


def compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """T_i->k = compose(T_i->j, T_j->k) = a @ b."""
    return a @ b


def invert(T: torch.Tensor) -> torch.Tensor:
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def relative(T_w_i: torch.Tensor, T_w_j: torch.Tensor) -> torch.Tensor:
    """T_i->j = T_w_i^-1 @ T_w_j."""
    return invert(T_w_i) @ T_w_j


def exp(xi: torch.Tensor) -> torch.Tensor:
    """SE(3) exponential of the twist ``[v, w]`` (..., 6)."""
    v, w = xi[..., :3], xi[..., 3:]
    theta2 = (w * w).sum(-1)[..., None, None]
    a, b, c = _coefficients(theta2)
    W = skew(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a * W + b * W2
    V = eye + b * W + c * W2
    return make(R, (V @ v[..., None])[..., 0])


def log(T: torch.Tensor) -> torch.Tensor:
    """SE(3) logarithm (..., 4, 4) -> twist ``[v, w]``."""
    w = so3_log(T[..., :3, :3])
    theta2 = (w * w).sum(-1)[..., None, None]
    _, b, c = _coefficients(theta2)
    W = skew(w)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(W.shape)
    V = eye + b * W + c * (W @ W)
    v = torch.linalg.solve(V, T[..., :3, 3:4])[..., 0]
    return torch.cat([v, w], -1)


def compose_window(adjacent: torch.Tensor) -> torch.Tensor:
    """Window composition, the paper's design equation.

    ``adjacent``: (B, n-1, 4, 4) holding T_i->i+1 for i = 0..n-2 of a window.
    Returns (B, n-1, 4, 4) holding T_0->k for k = 1..n-1, with
    ``T_0->k = T_0->1 @ T_1->2 @ ... @ T_k-1->k`` (left to right).
    """
    out = [adjacent[:, 0]]
    for k in range(1, adjacent.shape[1]):
        out.append(out[-1] @ adjacent[:, k])
    return torch.stack(out, 1)


def window_poses_from(adjacent: torch.Tensor, target: int) -> torch.Tensor:
    """Poses T_target->k for every frame k of the window (identity at k = target).

    ``adjacent``: (B, n-1, 4, 4) T_i->i+1.  Frames after the target chain forwards,
    frames before it chain the inverses backwards: T_t->t-1 = (T_t-1->t)^-1.
    Returns (B, n, 4, 4).
    """
    B, m = adjacent.shape[:2]
    n = m + 1
    eye = torch.eye(4, dtype=adjacent.dtype, device=adjacent.device).expand(B, 4, 4)
    poses: list[torch.Tensor | None] = [None] * n
    poses[target] = eye
    pose = eye
    for k in range(target + 1, n):
        pose = pose @ adjacent[:, k - 1]
        poses[k] = pose
    pose = eye
    for k in range(target - 1, -1, -1):
        pose = pose @ invert(adjacent[:, k])
        poses[k] = pose
    return torch.stack(cast(list[torch.Tensor], poses), 1)  # every index from 0 to n-1 is filled above
