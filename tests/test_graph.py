"""Tests of lvo.graph: window composition, the keyframe smoother and its segments, faults, the depth prior, scale."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import gtsam
from gtsam import Pose3
from gtsam.symbol_shorthand import L, X

from lvo.config import from_dict, validate
from lvo.errors import InputError
from lvo.geometry import se3
from lvo.graph import (
    GraphConfig,
    KeyframeGraph,
    ScaleTracker,
    between_sigmas,
    clean_pose,
    compose_window_gtsam,
    depth_prior_error,
    depth_prior_factor,
    make_robust,
    optimize_window_graph,
    scale_ratio,
    scale_translation,
    window_consistency,
    window_pairs,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def random_pose(rng, rot=0.3, trans=1.0):
    return se3.make(se3.so3_exp(rng.normal(0, rot, 3)), rng.normal(0, trans, 3))


def perturb(T, rng, rot_sigma, trans_sigma):
    return T @ se3.make(se3.so3_exp(rng.normal(0, rot_sigma, 3)), rng.normal(0, trans_sigma, 3))


def drive(n, seed=0, step=1.0):
    """(n, 4, 4) T_w_i of a forward-driving camera (z forward) with gentle turns."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for k in range(1, n):
        w = np.array([rng.normal(0, 0.003), 0.03 * np.sin(k / 15.0), rng.normal(0, 0.002)])
        poses.append(poses[-1] @ se3.make(se3.so3_exp(w), [0.0, 0.0, step]))
    return np.array(poses)


def position_rmse(P, gt):
    return float(np.sqrt(np.mean(np.sum((P[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def window_measurements(gt, window, rng, rot_sigma, trans_sigma):
    """For every keyframe k >= 1: (ids, adjacent) of the window ending at k, each window with its own noise."""
    out = []
    for k in range(1, len(gt)):
        ids = list(range(max(0, k - window + 1), k + 1))
        adj = np.array([perturb(se3.relative(gt[a], gt[a + 1]), rng, rot_sigma, trans_sigma) for a in ids[:-1]])
        out.append((ids, adj))
    return out


def run_windows(gt, windows, cfg, bad=None):
    g = KeyframeGraph(cfg)
    g.add_node(0, gt[0])
    g.update()
    for ids, adj in windows:
        k = ids[-1]
        if bad is not None and k in bad:
            adj = bad[k]
        g.add_node(k, g.pose(k - 1) @ adj[-1])
        g.add_window(ids, adj)
        g.update()
    return g


# ----------------------------------------------------------------------------- window graph
def test_window_composition_matches_numpy_chain_and_se3():
    rng = np.random.default_rng(1)
    adj = np.array([random_pose(rng) for _ in range(4)])
    composed = compose_window_gtsam(adj)
    assert composed.shape == (4, 4, 4)
    for k in range(4):
        ref = np.linalg.multi_dot([np.eye(4), *adj[: k + 1]])
        np.testing.assert_allclose(composed[k], ref, atol=1e-12)
    np.testing.assert_allclose(composed, se3.chain(adj)[1:], atol=1e-12)
    pairs = window_pairs(adj)
    assert len(pairs) == 10
    for (a, b), T in pairs.items():
        np.testing.assert_allclose(T, np.linalg.multi_dot([np.eye(4), *adj[a:b]]), atol=1e-12)
        # T_a->b = T_0->a^-1 T_0->b
        T0a = np.eye(4) if a == 0 else composed[a - 1]
        np.testing.assert_allclose(T, se3.relative(T0a, composed[b - 1]), atol=1e-10)
    batched = compose_window_gtsam(np.stack([adj, adj[::-1]]))
    np.testing.assert_allclose(batched[1], se3.chain(adj[::-1])[1:], atol=1e-12)
    # the window's own pose graph reproduces the composition
    np.testing.assert_allclose(optimize_window_graph(adj), se3.chain(adj), atol=1e-6)


def test_window_composition_matches_torch():
    torch = pytest.importorskip("torch")
    from lvo.geometry.se3_torch import compose_window

    rng = np.random.default_rng(2)
    adj = np.array([[random_pose(rng) for _ in range(4)] for _ in range(3)])
    ref = compose_window(torch.from_numpy(adj)).numpy()
    np.testing.assert_allclose(compose_window_gtsam(adj), ref, atol=1e-5)


def test_graph_room_does_not_import_torch():
    code = "import sys, lvo.graph, lvo.graph.smoother; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_window_consistency_measures_known_errors():
    rng = np.random.default_rng(3)
    C = np.array([random_pose(rng, trans=3.0) for _ in range(5)])
    axis = np.array([0.0, 1.0, 0.0])
    D = C.copy()
    for i in range(5):
        D[i, :3, :3] = C[i, :3, :3] @ se3.so3_exp(axis * np.radians(2.0 * (i + 1)))
        d = rng.normal(size=3)
        D[i, :3, 3] = C[i, :3, 3] + 0.1 * np.linalg.norm(C[i, :3, 3]) * d / np.linalg.norm(d)
    rot, frac = window_consistency(D, C)
    np.testing.assert_allclose(rot, 2.0 * np.arange(1, 6), atol=1e-8)
    np.testing.assert_allclose(frac, 0.1, atol=1e-12)
    r0, f0 = window_consistency(C[0], C[0])
    assert isinstance(r0, float) and abs(r0) < 1e-5 and f0 == 0.0


# ----------------------------------------------------------------------------- noise models
def test_robust_kernels_by_name_and_config_errors():
    base = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    for name in ("cauchy", "Huber", "tukey", "GemanMcClure"):
        m = make_robust(base, name)
        assert isinstance(m, gtsam.noiseModel.Robust)
        # a far outlier is down-weighted relative to the Gaussian
        assert m.loss(100.0) < 0.5 * 100.0 ** 2
    assert make_robust(base, "none") is base
    with pytest.raises(ValueError):
        make_robust(base, "bogus")

    def load(d):
        return from_dict(GraphConfig, d, "run.yaml", "graph.")

    with pytest.raises(InputError, match="run.yaml: graph.kernel: 'bogus' is not one of"):
        load({"kernel": "bogus"})
    with pytest.raises(InputError, match="unknown key graph.no_such_setting"):
        load({"no_such_setting": 1})
    with pytest.raises(InputError, match="graph.rot_sigma: expected a number"):
        load({"rot_sigma": "big"})
    with pytest.raises(InputError, match="graph.rot_sigma must be > 0, got -1"):
        load({"rot_sigma": -1})
    with pytest.raises(InputError, match="graph.segment_frames must be >= 0, got -3"):
        load({"segment_frames": -3})
    with pytest.raises(InputError, match="graph.relinearize_skip must be >= 1"):
        KeyframeGraph(GraphConfig(relinearize_skip=0))
    assert load({"kernel": "huber", "rot_sigma": 0.02}).kernel == "huber"
    validate(GraphConfig())


# ----------------------------------------------------------------------------- keyframe graph
def test_overlapping_windows_beat_chaining_adjacent_measurements():
    gt = drive(80, seed=5)
    rng = np.random.default_rng(6)
    windows = window_measurements(gt, 5, rng, 0.004, 0.04)
    cfg = GraphConfig(rot_sigma=0.004, trans_sigma=0.04, kernel="none")
    g = run_windows(gt, windows, cfg)
    chain = se3.chain(np.array([adj[-1] for _, adj in windows]), gt[0])  # one prediction per step
    err_chain = position_rmse(chain, gt)
    err_isam = position_rmse(g.poses(), gt)
    err_batch = position_rmse(g.optimize_batch(), gt)
    assert g.stats()["factors_committed"] == 1 + 10 * 76 + 4 + 3 + 2 + 1 - 0  # prior + full windows + the ramp-up
    assert err_batch < 0.7 * err_chain, (err_batch, err_chain)
    assert err_isam < 0.8 * err_chain, (err_isam, err_chain)


def test_cauchy_keeps_a_bad_window_from_bending_the_chain():
    gt = drive(40, seed=7)
    rng = np.random.default_rng(8)
    windows = window_measurements(gt, 5, rng, 0.002, 0.02)
    ids, adj = windows[23]                                   # window 20..24
    assert ids == [20, 21, 22, 23, 24]
    wrong = adj.copy()
    wrong[1] = wrong[1] @ se3.make(se3.so3_exp([0.0, 0.5, 0.0]), [3.0, 0.0, -2.0])   # 29 deg, 3.6 m off
    bad = {24: wrong}
    errs = {}
    for kernel in ("cauchy", "none"):
        cfg = GraphConfig(rot_sigma=0.002, trans_sigma=0.02, kernel=kernel)
        g = run_windows(gt, windows, cfg, bad=bad)
        errs[kernel] = (position_rmse(g.poses(), gt), position_rmse(g.optimize_batch(), gt))
    clean = run_windows(gt, windows, GraphConfig(rot_sigma=0.002, trans_sigma=0.02))
    err_clean = position_rmse(clean.optimize_batch(), gt)
    assert errs["none"][1] > 0.5                             # a plain Gaussian is bent by the bad window
    assert errs["cauchy"][1] < 0.2 * errs["none"][1], errs
    assert errs["cauchy"][0] < 0.2 * errs["none"][0], errs
    assert errs["cauchy"][1] < err_clean + 0.05, (errs, err_clean)


def _rz(a):
    return se3.make(se3.so3_exp([0.0, 0.0, a]), [0.0, 0.0, 0.0])


def test_isam2_relinearizes_a_rotation_many_sigmas_from_its_linearization_point():
    """A pose starts 0.08 rad (8 rotation sigmas, but inside the 0.1 general threshold) from its solution;
    a Cauchy between factor and a prior disagree about it.  iSAM2 must reach what Levenberg-Marquardt
    finds (the reference), not stop where the kernel's weight at the starting point puts it."""
    results = {}
    for rot_threshold in (None, 0.1):  # the default (rot_sigma) and the general threshold for rotations too
        cfg = GraphConfig(relinearize_skip=1, relinearize_rot_threshold=rot_threshold)
        g = KeyframeGraph(cfg)
        g.add_node(0, np.eye(4))
        g.add_node(1, _rz(0.08))
        g.add_between(0, 1, np.eye(4))  # Cauchy, rot_sigma 0.01
        g.add_prior(1, _rz(0.05), sigmas=[0.02] * 3 + [0.05] * 3)
        g.update()
        for k in range(2, 25):  # a frame's update at a time, as in a run
            g.add_node(k, g.pose(k - 1))
            g.add_between(k - 1, k, np.eye(4))
            g.update()
        isam = se3.rotation_angle(g.pose(1))
        batch = se3.rotation_angle(g.optimize_batch()[1])
        results[rot_threshold] = (isam, batch)
    isam, batch = results[None]
    assert 0.009 < batch < 0.013, results  # the MAP: nearer the between factor's 0 than the prior's 0.05
    assert abs(isam - batch) < 0.3 * 0.01, results
    stale, _ = results[0.1]
    assert abs(stale - batch) > 1.5 * 0.01, results  # with 0.1 rad the weight stays the starting point's


@pytest.mark.slow
def test_kitti00_length_chain_runs_through_isam2():
    n = 4541
    gt = drive(n, seed=9)
    rng = np.random.default_rng(10)
    g = KeyframeGraph(GraphConfig(rot_sigma=0.002, trans_sigma=0.02))
    g.add_node(0, gt[0])
    chain = [gt[0]]
    last = None
    for k in range(1, n):
        ids = list(range(max(0, k - 4), k + 1))
        adj = np.array([perturb(se3.relative(gt[a], gt[a + 1]), rng, 0.002, 0.02) for a in ids[:-1]])
        chain.append(chain[-1] @ adj[-1])
        g.add_node(k, last @ adj[-1] if last is not None else chain[-1])
        handles = g.add_window(ids, adj)
        assert None not in handles
        last = g.update()
        assert last is not None and np.all(np.isfinite(last))
    s = g.stats()
    assert s["failed_updates"] == 0 and s["rejected_total"] == 0 and s["uncommitted_nodes"] == []
    assert s["factors_committed"] == 1 + 10 * (n - 4) + 4 + 3 + 2 + 1
    P = g.poses()
    assert P.shape == (n, 4, 4) and np.all(np.isfinite(P))
    np.testing.assert_allclose(P[-1], last, atol=1e-9)
    assert position_rmse(P, gt) < position_rmse(np.array(chain), gt)


def test_invalid_input_is_rejected_before_gtsam_and_counted():
    g = KeyframeGraph()
    assert g.add_node(0, np.eye(4))
    nan_pose = np.eye(4)
    nan_pose[0, 3] = np.nan
    assert not g.add_node(1, nan_pose)
    step = se3.make(np.eye(3), [0, 0, 1.0])
    assert g.add_node(1, step)
    assert g.add_between(0, 1, nan_pose) is None
    assert g.add_between(0, 7, step) is None                                  # unknown node
    bad_R = step.copy()
    bad_R[:3, :3] *= 1.2
    assert g.add_between(0, 1, bad_R) is None                                 # not a rotation
    reflect = step.copy()
    reflect[:3, :3] = np.diag([1.0, 1.0, -1.0])
    assert g.add_between(0, 1, reflect) is None                               # det -1
    assert g.add_between(0, 1, step, sigmas=[0.01] * 3 + [np.inf] * 3) is None
    drift = step.copy()
    drift[:3, :3] = se3.so3_exp([0.0, 0.1, 0.0]) + 1e-4                       # small drift: repaired
    h = g.add_between(0, 1, drift)
    assert h is not None and g.stats()["orthonormalized"] == 1
    T_clean, status = clean_pose(drift)
    assert status == "orthonormalized" and np.allclose(T_clean[:3, :3].T @ T_clean[:3, :3], np.eye(3), atol=1e-12)
    adj = np.array([step, nan_pose, step])
    g.add_node(2, step @ step)
    g.add_node(3, step @ step @ step)
    handles = g.add_window([0, 1, 2, 3], adj)
    # pairs (0,1), (0,2), (0,3), (1,2), (1,3), (2,3): those through the NaN step (1->2) are rejected
    assert [h is None for h in handles] == [False, True, True, True, True, False]
    assert g.add_landmark(0, [np.nan, 0, 1]) is False
    s = g.stats()
    assert s["rejected"]["node_non_finite"] == 1 and s["rejected"]["unknown_key"] == 1
    assert s["rejected"]["between_non_finite"] == 1 + 4 and s["rejected"]["between_not_rotation"] == 2
    assert s["rejected"]["bad_sigmas"] == 1 and s["rejected_total"] == 11
    g.update()
    s = g.stats()
    factors = g.isam.getFactorsUnsafe()
    # prior, the repaired 0->1 and the window's 0->1 are in; 2->3 waits (nodes 2, 3 tie to nothing determined)
    assert factors.size() == s["factors_committed"] == 3 and s["factors_pending"] == 1
    assert s["uncommitted_nodes"] == [2, 3]
    for i in range(factors.size()):
        f = factors.at(i)
        if isinstance(f, gtsam.BetweenFactorPose3):
            assert np.all(np.isfinite(f.measured().matrix()))
    assert np.all(np.isfinite(g.poses()))


def test_failed_update_leaves_graph_usable(monkeypatch):
    gt = drive(20, seed=11)
    rng = np.random.default_rng(12)
    windows = window_measurements(gt, 3, rng, 0.002, 0.02)

    def build(inject):
        g = KeyframeGraph(GraphConfig(rot_sigma=0.002, trans_sigma=0.02))
        g.add_node(0, gt[0])
        for ids, adj in windows:
            k = ids[-1]
            g.add_node(k, gt[k])
            g.add_window(ids, adj)
            if inject and k == 10:   # one more factor, whose error raises inside gtsam's update
                h = g.add_between(9, 10, se3.relative(gt[9], gt[10]))

                def explode(this, values, H):
                    raise RuntimeError("simulated gtsam failure")

                monkeypatch.setattr(g._factors[h], "build", lambda graph: gtsam.CustomFactor(
                    gtsam.noiseModel.Isotropic.Sigma(6, 1.0), [X(9), X(10)], explode))
            g.update()
        return g

    clean, faulty = build(False), build(True)
    s = faulty.stats()
    assert s["failed_updates"] == 1 and s["rebuilds"] == 1
    # the failed batch (node 10's window and the bad factor) is dropped and counted; node 10 re-enters later
    assert s["rejected"]["update_failed"] == 3 + 1
    assert "simulated gtsam failure" in faulty.errors[0]
    assert s["uncommitted_nodes"] == [] and faulty.is_committed(10)
    # iSAM2 holds exactly the validated factors kept in Python, the raising one is gone
    assert faulty.isam.getFactorsUnsafe().size() == s["factors_committed"]
    assert s["factors_committed"] == clean.stats()["factors_committed"] - 3
    P = faulty.optimize_batch()
    assert np.all(np.isfinite(P))
    assert position_rmse(P, gt) < 0.1
    np.testing.assert_allclose(P[:10], clean.optimize_batch()[:10], atol=0.05)


# ----------------------------------------------------------------------------- depth prior
def _numeric_jacobians(factor, pose, point, eps=1e-6):
    """Central differences of the factor's unwhitened error on (pose retract, point)."""
    keys = list(factor.keys())

    def err(P, p):
        v = gtsam.Values()
        v.insert(keys[0], P)
        v.insertPoint3(keys[1], p)
        return factor.unwhitenedError(v)

    return [np.array([(err(pose.retract(d), point) - err(pose.retract(-d), point)) / (2 * eps)
                      for d in np.eye(6) * eps]).T,
            np.array([(err(pose, point + d) - err(pose, point - d)) / (2 * eps) for d in np.eye(3) * eps]).T]


def test_depth_prior_jacobians_match_finite_differences():
    rng = np.random.default_rng(15)
    for trial in range(5):
        T = Pose3(random_pose(rng, rot=0.5, trans=2.0))
        p = T.transformFrom(np.array([rng.normal(), rng.normal(), rng.uniform(3, 20)]))
        values = gtsam.Values()
        values.insert(X(0), T)
        values.insertPoint3(L(0), p)
        f = depth_prior_factor(X(0), L(0), 7.5)
        H = [None] * len(f.keys())
        r = depth_prior_error(7.5, f, values, H)
        assert r.shape == (1,) and r[0] == pytest.approx(T.transformTo(p)[2] - 7.5)
        num = _numeric_jacobians(f, T, p)
        for Ha, Hn in zip(H, num):
            assert Ha.shape == Hn.shape
            np.testing.assert_allclose(Ha, Hn, atol=1e-6)
        # and gtsam's linearization carries the same (whitened) Jacobians
        lin = f.linearize(values)
        A, b = lin.jacobian()
        sigma = 0.05 + 0.01 * 7.5 ** 2
        np.testing.assert_allclose(A, np.hstack(num) / sigma, atol=1e-5)


def test_depth_prior_pulls_landmark_depth_in_lm():
    cal = gtsam.Cal3_S2(500.0, 500.0, 0.0, 320.0, 240.0)
    pw = np.array([0.4, -0.3, 6.0])
    uv = gtsam.PinholeCameraCal3_S2(Pose3(), cal).project(pw)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, gtsam.noiseModel.Isotropic.Sigma(2, 1.0), X(0), L(0), cal))
    graph.add(depth_prior_factor(X(0), L(0), 6.0))
    values = gtsam.Values()
    values.insert(X(0), Pose3())
    values.insertPoint3(L(0), np.array([0.2, -0.1, 3.0]))
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    out = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    np.testing.assert_allclose(out.atPoint3(L(0)), pw, atol=1e-4)


# ----------------------------------------------------------------------------- landmarks / BA
def _ba_scene(seed, pixel_noise=0.5):
    """6 keyframes 1 m apart, 60 points 6-15 m ahead; obs[(k, j)] = (noisy uv, true depth)."""
    rng = np.random.default_rng(seed)
    gt = drive(6, seed=seed, step=1.0)
    pts = np.column_stack([rng.uniform(-4, 4, 60), rng.uniform(-2, 2, 60), rng.uniform(6, 15, 60)])
    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    obs = {}
    for k, T in enumerate(gt):
        cam = gtsam.PinholeCameraCal3_S2(Pose3(T), cal)
        for j, p in enumerate(pts):
            pc = se3.transform_points(se3.invert(T), p)
            uv = cam.project(p)
            if pc[2] > 1 and 0 <= uv[0] < 640 and 0 <= uv[1] < 480:
                obs[(k, j)] = (uv + rng.normal(0, pixel_noise, 2), pc[2])
    return gt, pts, obs, rng


@pytest.mark.parametrize("noisy", [False, True])
def test_bundle_adjustment_with_projections_depth_priors_and_between_factors(noisy):
    """Keyframes, landmarks seeded 0.3 m off, projections + depth priors + between factors, incremental
    iSAM2 then batch LM: noise-free data is recovered exactly, noisy data to centimetres."""
    gt, pts, obs, rng = _ba_scene(16, pixel_noise=0.5 if noisy else 0.0)
    cfg = GraphConfig(rot_sigma=0.005, trans_sigma=0.05, pixel_sigma=0.5, depth_sigma_a=0.02, depth_sigma_b=0.001)
    g = KeyframeGraph(cfg, calibration=K)
    seen = set()
    for k in range(len(gt)):
        guess = gt[0] if k == 0 else g.pose(k - 1) @ perturb(se3.relative(gt[k - 1], gt[k]), rng, 0.02, 0.1)
        g.add_node(k, guess)
        if k > 0:
            rel = se3.relative(gt[k - 1], gt[k])
            g.add_between(k - 1, k, perturb(rel, rng, 0.005, 0.05) if noisy else rel)
        for (kk, j), (uv, depth) in obs.items():
            if kk != k:
                continue
            if j not in seen:
                g.add_landmark(j, pts[j] + rng.normal(0, 0.3, 3))
                seen.add(j)
                g.add_depth_prior(k, j, depth * (1 + rng.normal(0, 0.01)) if noisy else depth)
            g.add_projection(k, j, uv)
        g.update()
    s = g.stats()
    assert s["failed_updates"] == 0 and s["rejected_total"] == 0 and s["variables_pending"] == 0
    assert s["factors_committed"] == 1 + 5 + 2 * len(obs) - (len(obs) - len(pts))
    tol_isam, tol_batch, tol_pts = (0.1, 0.04, 0.05) if noisy else (0.1, 1e-6, 1e-6)
    for P, tol in ((g.poses(), tol_isam), (g.optimize_batch(), tol_batch)):
        assert np.max(np.linalg.norm(P[:, :3, 3] - gt[:, :3, 3], axis=1)) < tol
        assert np.degrees(np.max(se3.rotation_angle(np.swapaxes(P[:, :3, :3], 1, 2) @ gt[:, :3, :3]))) < 300 * tol
    ids, X_l = g.landmarks(source="batch")
    assert len(ids) == len(pts)
    assert np.median(np.linalg.norm(X_l - pts[ids], axis=1)) < tol_pts


def test_monocular_first_update_is_buffered_until_determined():
    gt, pts, obs, rng = _ba_scene(17)
    g = KeyframeGraph(GraphConfig(pixel_sigma=0.5), calibration=K)
    g.add_node(0, gt[0])
    g.add_node(1, gt[1] @ se3.make(np.eye(3), [0.05, 0.0, 0.05]))
    vis = [j for j in range(len(pts)) if (0, j) in obs and (1, j) in obs][:8]
    for j in vis:
        g.add_landmark(j, pts[j] * 1.1)
        g.add_projection(0, vis and j, obs[(0, j)][0])
    # one view per landmark, no depth: only node 0 is determined
    assert g.update() is not None and g.is_committed(0) and not g.is_committed(1)
    assert g.stats()["variables_pending"] == len(vis)
    for j in vis[:2]:
        g.add_projection(1, j, obs[(1, j)][0])
    g.update()
    assert not g.is_committed(1)               # a monocular two-view without scale stays buffered
    for j in vis:
        g.add_depth_prior(0, j, obs[(0, j)][1])
    for j in vis[2:]:
        g.add_projection(1, j, obs[(1, j)][0])
    pose1 = g.update()                         # depth priors fix the landmarks, then >= 3 projections fix node 1
    s = g.stats()
    assert s["failed_updates"] == 0 and s["variables_pending"] == 0 and g.is_committed(1)
    assert np.linalg.norm(pose1[:3, 3] - gt[1, :3, 3]) < 0.05


def test_projection_of_a_point_behind_the_camera_is_rejected():
    g = KeyframeGraph(calibration=K)
    g.add_node(0, np.eye(4))
    g.add_landmark(0, [0.0, 0.0, -5.0])
    assert g.add_projection(0, 0, [320.0, 240.0]) is None
    assert g.add_depth_prior(0, 0, float("nan")) is None
    assert g.stats()["rejected"] == {"behind_camera": 1, "depth_non_finite": 1}


# ----------------------------------------------------------------------------- scale
def test_scale_ratio_recovers_known_scale_with_outliers():
    rng = np.random.default_rng(18)
    t_net = rng.normal(0, 1, (30, 3))
    t_geo = 2.5 * t_net * (1 + rng.normal(0, 0.01, (30, 1)))
    t_geo[3] *= 7.0
    t_geo[11] *= 0.1
    t_net[5] = 0.0                                   # no motion: skipped
    assert scale_ratio(t_net, t_geo) == pytest.approx(2.5, rel=0.01)
    poses_net = np.array([se3.make(np.eye(3), t) for t in t_net])
    poses_geo = np.array([se3.make(np.eye(3), t) for t in t_geo])
    assert scale_ratio(poses_net, poses_geo) == pytest.approx(2.5, rel=0.01)
    assert scale_ratio(np.zeros((3, 3)), np.ones((3, 3))) is None
    tr = ScaleTracker(window=10, min_pairs=3)
    assert tr.scale == 1.0
    for a, b in zip(t_net, t_geo):
        tr.observe(a, b)
    assert len(tr) == 10 and tr.scale == pytest.approx(2.5, rel=0.02)
    T = scale_translation(poses_net[0], 2.0)
    np.testing.assert_allclose(T[:3, 3], 2 * t_net[0])
    np.testing.assert_allclose(T[:3, :3], np.eye(3))


def test_add_window_translation_scale_scales_only_translations():
    rng = np.random.default_rng(20)
    adj = np.array([random_pose(rng, rot=0.1) for _ in range(2)])
    g = KeyframeGraph()
    for k in range(3):
        g.add_node(k, np.eye(4) if k == 0 else se3.chain(adj)[k])
    handles = g.add_window([0, 1, 2], adj, translation_scale=2.0)
    assert None not in handles and len(handles) == 3
    g.update()
    factors = g.isam.getFactorsUnsafe()
    T02 = [factors.at(i).measured().matrix() for i in range(factors.size())
           if isinstance(factors.at(i), gtsam.BetweenFactorPose3) and list(factors.at(i).keys()) == [X(0), X(2)]]
    assert len(T02) == 1
    np.testing.assert_allclose(T02[0], scale_translation(adj[0] @ adj[1], 2.0), atol=1e-12)


def _two_view_graph(factorization, baseline):
    """Two cameras held by priors ``baseline`` apart, sideways, and points 10 m ahead seen by both: a
    baseline of 1e-4 m leaves each point's depth with ~1e-5 of the information across it."""
    g = KeyframeGraph(GraphConfig(factorization=factorization), calibration=K)
    poses = [np.eye(4), se3.make(np.eye(3), [baseline, 0.0, 0.0])]
    pts = np.array([[0.3, -0.2, 10.0], [-1.0, 0.5, 12.0], [2.0, 1.0, 9.0]])
    for i, T in enumerate(poses):
        g.add_node(i, T, prior=True)
    for j, p in enumerate(pts):
        g.add_landmark(j, p + [0.0, 0.0, 0.5])
        for i, T in enumerate(poses):
            q = se3.invert(T)[:3, :3] @ p + se3.invert(T)[:3, 3]
            g.add_projection(i, j, (K @ q)[:2] / q[2])
    g.update()
    return g


def test_auto_factorization_goes_on_with_qr_where_cholesky_is_indeterminate():
    wide = {f: _two_view_graph(f, 1.0) for f in ("auto", "QR")}
    assert wide["auto"].stats()["factorization"] == "CHOLESKY" and wide["auto"].stats()["qr_switches"] == 0
    for f, g in wide.items():
        assert g.stats()["failed_updates"] == 0 and g.is_committed(1)
        np.testing.assert_allclose(g.landmarks()[1], wide["QR"].landmarks()[1], atol=1e-6)

    narrow = {f: _two_view_graph(f, 1e-4) for f in ("auto", "QR", "CHOLESKY")}
    assert narrow["CHOLESKY"].stats()["failed_updates"] == 1           # Cholesky alone drops the batch
    assert narrow["CHOLESKY"].stats()["rejected"]["update_failed"] > 0
    s = narrow["auto"].stats()
    assert s["failed_updates"] == 0 and s["rejected_total"] == 0 and s["qr_switches"] == 1
    assert s["factorization"] == "QR" and s["variables_pending"] == 0 and len(narrow["auto"].landmarks()[0]) == 3
    # the same batch solved with QR from the start gives the same estimate
    np.testing.assert_allclose(narrow["auto"].landmarks()[1], narrow["QR"].landmarks()[1], atol=1e-9)
    np.testing.assert_allclose(narrow["auto"].poses(), narrow["QR"].poses(), atol=1e-9)


def test_auto_factorization_switch_keeps_what_was_committed():
    """The indeterminate batch comes after a committed one: QR is rebuilt from the committed factors
    and solves the new batch too; nothing is dropped, and the estimate is QR's from the start."""
    graphs = {}
    for f in ("auto", "QR", "CHOLESKY"):
        g = _two_view_graph(f, 1.0)
        assert g.stats()["factorization"] == ("QR" if f == "QR" else "CHOLESKY")
        T2 = se3.make(np.eye(3), [1.0 + 1e-4, 0.0, 0.0])   # a third camera 0.1 mm from the second
        g.add_node(2, T2, prior=True)
        for j, p in enumerate(np.array([[0.4, -0.1, 11.0], [-0.9, 0.6, 13.0], [2.1, 1.1, 10.0]])):
            g.add_landmark(10 + j, p + [0.0, 0.0, 0.5])
            for i, T in ((1, se3.make(np.eye(3), [1.0, 0.0, 0.0])), (2, T2)):
                q = se3.invert(T)[:3, :3] @ p + se3.invert(T)[:3, 3]
                g.add_projection(i, 10 + j, (K @ q)[:2] / q[2])
        g.update()
        graphs[f] = g
    assert graphs["CHOLESKY"].stats()["rejected"].get("update_failed", 0) > 0
    s = graphs["auto"].stats()
    assert (s["qr_switches"], s["failed_updates"], s["rejected_total"], s["factorization"]) == (1, 0, 0, "QR")
    assert s["variables_pending"] == 0 and s["factors_committed"] == graphs["QR"].stats()["factors_committed"]
    np.testing.assert_allclose(graphs["auto"].poses(), graphs["QR"].poses(), atol=1e-8)
    np.testing.assert_allclose(graphs["auto"].landmarks()[1], graphs["QR"].landmarks()[1], atol=1e-6)
