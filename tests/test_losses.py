"""Losses: window composition against 4x4 product chains and gtsam, zero photometric error for
ground-truth depth and pose (an analytically rendered textured plane and the synthetic world),
smoothness terms, the monodepth2 switches."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lvo.geometry import se3, se3_torch
from lvo.geometry.warp import backproject_depth, inverse_warp
from lvo.graph.window import compose_window_gtsam
from lvo.learn import losses
from lvo.learn.losses import LossOptions, poses_to_target, view_synthesis_loss, window_loss

torch.set_num_threads(1)


def _random_adjacent(rng, B, n, scale=0.3):
    vec = rng.normal(0, scale, (B, n - 1, 6))
    return se3.vec_to_mat(vec)


@pytest.mark.parametrize("n", [3, 5])
def test_composition_matches_product_chain_and_gtsam(n):
    rng = np.random.default_rng(1)
    A = _random_adjacent(rng, 2, n)
    T = poses_to_target(torch.from_numpy(A), 0).numpy()
    for b in range(2):
        chain = [np.eye(4)]
        for k in range(n - 1):
            chain.append(chain[-1] @ A[b, k])
        np.testing.assert_allclose(T[b], np.stack(chain), atol=1e-12)
        np.testing.assert_allclose(T[b, 1:], compose_window_gtsam(A[b]), atol=1e-12)
    # centre target: T_t->k = T_w_t^-1 T_w_k with T_w the chained absolute poses
    t = n // 2
    Tc = poses_to_target(torch.from_numpy(A), t).numpy()
    for b in range(2):
        absolute = se3.chain(A[b])
        np.testing.assert_allclose(Tc[b], np.linalg.inv(absolute[t]) @ absolute, atol=1e-12)
    np.testing.assert_allclose(Tc[:, t], np.broadcast_to(np.eye(4), (2, 4, 4)), atol=0)


def test_direct_poses_re_expressed_from_the_target():
    rng = np.random.default_rng(2)
    A = torch.from_numpy(_random_adjacent(rng, 1, 5))
    D = se3_torch.compose_window(A)[:, 1:]  # exact "direct" T_0->k, k = 2..4
    for t in (0, 2):
        direct_t = losses.direct_poses_to_target(A, D, t)
        np.testing.assert_allclose(direct_t.numpy(), poses_to_target(A, t)[:, 2:].numpy(), atol=1e-12)


# ----------------------------------------------------------------------------- a rendered plane
H, W = 48, 144
K_np = np.array([[70.0, 0, (W - 1) / 2], [0, 70.0, (H - 1) / 2], [0, 0, 1]])


def _render_plane(T_w_c: np.ndarray):
    """Image (3, H, W) and depth (1, H, W) of a textured tilted plane n.X = d seen from T_w_c."""
    nrm = np.array([0.15, -0.1, 1.0])
    nrm /= np.linalg.norm(nrm)
    d = 6.0
    e1 = np.cross(nrm, [0, 1, 0]); e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K_np[0, 2]) / K_np[0, 0], (v - K_np[1, 2]) / K_np[1, 1], np.ones_like(u)], -1)
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    dirs = rays @ R.T
    lam = (d - nrm @ o) / (dirs @ nrm)
    X = o + lam[..., None] * dirs
    a, b = X @ e1, X @ e2
    img = np.stack([0.5 + 0.2 * np.sin(1.7 * a + c) + 0.2 * np.cos(1.3 * b - 0.7 * c) for c in range(3)])
    return img.astype(np.float32), lam[None].astype(np.float32)


def _plane_window(n=3):
    T_w = [np.eye(4)]
    step = se3.vec_to_mat(np.array([0.12, -0.03, 0.35, 0.01, 0.03, -0.015]))
    for _ in range(n - 1):
        T_w.append(T_w[-1] @ step)
    rendered = [_render_plane(T) for T in T_w]
    images = torch.from_numpy(np.stack([r[0] for r in rendered]))[None]
    depths = [torch.from_numpy(r[1])[None] for r in rendered]
    adjacent = torch.from_numpy(np.stack([se3.relative(T_w[i], T_w[i + 1]) for i in range(n - 1)]))[None].float()
    K = torch.from_numpy(K_np).float()[None]
    return images, depths, adjacent, K


@pytest.mark.parametrize("target", [0, 1])
def test_zero_photometric_error_for_ground_truth_on_a_rendered_plane(target):
    images, depths, adjacent, K = _plane_window(3)
    T_t = poses_to_target(adjacent, target)
    loss, extra = view_synthesis_loss(images, target, depths[target], K, T_t)
    assert float(extra["valid"]) > 0.5
    assert float(loss) < 2e-3 * 2  # two sources, bilinear interpolation error only
    # the classic convention bug (warping with T_k->t instead of T_t->k) is clearly worse
    wrong, _ = view_synthesis_loss(images, target, depths[target], K, se3_torch.invert(T_t))
    assert float(wrong) > 10 * float(loss)
    # and so is a wrong depth scale
    scaled, _ = view_synthesis_loss(images, target, depths[target] * 1.5, K, T_t)
    assert float(scaled) > 5 * float(loss)


def test_window_loss_terms_and_per_sample_mean():
    images, depths, adjacent, K = _plane_window(3)
    disps = [1.0 / depths[0]]
    opts = LossOptions(num_scales=1)
    out = window_loss(images, K, disps, adjacent, 0, opts)
    assert set(["loss", "photo", "smooth", "photo_0", "smooth_0", "valid", "per_sample"]) <= set(out)
    assert torch.allclose(out["loss"], out["photo"] + 0.5 * out["smooth"])
    # batch loss = mean of per-sample losses, independent of how the batch is split
    noisy = images + 0.05 * torch.rand(images.shape, generator=torch.Generator().manual_seed(0))
    both = window_loss(torch.cat([images, noisy]), K.expand(2, 3, 3), [torch.cat([disps[0]] * 2)],
                       torch.cat([adjacent] * 2), 0, opts)
    single = window_loss(noisy, K, disps, adjacent, 0, opts)
    assert torch.allclose(both["loss"], (out["loss"] + single["loss"]) / 2, atol=1e-6)


def test_multiscale_loss_sums_scales_with_the_stated_weights():
    images, depths, adjacent, K = _plane_window(3)
    disp0 = 1.0 / depths[0]
    disps = [torch.nn.functional.interpolate(disp0, size=((H + 2 ** s - 1) // 2 ** s, (W + 2 ** s - 1) // 2 ** s),
                                             mode="area") for s in range(4)]
    opts = LossOptions(smooth_weight=0.5, smooth_scale_decay=0.5)
    out = window_loss(images, K, disps, adjacent, 0, opts)
    expect = sum(out[f"photo_{s}"] + 0.5 * 0.5 ** s * out[f"smooth_{s}"] for s in range(4))
    assert torch.allclose(out["loss"], expect, atol=1e-6)
    assert float(out["photo_3"]) < 0.05  # the coarse scales also reconstruct with the GT geometry


def test_second_order_smoothness():
    v, u = torch.meshgrid(torch.arange(10.0), torch.arange(12.0), indexing="ij")
    linear = (0.3 * u + 0.2 * v + 1)[None, None]
    assert float(losses.second_order_smoothness(linear)) < 1e-6
    quad = (0.1 * u ** 2)[None, None]
    # d_xx = 0.2 everywhere, the other second derivatives vanish
    assert float(losses.second_order_smoothness(quad)) == pytest.approx(0.2, abs=1e-5)


def test_edge_aware_smoothness_discounts_image_edges():
    disp = torch.ones(1, 1, 8, 8)
    disp[..., 4:] = 2.0
    flat = torch.zeros(1, 3, 8, 8)
    edge = torch.zeros(1, 3, 8, 8)
    edge[..., 4:] = 1.0
    assert float(losses.edge_aware_smoothness(disp, edge)) < float(losses.edge_aware_smoothness(disp, flat))


def test_ssim_of_identical_images_is_zero():
    x = torch.rand(1, 3, 9, 9, generator=torch.Generator().manual_seed(3))
    assert float(losses.ssim_map(x, x).max()) < 1e-6
    assert float(losses.photometric_error(x, x, ssim=True).max()) < 1e-6
    assert float(losses.photometric_error(x, 1 - x, ssim=True).mean()) > 0.1


def test_min_reprojection_and_automask():
    images, depths, adjacent, K = _plane_window(3)
    T_t = poses_to_target(adjacent, 0)
    plain, _ = view_synthesis_loss(images, 0, depths[0], K, T_t)
    mn, _ = view_synthesis_loss(images, 0, depths[0], K, T_t, LossOptions(min_reprojection=True))
    # the per-pixel minimum over sources is below each source's error, hence below their sum
    assert float(mn) <= float(plain) + 1e-7
    # a static window (every frame the same): auto-masking removes every pixel where the
    # unwarped source explains the target at least as well as a (wrong) warp
    static = images[:, :1].expand(1, 3, 3, H, W).contiguous()
    wrong = se3_torch.vec_to_mat(torch.tensor([[[0.3, 0.0, 0.5, 0.0, 0.05, 0.0]] * 3]))
    _, no_mask = view_synthesis_loss(static, 0, depths[0], K, wrong, LossOptions(min_reprojection=True))
    masked_loss, masked = view_synthesis_loss(static, 0, depths[0], K, wrong, LossOptions(automask=True))
    assert float(masked["valid"]) < 0.05 < float(no_mask["valid"])
    assert float(masked_loss) < 1e-3


def test_zero_photometric_error_on_the_synthetic_world():
    synthetic = pytest.importorskip("lvo.data.synthetic")
    seq = synthetic.SyntheticSequence(0, frames=4, height=64, width=208, texture="normal", lighting="normal",
                                      seed=3)
    rgb, depth = zip(*(seq.render(i) for i in range(3)))
    images = torch.from_numpy(np.stack(rgb).astype(np.float32) / 255.0).permute(0, 3, 1, 2)[None]
    K = torch.from_numpy(np.asarray(seq.intrinsics.K, dtype=np.float32))[None]
    adjacent = torch.from_numpy(se3.relative(seq.poses[:2], seq.poses[1:3]))[None].float()
    T_t = poses_to_target(adjacent, 0)
    d0 = torch.from_numpy(np.asarray(depth[0], dtype=np.float32))[None, None]
    has_depth = d0 > 0  # sky has no depth
    ok = (torch.ones_like(d0) * has_depth).float()
    d_safe = torch.where(has_depth, d0, torch.full_like(d0, 1e3))
    for k in (1, 2):
        warped, valid = inverse_warp(images[:, k], d_safe, T_t[:, k], K)
        # occlusion mask: the source's own depth at the sampled point must match the warped point's depth
        dk = torch.from_numpy(np.asarray(depth[k], dtype=np.float32))[None, None]
        pts = se3_torch.invert(T_t[:, k])[:, :3, :3] @ backproject_depth(d_safe, torch.linalg.inv(K)) \
            + se3_torch.invert(T_t[:, k])[:, :3, 3:4]
        z = pts[:, 2:3].reshape(1, 1, *d0.shape[-2:])
        dk_w, _ = inverse_warp(dk, d_safe, T_t[:, k], K)
        visible = ((dk_w - z).abs() < 0.02 * z).float()
        mask = valid * ok * visible
        err = (warped - images[:, 0]).abs().mean(1, keepdim=True)
        assert float(mask.mean()) > 0.3
        assert float((err * mask).sum() / mask.sum()) < 0.03
        assert float((err * valid * ok).sum() / (valid * ok).sum()) > float((err * mask).sum() / mask.sum())
