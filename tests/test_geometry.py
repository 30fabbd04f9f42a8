"""Geometry against gtsam (an independent implementation) and identities."""
import gtsam
import numpy as np
import torch
from gtsam import Pose3, Rot3

from lvo.geometry import se3, se3_torch
from lvo.geometry.camera import Intrinsics, backproject, backproject_points, project
from lvo.geometry.warp import inverse_warp

rng = np.random.default_rng(0)


def random_pose(scale_t=2.0, scale_r=1.0):
    return se3.vec_to_mat(np.concatenate([rng.normal(0, scale_t, 3), rng.normal(0, scale_r, 3)]))


def test_vec_mat_round_trip_and_layout():
    v = np.array([1.0, -2.0, 0.5, 0.1, -0.3, 0.2])
    T = se3.vec_to_mat(v)
    assert np.allclose(T[:3, 3], v[:3])
    # rotation part is Rodrigues of the axis-angle, as gtsam's Rot3.Expmap
    assert np.allclose(T[:3, :3], Rot3.Expmap(v[3:]).matrix())
    assert np.allclose(se3.mat_to_vec(T), v)
    vs = rng.normal(0, 1, (50, 6))
    small = vs[np.linalg.norm(vs[:, 3:], axis=1) < np.pi - 0.01]
    assert np.allclose(se3.mat_to_vec(se3.vec_to_mat(small)), small, atol=1e-8)
    # round trip of the matrix (axis-angle is unique only for |r| < pi)
    Ts = se3.vec_to_mat(vs)
    assert np.allclose(se3.vec_to_mat(se3.mat_to_vec(Ts)), Ts, atol=1e-9)


def test_compose_invert_relative_against_gtsam():
    for _ in range(20):
        A, B = random_pose(), random_pose()
        pa, pb = Pose3(A), Pose3(B)
        assert np.allclose(se3.compose(A, B), pa.compose(pb).matrix())
        assert np.allclose(se3.invert(A), pa.inverse().matrix())
        # T_i->j = T_w_i^-1 T_w_j is gtsam's between
        assert np.allclose(se3.relative(A, B), pa.between(pb).matrix())


def test_design_equation_composition():
    Tw = [random_pose() for _ in range(3)]
    T01, T12, T02 = se3.relative(Tw[0], Tw[1]), se3.relative(Tw[1], Tw[2]), se3.relative(Tw[0], Tw[2])
    assert np.allclose(se3.compose(T01, T12), T02)
    # a point seen in camera 2 maps into camera 0 by p0 = T_0->2 p2
    p2 = rng.normal(0, 3, 3)
    p_w = se3.transform_points(Tw[2], p2)
    assert np.allclose(se3.transform_points(T02, p2), se3.transform_points(se3.invert(Tw[0]), p_w))


def test_exp_log_against_gtsam():
    for _ in range(20):
        xi = rng.normal(0, 0.8, 6)
        T = se3.exp(xi)
        assert np.allclose(T, Pose3.Expmap(se3.twist_to_gtsam(xi)).matrix(), atol=1e-10)
        assert np.allclose(se3.log(T), xi, atol=1e-8)
        assert np.allclose(se3.twist_from_gtsam(Pose3.Logmap(Pose3(T))), xi, atol=1e-8)
    # near-zero and near-pi rotations
    for w in ([1e-9, 0, 0], [0, np.pi - 1e-5, 0], [0.0, 0.0, 0.0]):
        xi = np.array([0.3, 0.1, -0.2, *w])
        assert np.allclose(se3.exp(se3.log(se3.exp(xi))), se3.exp(xi), atol=1e-6)


def test_batched_numpy():
    Ts = se3.vec_to_mat(rng.normal(0, 1, (7, 6)))
    inv = se3.invert(Ts)
    assert np.allclose(inv @ Ts, np.eye(4), atol=1e-12)
    chained = se3.chain(Ts)
    assert chained.shape == (8, 4, 4)
    assert np.allclose(chained[-1], np.linalg.multi_dot(list(Ts)))


def test_torch_matches_numpy_and_gtsam():
    vs = rng.normal(0, 0.7, (16, 6))
    Tn = se3.vec_to_mat(vs)
    Tt = se3_torch.vec_to_mat(torch.tensor(vs)).numpy()
    assert np.allclose(Tn, Tt, atol=1e-10)
    assert np.allclose(se3_torch.mat_to_vec(torch.tensor(Tn)).numpy(), vs, atol=1e-6)
    assert np.allclose(se3_torch.invert(torch.tensor(Tn)).numpy(), se3.invert(Tn), atol=1e-10)
    xi = rng.normal(0, 0.7, (16, 6))
    Te = se3_torch.exp(torch.tensor(xi)).numpy()
    for k in range(16):
        assert np.allclose(Te[k], Pose3.Expmap(se3.twist_to_gtsam(xi[k])).matrix(), atol=1e-9)
    assert np.allclose(se3_torch.log(torch.tensor(Te)).numpy(), xi, atol=1e-6)


def test_torch_small_angle_gradients_finite():
    v = torch.zeros(2, 6, dtype=torch.float64, requires_grad=True)
    T = se3_torch.vec_to_mat(v)
    T.sum().backward()
    assert torch.isfinite(v.grad).all()
    assert torch.autograd.gradcheck(lambda x: se3_torch.vec_to_mat(x), (torch.randn(3, 6, dtype=torch.float64, requires_grad=True),))


def test_window_composition_matches_product_chain_and_gtsam():
    adj = se3.vec_to_mat(rng.normal(0, 0.3, (2, 4, 6)))  # B=2, n=5
    comp = se3_torch.compose_window(torch.tensor(adj)).numpy()
    for b in range(2):
        acc = Pose3()
        for k in range(4):
            acc = acc.compose(Pose3(adj[b, k]))
            assert np.allclose(comp[b, k], acc.matrix(), atol=1e-10)
    # poses seen from the centre frame
    centre = se3_torch.window_poses_from(torch.tensor(adj), 2).numpy()
    for b in range(2):
        Tw = se3.chain(adj[b])
        for k in range(5):
            assert np.allclose(centre[b, k], se3.relative(Tw[2], Tw[k]), atol=1e-10)


def test_intrinsics_scaling():
    intr = Intrinsics(700.0, 710.0, 600.0, 180.0, 1226, 370)
    r = intr.resized(416, 128)
    assert r.width == 416 and r.height == 128
    assert np.isclose(r.fx, 700 * 416 / 1226) and np.isclose(r.cy, 180 * 128 / 370)
    p = intr.pyramid(2)
    assert np.allclose([p.fx, p.fy, p.cx, p.cy], [175, 177.5, 150, 45])
    c = intr.cropped(10, 20, 100, 50)
    assert (c.cx, c.cy, c.width) == (590, 160, 100)
    f = intr.flipped()
    assert np.isclose(f.cx, 1225 - 600)


def test_backproject_project_round_trip():
    intr = Intrinsics(300.0, 300.0, 100.0, 60.0, 208, 128)
    depth = rng.uniform(1, 50, (128, 208))
    pts = backproject(depth, intr.K)
    uv, z = project(pts, intr.K)
    v, u = np.mgrid[0:128, 0:208]
    assert np.allclose(uv[..., 0], u) and np.allclose(uv[..., 1], v) and np.allclose(z, depth)
    # against gtsam's camera
    cam = gtsam.PinholeCameraCal3_S2(Pose3(), gtsam.Cal3_S2(300.0, 300.0, 0.0, 100.0, 60.0))
    q = backproject_points(np.array([[17.0, 33.0]]), np.array([7.5]), intr.K)[0]
    assert np.allclose(cam.project(q), [17.0, 33.0])
    assert np.allclose(cam.backproject(np.array([17.0, 33.0]), 7.5), q)
    _, zb = project(np.array([[0.0, 0.0, -1.0]]), intr.K)
    assert zb[0] < 0


def _plane_scene(H=64, W=96):
    """A fronto-parallel textured plane: analytic depth and an analytic texture on the plane."""
    K = np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]])

    def texture(X, Y):
        return 0.5 + 0.25 * np.sin(1.3 * X) * np.cos(0.9 * Y) + 0.15 * np.sin(0.4 * X + 0.7 * Y)

    def render(T_w_c, zplane=10.0):
        # ray/plane intersection with the world plane z = zplane
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        R, t = T_w_c[:3, :3], T_w_c[:3, 3]
        rays_w = rays_c @ R.T
        s = (zplane - t[2]) / rays_w[..., 2]
        P = t + s[..., None] * rays_w
        img = texture(P[..., 0], P[..., 1])
        depth = s  # z in camera: rays_c has z = 1
        return img, depth

    return K, render


def test_inverse_warp_reproduces_neighbour_and_masks():
    K, render = _plane_scene()
    T_w_t = np.eye(4)
    T_w_s = se3.vec_to_mat(np.array([0.4, 0.1, 0.3, 0.01, -0.03, 0.02]))
    img_t, depth_t = render(T_w_t)
    img_s, _ = render(T_w_s)
    T_ts = se3.relative(T_w_t, T_w_s)
    to = lambda a: torch.tensor(a, dtype=torch.float32)[None, None]
    warped, valid = inverse_warp(to(img_s), to(depth_t), torch.tensor(T_ts, dtype=torch.float32)[None],
                                 torch.tensor(K, dtype=torch.float32)[None])
    m = valid[0, 0].numpy() > 0
    assert m.mean() > 0.6 and not m.all()  # some pixels leave the source image
    err = np.abs(warped[0, 0].numpy() - img_t)[m].mean()
    ident, _ = inverse_warp(to(img_s), to(depth_t), torch.eye(4)[None], torch.tensor(K, dtype=torch.float32)[None])
    err_id = np.abs(ident[0, 0].numpy() - img_t).mean()
    assert err < 0.005 and err_id > 5 * err
    # points behind the source camera are invalid
    T_behind = se3.vec_to_mat(np.array([0, 0, 20.0, 0, 0, 0]))
    _, valid_b = inverse_warp(to(img_s), to(depth_t), torch.tensor(T_behind, dtype=torch.float32)[None],
                              torch.tensor(K, dtype=torch.float32)[None])
    assert valid_b.sum() == 0


def test_inverse_warp_is_differentiable():
    K, render = _plane_scene(32, 48)
    img, depth = render(np.eye(4))
    src = torch.tensor(img, dtype=torch.float32)[None, None]
    d = torch.tensor(depth, dtype=torch.float32)[None, None].requires_grad_(True)
    v = torch.tensor([[0.2, 0.0, 0.1, 0.0, 0.01, 0.0]], requires_grad=True)
    warped, valid = inverse_warp(src, d, se3_torch.vec_to_mat(v), torch.tensor(K, dtype=torch.float32)[None])
    ((warped - src).abs() * valid).mean().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0
    assert torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0


def test_interpolate_constant_twist():
    xi = np.array([1.0, 0.0, 0.2, 0.0, 0.1, 0.0])
    times = np.arange(10.0)
    poses = np.array([se3.exp(t * xi) for t in times])
    known = [0, 3, 4, 9]
    q = se3.interpolate(times[known], poses[known], times)
    assert np.allclose(q, poses, atol=1e-9)
    # against gtsam's interpolation of Pose3 on the same chart
    A, B = Pose3(poses[3]), Pose3(poses[4])
    mid = se3.interpolate(np.array([0.0, 1.0]), np.array([poses[3], poses[4]]), np.array([0.25]))[0]
    assert np.allclose(mid, A.compose(Pose3.Expmap(0.25 * Pose3.Logmap(A.between(B)))).matrix(), atol=1e-9)
    held = se3.interpolate(np.array([2.0, 5.0]), poses[[2, 5]], np.array([0.0, 7.0]))
    assert np.allclose(held[0], poses[2]) and np.allclose(held[1], poses[5])
