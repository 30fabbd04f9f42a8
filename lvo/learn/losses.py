"""Self-supervised losses: window composition, view synthesis and disparity smoothness.

Pure functions of tensors (no state, no modules).  Conventions are those of
:mod:`lvo.geometry`: images (B, 3, H, W) in [0, 1], disparity (B, 1, H, W), intrinsics (B, 3, 3)
at the tensor's resolution, poses ``T_i->j`` (frame j expressed in frame i) as (B, ..., 4, 4).
A window is (B, n, 3, H, W) in temporal order with one target frame ``t`` (0 = the first frame,
as in the paper; ``n // 2`` = the centre, as in SfMLearner).

The loss (the paper's Section 3), for scales s = 0..S-1 (S = 4, finest first)::

    C   = sum_s C_s,            C_s = C_vr,s + lambda_s * C_smooth,s
    C_vr,s = sum_{k != t} mean_{valid pixels} |I_t - warp(I_k; D_t, T_t->k, K_s)|   (L1, channel mean)
    lambda_s = smooth_weight * smooth_scale_decay ** s      (paper: lambda = 0.5, decay 1)

Every scale is weighted 1 for the photometric term.  At scale s the network's disparity map has
size (ceil(H/2^s), ceil(W/2^s)); the window's images are resized to that size by area averaging
(``F.interpolate(mode="area")``) and the intrinsics are scaled by the size ratio (2^-s, see
:meth:`lvo.geometry.camera.Intrinsics.pyramid`); the photometric error is computed at that
resolution (SfMLearner's scheme, not monodepth2's full-resolution one).

Poses for the warp come from the adjacent predictions by window composition,
``T_0->k = T_0->1 T_1->2 ... T_k-1->k`` (:func:`lvo.geometry.se3_torch.compose_window`) for a first
target, and ``T_t->k`` (:func:`lvo.geometry.se3_torch.window_poses_from`) for a centre target.

Every mean is taken per sample and the batch loss is the mean of the per-sample losses, so a
batch split across data-parallel ranks gives the same gradient as the whole batch in one
process.

Monodepth2 refinements, all off in the paper's configs:

* ``ssim``: photometric error ``0.85 * (1 - SSIM)/2 + 0.15 * L1`` (3x3 SSIM, reflection padding).
* ``min_reprojection``: per-pixel minimum over the source frames instead of the sum of means.
* ``automask``: the unwarped sources' errors join the minimum as candidates (plus 1e-5); a pixel
  where one of them wins is left out (static scenes, objects moving with the camera).  Implies
  the per-pixel minimum.
* ``edge_aware_smoothness``: first-order ``|d/dx d*| exp(-|d/dx I|) + |d/dy d*| exp(-|d/dy I|)`` on
  the mean-normalised disparity ``d* = d / mean(d)`` instead of the second-order term.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F

from ..geometry import se3_torch
from ..geometry.warp import inverse_warp

_BIG = 1e4


@dataclass(frozen=True)
class LossOptions:
    """Loss settings; see the module docstring."""

    smooth_weight: float = 0.5
    smooth_scale_decay: float = 1.0
    num_scales: int = 4
    ssim: bool = False
    ssim_alpha: float = 0.85
    min_reprojection: bool = False
    automask: bool = False
    edge_aware_smoothness: bool = False
    normalize_smoothness: bool = False
    direct_weight: float = 0.0


# ----------------------------------------------------------------------------- composition
def poses_to_target(adjacent: torch.Tensor, target: int) -> torch.Tensor:
    """Adjacent ``T_i->i+1`` (B, n-1, 4, 4) -> ``T_t->k`` for every window frame k (B, n, 4, 4).

    For ``target == 0`` this is the paper's window composition (identity, then
    :func:`~lvo.geometry.se3_torch.compose_window`); otherwise
    :func:`~lvo.geometry.se3_torch.window_poses_from`.
    """
    if target == 0:
        B = adjacent.shape[0]
        eye = torch.eye(4, dtype=adjacent.dtype, device=adjacent.device).expand(B, 1, 4, 4)
        return torch.cat([eye, se3_torch.compose_window(adjacent)], 1)
    return se3_torch.window_poses_from(adjacent, target)


def direct_poses_to_target(adjacent: torch.Tensor, direct: torch.Tensor, target: int) -> torch.Tensor:
    """Direct ``T_0->k`` (B, n-2, 4, 4), k = 2..n-1, re-expressed from the target: ``T_t->k``.

    ``T_t->k = (T_0->t)^-1 T_0->k`` with ``T_0->t`` composed from the adjacent poses (identity
    for t = 0).  Returns (B, n-2, 4, 4) for k = 2..n-1.
    """
    if target == 0:
        return direct
    T_0_t = se3_torch.compose_window(adjacent)[:, target - 1]
    return se3_torch.invert(T_0_t)[:, None] @ direct


# ----------------------------------------------------------------------------- photometric
def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Structural dissimilarity ``clamp((1 - SSIM)/2, 0, 1)`` over 3x3 windows, (B, C, H, W)."""
    c1, c2 = 0.01**2, 0.03**2
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(xp, 3, 1)
    mu_y = F.avg_pool2d(yp, 3, 1)
    sxx = F.avg_pool2d(xp * xp, 3, 1) - mu_x**2
    syy = F.avg_pool2d(yp * yp, 3, 1) - mu_y**2
    sxy = F.avg_pool2d(xp * yp, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sxy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2)
    return ((1 - num / den) / 2).clamp(0, 1)


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, ssim: bool = False, alpha: float = 0.85
) -> torch.Tensor:
    """Per-pixel error (B, 1, H, W): L1 averaged over channels, or the SSIM + L1 mix."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    if not ssim:
        return l1
    return alpha * ssim_map(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


def _masked_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-sample mean of ``err`` over ``mask`` (both (B, 1, H, W)) -> (B,)."""
    return (err * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp(min=1.0)


def view_synthesis_loss(
    images: torch.Tensor,
    target: int,
    depth: torch.Tensor,
    K: torch.Tensor,
    T_target: torch.Tensor,
    opts: LossOptions = LossOptions(),
    sources: list[int] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Photometric view-synthesis loss at one resolution.

    Args:
        images: window (B, n, 3, H, W) at this resolution.
        target: index t of the target frame.
        depth: the target's depth (B, 1, H, W).
        K: intrinsics (B, 3, 3) at this resolution.
        T_target: (B, m, 4, 4) poses ``T_t->k`` of the frames ``sources`` (default: all n frames,
            the target's entry unused).
        sources: which window frames the poses in ``T_target`` belong to (default ``range(n)``).
    Returns:
        per-sample loss (B,) and extras: ``valid`` the fraction of valid pixels (B,), ``warped``
        (B, m, 3, H, W).
    """
    n = images.shape[1]
    if sources is None:
        sources = list(range(n))
    tgt = images[:, target]
    errs, masks, warped_all = [], [], []
    for j, k in enumerate(sources):
        if k == target:
            continue
        warped, valid = inverse_warp(images[:, k], depth, T_target[:, j], K)
        errs.append(photometric_error(warped, tgt, opts.ssim, opts.ssim_alpha))
        masks.append(valid)
        warped_all.append(warped)
    if not errs:
        z = depth.new_zeros(depth.shape[0])
        return z, {"valid": z}
    if opts.min_reprojection or opts.automask:
        cand = [e + (1.0 - m) * _BIG for e, m in zip(errs, masks)]
        n_warp = len(cand)
        if opts.automask:
            cand += [
                photometric_error(images[:, k], tgt, opts.ssim, opts.ssim_alpha) + 1e-5 for k in sources if k != target
            ]
        stack = torch.cat(cand, 1)
        best, idx = stack.min(1, keepdim=True)
        mask = ((idx < n_warp) & (best < _BIG)).to(best.dtype)
        loss = _masked_mean(best, mask)
        valid_frac = mask.flatten(1).mean(1)
    else:
        loss = cast(torch.Tensor, sum(_masked_mean(e, m) for e, m in zip(errs, masks)))
        valid_frac = torch.stack([m.flatten(1).mean(1) for m in masks], 1).mean(1)
    return loss, {"valid": valid_frac, "warped": torch.stack(warped_all, 1)}


# ----------------------------------------------------------------------------- smoothness
def second_order_smoothness(disp: torch.Tensor) -> torch.Tensor:
    """SfMLearner's smoothness: mean|d_xx| + mean|d_xy| + mean|d_yx| + mean|d_yy|, per sample (B,)."""
    dx = disp[..., :, 1:] - disp[..., :, :-1]
    dy = disp[..., 1:, :] - disp[..., :-1, :]
    dxx = dx[..., :, 1:] - dx[..., :, :-1]
    dxy = dx[..., 1:, :] - dx[..., :-1, :]
    dyx = dy[..., :, 1:] - dy[..., :, :-1]
    dyy = dy[..., 1:, :] - dy[..., :-1, :]
    return cast(torch.Tensor, sum(t.abs().flatten(1).mean(1) for t in (dxx, dxy, dyx, dyy)))


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Monodepth2's first-order edge-aware smoothness on ``disp / mean(disp)``, per sample (B,)."""
    d = disp / disp.mean((2, 3), keepdim=True).clamp(min=1e-7)
    dx = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy = (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).flatten(1).mean(1) + (dy * torch.exp(-iy)).flatten(1).mean(1)


# ----------------------------------------------------------------------------- the window loss
def resize_window(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-resize a window (B, n, 3, H, W) to (B, n, 3, h, w)."""
    B, n = images.shape[:2]
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    flat = images.reshape(B * n, *images.shape[2:])
    return F.interpolate(flat, size=size, mode="area").reshape(B, n, images.shape[2], *size)


def scale_intrinsics(K: torch.Tensor, from_size: tuple[int, int], to_size: tuple[int, int]) -> torch.Tensor:
    """Scale (B, 3, 3) intrinsics from an (H, W) image to an (h, w) one (fx, cx by w/W; fy, cy by h/H)."""
    sy = to_size[0] / from_size[0]
    sx = to_size[1] / from_size[1]
    S = torch.tensor([[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return S @ K


def window_loss(
    images: torch.Tensor,
    K: torch.Tensor,
    disps: list[torch.Tensor],
    adjacent: torch.Tensor,
    target: int,
    opts: LossOptions = LossOptions(),
    direct: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The full multi-scale loss of a batch of windows.

    Args:
        images: (B, n, 3, H, W) window, temporal order.
        K: (B, 3, 3) intrinsics at (H, W).
        disps: the target's disparity per scale, finest first, each (B, 1, h_s, w_s).
        adjacent: (B, n-1, 4, 4) adjacent poses ``T_i->i+1``.
        target: the target frame index.
        direct: optional (B, n-2, 4, 4) direct ``T_0->k`` (k = 2..n-1), warped with weight
            ``opts.direct_weight``.
    Returns:
        dict with ``loss`` (scalar, the batch mean of the per-sample totals), ``per_sample`` (B,),
        and scalar terms ``photo_s``, ``smooth_s`` for each scale, ``photo``, ``smooth``, ``valid``
        (mean valid fraction at scale 0), and ``direct`` when direct poses are given.
    """
    B, n = images.shape[:2]
    H, W = images.shape[-2:]
    T_t = poses_to_target(adjacent, target)
    T_direct = direct_poses_to_target(adjacent, direct, target) if direct is not None else None
    direct_sources = list(range(2, n))
    total = images.new_zeros(B)
    out: dict[str, torch.Tensor] = {}
    photo_sum = images.new_zeros(B)
    smooth_sum = images.new_zeros(B)
    direct_sum = images.new_zeros(B)
    for s in range(min(opts.num_scales, len(disps))):
        disp = disps[s]
        size = (int(disp.shape[-2]), int(disp.shape[-1]))
        imgs_s = resize_window(images, size)
        K_s = scale_intrinsics(K, (H, W), size)
        depth = 1.0 / disp
        photo, extra = view_synthesis_loss(imgs_s, target, depth, K_s, T_t, opts)
        if opts.edge_aware_smoothness:
            smooth = edge_aware_smoothness(disp, imgs_s[:, target])
        elif opts.normalize_smoothness:
            smooth = second_order_smoothness(disp / disp.mean((2, 3), keepdim=True).clamp(min=1e-7))
        else:
            smooth = second_order_smoothness(disp)
        lam = opts.smooth_weight * opts.smooth_scale_decay**s
        c_s = photo + lam * smooth
        if T_direct is not None and opts.direct_weight > 0:
            d_photo, _ = view_synthesis_loss(imgs_s, target, depth, K_s, T_direct, opts, direct_sources)
            c_s = c_s + opts.direct_weight * d_photo
            direct_sum = direct_sum + d_photo
        total = total + c_s
        photo_sum = photo_sum + photo
        smooth_sum = smooth_sum + smooth
        out[f"photo_{s}"] = photo.mean()
        out[f"smooth_{s}"] = smooth.mean()
        if s == 0:
            out["valid"] = extra["valid"].mean()
    out["photo"] = photo_sum.mean()
    out["smooth"] = smooth_sum.mean()
    if T_direct is not None and opts.direct_weight > 0:
        out["direct"] = direct_sum.mean()
    out["per_sample"] = total
    out["loss"] = total.mean()
    return out
