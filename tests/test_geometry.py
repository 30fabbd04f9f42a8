"""Geometry against gtsam (an independent implementation) and identities."""
import gtsam
import numpy as np
import pytest
import torch
from gtsam import Pose3, Rot3
from scipy.linalg import expm
from scipy.spatial.transform import Rotation, Slerp

from lvo.geometry import se3, se3_torch
from lvo.geometry.camera import Intrinsics, backproject, backproject_points, project
from lvo.geometry.warp import inverse_warp

rng = np.random.default_rng(0)


def _hat(xi):
    """Twist [v, w] -> its 4x4 matrix in se(3), for scipy's generic matrix exponential."""
    H = np.zeros((4, 4))
    H[:3, :3] = [[0.0, -xi[5], xi[4]], [xi[5], 0.0, -xi[3]], [-xi[4], xi[3], 0.0]]
    H[:3, 3] = xi[:3]
    return H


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
        # the matrix exponential of the twist's 4x4 form is a second, independent reference
        assert np.allclose(T, expm(_hat(xi)), atol=1e-12)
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
    # against gtsam's interpolation of Pose3 on the same chart (Pose3.slerp: constant twist)
    A, B = Pose3(poses[3]), Pose3(poses[4])
    mid = se3.interpolate(np.array([0.0, 1.0]), np.array([poses[3], poses[4]]), np.array([0.25]))[0]
    assert np.allclose(mid, A.slerp(0.25, B).matrix(), atol=1e-12)
    held = se3.interpolate(np.array([2.0, 5.0]), poses[[2, 5]], np.array([0.0, 7.0]))
    assert np.allclose(held[0], poses[2]) and np.allclose(held[1], poses[5])


def _axis(seed):
    a = np.random.default_rng(seed).normal(size=3)
    return a / np.linalg.norm(a)


# angles at the two ends of the range, where closed forms need their special cases
EDGE_ANGLES = [0.0, 1e-12, 1e-9, 1e-7, 1e-5, 0.5, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9]


@pytest.mark.parametrize("theta", EDGE_ANGLES)
def test_so3_near_zero_and_pi_against_gtsam(theta):
    for seed in range(3):
        w = theta * _axis(seed)
        R_ref = Rot3.Expmap(w).matrix()
        assert np.allclose(se3.so3_exp(w), R_ref, rtol=0, atol=1e-15)
        # below pi the axis-angle is unique: log recovers w itself
        assert np.allclose(se3.so3_log(R_ref), w, rtol=0, atol=1e-12)
        assert np.allclose(se3.so3_log(R_ref), Rot3.Logmap(Rot3(R_ref)), rtol=0, atol=1e-12)
        # the trace formula's documented accuracy at the ends of arccos' range (~sqrt(4 eps))
        assert abs(se3.rotation_angle(R_ref) - theta) < 5e-8
        assert abs(se3.rotation_angle(se3.make(R_ref, [1.0, 2.0, 3.0])) - theta) < 5e-8
        # SE(3): gtsam's tangent, and scipy's independent exponential
        xi = np.array([0.3, -0.1, 0.2, *w])
        T = se3.exp(xi)
        assert np.allclose(T, expm(_hat(xi)), rtol=0, atol=1e-12)
        # gtsam's Pose3.Logmap loses about 3e-8 (relative to |v|) within ~1e-2 rad of pi
        assert np.allclose(se3.log(T), xi, rtol=0, atol=1e-7 if theta > np.pi - 1e-2 else 1e-12)
        assert np.allclose(se3.mat_to_vec(se3.vec_to_mat(np.r_[1.0, 2.0, 3.0, w])), np.r_[1.0, 2.0, 3.0, w],
                           rtol=0, atol=1e-12)


def test_so3_at_pi_exactly():
    # at pi, w and -w are the same rotation: compare matrices, and the angle
    for seed in range(3):
        R = Rot3.Expmap(np.pi * _axis(seed)).matrix()
        w = se3.so3_log(R)
        assert np.isclose(np.linalg.norm(w), np.pi, rtol=0, atol=1e-12)
        assert np.allclose(se3.so3_exp(w), R, atol=1e-12)
        assert abs(se3.rotation_angle(R) - np.pi) < 5e-8
        xi = np.array([0.3, -0.1, 0.2, *(np.pi * _axis(seed))])
        assert np.allclose(se3.exp(se3.log(se3.exp(xi))), se3.exp(xi), atol=1e-12)


def test_batched_shapes_match_per_element_gtsam():
    vs = np.random.default_rng(3).normal(0, 1.0, (2, 5, 6))
    Ts = se3.vec_to_mat(vs)
    assert Ts.shape == (2, 5, 4, 4)
    xis = np.random.default_rng(4).normal(0, 0.8, (2, 5, 6))
    Te = se3.exp(xis)
    assert Te.shape == (2, 5, 4, 4)
    for b in range(2):
        for k in range(5):
            v = vs[b, k]
            assert np.allclose(Ts[b, k], Pose3(Rot3.Expmap(v[3:]), v[:3]).matrix(), atol=1e-13)
            assert np.allclose(Te[b, k], Pose3.Expmap(se3.twist_to_gtsam(xis[b, k])).matrix(), atol=1e-13)
    rot = Ts[..., :3, :3]
    ref_log = np.array([[Rot3.Logmap(Rot3(R)) for R in row] for row in rot])
    assert se3.so3_log(rot).shape == (2, 5, 3) and np.allclose(se3.so3_log(rot), ref_log, atol=1e-12)
    assert np.allclose(se3.mat_to_vec(Ts)[..., 3:], ref_log, atol=1e-12)
    assert np.allclose(se3.mat_to_vec(Ts)[..., :3], vs[..., :3])
    assert np.allclose(se3.rotation_angle(Ts), np.linalg.norm(ref_log, axis=-1), atol=1e-12)
    assert np.allclose(se3.rotation_angle(rot), np.linalg.norm(ref_log, axis=-1), atol=1e-12)
    ref_twist = np.array([[se3.twist_from_gtsam(Pose3.Logmap(Pose3(T))) for T in row] for row in Te])
    assert se3.log(Te).shape == (2, 5, 6) and np.allclose(se3.log(Te), ref_twist, atol=1e-12)
    assert np.allclose(se3.so3_exp(vs[..., 3:]), rot)
    # a leading dimension of zero
    assert se3.so3_log(np.zeros((0, 3, 3))).shape == (0, 3)
    assert se3.exp(np.zeros((0, 6))).shape == (0, 4, 4) and se3.log(np.zeros((0, 4, 4))).shape == (0, 6)


def test_log_projects_a_non_orthonormal_rotation():
    # e.g. a pose read from a text file with 6-digit precision: the log is that of the nearest rotation
    rng_l = np.random.default_rng(5)
    R = Rot3.Expmap(rng_l.normal(0, 1, 3)).matrix() + rng_l.normal(0, 1e-6, (3, 3))
    assert np.allclose(se3.so3_log(R), Rot3.Logmap(Rot3.ClosestTo(R)), rtol=0, atol=1e-13)


def test_non_finite_and_bad_shapes():
    R = np.eye(3)[None].repeat(3, 0)
    R[1, 0, 0] = np.nan
    w = se3.so3_log(R)
    assert np.isnan(w[1]).all() and np.allclose(w[[0, 2]], 0.0)
    assert np.isnan(se3.so3_exp(np.array([np.nan, 0.0, 0.0]))).all()
    o = se3.orthonormalize(R)
    assert np.isnan(o[1]).all() and np.allclose(o[[0, 2]], np.eye(3))
    assert np.isnan(se3.rotation_angle(R)[1])
    with pytest.raises(ValueError):
        se3.so3_log(np.diag([1.0, 1.0, -1.0]))  # a reflection has no axis-angle
    for f, bad in ((se3.so3_exp, np.zeros(4)), (se3.so3_log, np.zeros((3, 4))), (se3.exp, np.zeros(3)),
                   (se3.log, np.zeros((3, 4))), (se3.vec_to_mat, np.zeros(3)), (se3.mat_to_vec, np.zeros((3, 3))),
                   (se3.orthonormalize, np.zeros(3))):
        with pytest.raises(ValueError):
            f(bad)


def test_orthonormalize_is_the_nearest_rotation():
    rng_o = np.random.default_rng(6)
    for sign in (1.0, -1.0):
        M = np.diag([1.0, 1.0, sign]) @ (Rot3.Expmap(rng_o.normal(0, 1, 3)).matrix() + rng_o.normal(0, 0.05, (3, 3)))
        # independent reference: U diag(1, 1, det(U V^T)) V^T from numpy's SVD
        U, _, Vt = np.linalg.svd(M)
        ref = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        out = se3.orthonormalize(M)
        assert np.allclose(out, ref, atol=1e-12)
        assert np.allclose(out.T @ out, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(out), 1.0)
        if sign > 0:  # scipy projects the same way (it refuses negative determinants)
            assert np.allclose(out, Rotation.from_matrix(M).as_matrix(), atol=1e-12)
        # no sampled rotation is closer
        others = Rotation.from_rotvec(rng_o.normal(0, 0.05, (200, 3))).as_matrix() @ out
        assert (np.linalg.norm(others - M, axis=(1, 2)) >= np.linalg.norm(out - M) - 1e-12).all()
    batch = np.stack([M, M + 0.01, M.T])
    assert np.allclose(se3.orthonormalize(batch), [se3.orthonormalize(x) for x in batch])


def test_interpolate_rotation_is_slerp_translation_is_the_screw():
    rng_i = np.random.default_rng(7)
    known_t = np.array([0.0, 0.4, 1.0, 2.5])
    known_T = se3.vec_to_mat(rng_i.normal(0, 1.0, (4, 6)))
    query_t = np.array([-1.0, 0.0, 0.1, 0.4, 0.7, 0.99, 1.0, 1.7, 2.5, 3.0])
    out = se3.interpolate(known_t, known_T, query_t)
    inside = (query_t >= known_t[0]) & (query_t <= known_t[-1])
    # rotations: scipy's Slerp over the known rotations, computed independently
    slerp = Slerp(known_t, Rotation.from_matrix(known_T[:, :3, :3]))
    assert np.allclose(out[inside, :3, :3], slerp(query_t[inside]).as_matrix(), atol=1e-12)
    # whole poses: gtsam's Pose3.slerp on each segment
    for q, t in enumerate(query_t):
        if not inside[q]:
            continue
        i = min(np.searchsorted(known_t, t, side="right") - 1, len(known_t) - 2)
        a = (t - known_t[i]) / (known_t[i + 1] - known_t[i])
        ref = Pose3(known_T[i]).slerp(a, Pose3(known_T[i + 1])).matrix()
        assert np.allclose(out[q], ref, atol=1e-12)
    # held outside the range; exact at the known times
    assert np.array_equal(out[0], known_T[0]) and np.array_equal(out[-1], known_T[-1])
    for t, T in zip(known_t, known_T):
        assert np.allclose(out[query_t == t], T, atol=1e-12)
    # the screw's translation is not the straight line when the segment rotates
    mid = se3.interpolate(known_t[:2], known_T[:2], np.array([0.2]))[0]
    assert np.linalg.norm(mid[:3, 3] - known_T[:2, :3, 3].mean(0)) > 1e-3
    with pytest.raises(ValueError):
        se3.interpolate(np.zeros(0), np.zeros((0, 4, 4)), np.zeros(1))
