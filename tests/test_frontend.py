"""Front end: ORB matching, the Algorithm-1 initializer and PnP tracking against ground truth.

References: the synthetic world's exact depth and poses (lvo.data.synthetic) and the real
KITTI sample's ground-truth poses (epipolar geometry).
"""
import dataclasses
import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from lvo.data.frames import Frame
from lvo.data.kitti import KittiOdometrySequence
from lvo.data.synthetic import SyntheticSequence
from lvo.frontend import (FrameFeatures, Features, FrontendConfig, TrackerConfig, Initializer, OrbDetector, Tracker,
                          guided_match, match_descriptors, pnp_ransac, pnp_refine, prepare_frame, sample_depth)
from lvo.frontend.features import lexsort_int
from lvo.geometry import se3
from lvo.geometry.camera import backproject_points

H, W = 192, 640
N_FRAMES = 22
# The front end's unit tests are sized for 1,500 features and frequent keyframes; lvo-run's defaults
# (1,000 features, keyframes every few metres) are tested end to end in test_pipeline.py.
FE = FrontendConfig(size=(H, W), n_features=1500)
TR = TrackerConfig(keyframe_min_inliers=100, keyframe_baseline_ratio=0.08, keyframe_max_interval=10,
                   max_landmarks=4000)


class GTDepth:
    """Depth function returning the synthetic ground truth of a known image (keyed by its bytes)."""

    def __init__(self, frames, scale=1.0):
        self.table = {self.key(f.image): f.depth for f in frames}
        self.scale = scale
        self.calls = 0

    @staticmethod
    def key(img):
        return hashlib.blake2b(np.ascontiguousarray(img, np.float32).tobytes(), digest_size=16).digest()

    def __call__(self, img):
        self.calls += 1
        return self.table[self.key(img)] * self.scale


@pytest.fixture(scope="module")
def synth():
    seq = SyntheticSequence(9, N_FRAMES, H, W, seed=0)
    frames = [seq.frame(i) for i in range(N_FRAMES)]
    return seq, frames


@pytest.fixture(scope="module")
def kitti_seq(kitti_mini):
    return KittiOdometrySequence(kitti_mini, "seq1")


def _angle_deg(a, b):
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _rot_err_deg(T_a, T_b):
    return float(np.degrees(se3.rotation_angle(se3.invert(T_a) @ T_b)))


def _black(frame, value=0.0):
    img = np.full_like(frame.image, value)
    return Frame(frame.index, frame.timestamp, img, np.full(frame.gray.shape, int(value * 255), np.uint8),
                 frame.intrinsics, "", None)


# ----------------------------------------------------------------------------- matching
def test_matches_agree_with_synthetic_geometry(synth):
    seq, frames = synth
    det = OrbDetector(FE)
    a, b = (prepare_frame(frames[i], FE, det) for i in (3, 4))
    assert len(a.features) > 800
    # keypoints are spread over the image (bucketed): every column quarter holds some
    quarters = np.histogram(a.features.uv[:, 0], bins=4, range=(0, W))[0]
    assert quarters.min() > 0.1 * len(a.features)
    pairs = match_descriptors(a.features.descriptors, b.features.descriptors)
    assert len(pairs) > 150
    K = a.intrinsics.K
    z, valid = sample_depth(frames[3].depth.astype(np.float64), a.features.uv[pairs[:, 0]], W, H)
    p_a = backproject_points(a.features.uv[pairs[:, 0]][valid], z[valid], K)
    T_b_a = se3.relative(seq.poses[4], seq.poses[3])  # p_b = T_b->a p_a
    p_b = se3.transform_points(T_b_a, p_a)
    uv_pred = (p_b[:, :2] / p_b[:, 2:]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    err = np.linalg.norm(uv_pred - b.features.uv[pairs[:, 1]][valid], axis=1)
    assert valid.sum() > 100
    assert np.mean(err < 3.0) > 0.9, np.median(err)


def _random_scene(rng, n=400, outliers=0.3, noise=0.5):
    K = np.array([[240.0, 0, 208], [0, 240.0, 64], [0, 0, 1]])
    T_w_c = se3.vec_to_mat(np.array([0.3, -0.1, 1.2, 0.02, -0.05, 0.01]))
    pc = np.c_[rng.uniform(-12, 12, n), rng.uniform(-3, 3, n), rng.uniform(4, 40, n)]
    uv = pc[:, :2] / pc[:, 2:] * 240.0 + [208, 64] + rng.normal(0, noise, (n, 2))
    bad = rng.random(n) < outliers
    uv[bad] += rng.uniform(8, 40, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    return K, T_w_c, se3.transform_points(T_w_c, pc), uv, bad


def test_pnp_ransac_and_refine_recover_the_pose():
    rng = np.random.default_rng(3)
    K, T_true, pts, uv, bad = _random_scene(rng)
    T, inl = pnp_ransac(pts, uv, K, 2.5, 200)
    assert T is not None and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.05
    assert _rot_err_deg(T, T_true) < 0.1
    assert np.mean(inl[~bad]) > 0.95 and not np.any(inl[bad])
    # refinement without RANSAC from a pose several pixels off (0.15 m, 0.5 deg)
    off = T_true @ se3.vec_to_mat(np.array([0.1, 0.05, -0.1, 0.004, 0.006, -0.003]))
    T2, inl2 = pnp_refine(pts, uv, K, off, 2.5, 30)
    assert T2 is not None and np.linalg.norm(T2[:3, 3] - T_true[:3, 3]) < 0.05
    assert _rot_err_deg(T2, T_true) < 0.1
    assert np.mean(inl2[~bad]) > 0.95 and not np.any(inl2[bad])
    # too far off: no pose rather than a wrong one
    lost = T_true @ se3.vec_to_mat(np.array([3.0, 0.0, 0.0, 0.0, 0.3, 0.0]))
    assert pnp_refine(pts, uv, K, lost, 2.5, 30)[0] is None


def test_relative_pose_refinement_reaches_the_optimum_numerical_derivatives_reach():
    """The two-view refinement with its exact Jacobian lands where scipy's least squares with
    finite-difference derivatives of the same Sampson distances lands (the independent reference),
    much closer to the true motion than the perturbed start."""
    from scipy.optimize import least_squares

    from lvo.frontend.geometry import refine_relative_pose, sampson_errors

    rng = np.random.default_rng(11)
    K = np.array([[718.9, 0, 607.2], [0, 718.9, 185.2], [0, 0, 1.0]])
    for trial in range(3):
        T = se3.vec_to_mat(np.r_[rng.normal(0, 0.1, 2), 1.0, rng.normal(0, 0.03, 3)])
        T[:3, 3] /= np.linalg.norm(T[:3, 3])
        pa = np.c_[rng.uniform(-15, 15, 400), rng.uniform(-3, 3, 400), rng.uniform(5, 50, 400)]
        pb = se3.transform_points(se3.invert(T), pa)
        uva = pa[:, :2] / pa[:, 2:] * K[0, 0] + K[:2, 2]
        uvb = pb[:, :2] / pb[:, 2:] * K[0, 0] + K[:2, 2] + rng.normal(0, 0.7, (400, 2))
        start = T @ se3.vec_to_mat(np.r_[0.02, -0.01, 0.0, 0.004, -0.003, 0.005])
        start[:3, 3] /= np.linalg.norm(start[:3, 3])
        refined = refine_relative_pose(start, uva, uvb, K)

        def fun(x):  # the same 5 degrees of freedom, on the rotation vector and a translation direction
            Tx = start @ se3.vec_to_mat(np.r_[0.0, 0.0, 0.0, x[:3]])
            Tx[:3, 3] = start[:3, 3] + x[3:6]
            Tx[:3, 3] /= np.linalg.norm(Tx[:3, 3])
            return sampson_errors(Tx, uva, uvb, K)

        ref = least_squares(fun, np.zeros(6), loss="huber", f_scale=1.0, x_scale=1.0, max_nfev=400)
        T_ref = start @ se3.vec_to_mat(np.r_[0.0, 0.0, 0.0, ref.x[:3]])
        T_ref[:3, 3] = start[:3, 3] + ref.x[3:6]
        T_ref[:3, 3] /= np.linalg.norm(T_ref[:3, 3])
        assert _rot_err_deg(refined, T_ref) < 1e-3, trial
        assert np.degrees(np.arccos(min(1.0, refined[:3, 3] @ T_ref[:3, 3]))) < 1e-2, trial
        assert _rot_err_deg(refined, T) < 0.2 * _rot_err_deg(start, T), trial


def test_pnp_ransac_survives_a_consensus_set_epnp_cannot_fit():
    """353 guided matches of TUM fr1/rpy frame 198 against its depth-seeded map (recorded from
    ``lvo-run`` with RANSAC seed 2; points 0.05-36 m from the camera).  OpenCV's pose is its final
    EPnP fit to the RANSAC consensus set, which explains about 15 of its 225; refined from there,
    9 of 10 seeds lost the frame.  pnp_ransac solves the set again (SQPnP) and keeps the pose that
    explains it, on every seed."""
    import cv2

    from lvo.frontend.geometry import reprojection_errors

    d = np.load(Path(__file__).parent / "data" / "tum_rpy_pnp_epnp_trap.npz")
    P, U, K = d["points_w"].astype(np.float64), d["uv"].astype(np.float64), d["K"]
    # the premise: OpenCV's RANSAC pose explains a small part of its own consensus set
    ok, rvec, tvec, inl = cv2.solvePnPRansac(P[:, None], U[:, None], K, None, iterationsCount=200,
                                             reprojectionError=2.5, confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    R, _ = cv2.Rodrigues(rvec)
    T_cv = se3.invert(np.r_[np.c_[R, tvec], [[0, 0, 0, 1]]])
    assert ok and np.sum(reprojection_errors(P, U, T_cv, K) < 2.5) < 0.2 * len(inl)
    poses = []
    for seed in range(10):
        T, mask = pnp_ransac(P, U, K, 2.5, 200, rng=np.random.default_rng(seed))
        assert T is not None and mask.sum() >= 230
        poses.append(T)
    for T in poses[1:]:  # one pose, whatever the seed
        assert np.linalg.norm(T[:3, 3] - poses[0][:3, 3]) < 2e-3 and _rot_err_deg(T, poses[0]) < 0.1


def test_guided_match_finds_the_true_keypoint_among_dense_distractors():
    rng = np.random.default_rng(5)
    n = 300
    true_uv = rng.uniform([20, 20], [396, 108], (n, 2))
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    # every true keypoint sits among 40 random neighbours within 12 px
    d_uv = (true_uv[:, None] + rng.uniform(-12, 12, (n, 40, 2))).reshape(-1, 2)
    d_desc = rng.integers(0, 256, (n * 40, 32), dtype=np.uint8)
    noisy = desc.copy()
    flip = rng.integers(0, 32, (n, 3))
    np.put_along_axis(noisy, flip, np.take_along_axis(noisy, flip, 1) ^ 1, 1)
    feats = Features(np.r_[true_uv, d_uv], np.r_[noisy, d_desc], np.zeros(n * 41, int), np.zeros(n * 41, np.float32))
    pred = true_uv + rng.normal(0, 2.0, (n, 2))
    pairs = guided_match(pred, desc, feats, radius=8.0)
    assert len(pairs) > 0.9 * n
    assert np.all(pairs[:, 0] == pairs[:, 1])            # each item found its own keypoint
    # a prediction farther off than the radius finds nothing
    assert len(guided_match(true_uv + 30.0, desc, Features(true_uv, noisy, np.zeros(n, int), np.zeros(n, np.float32)),
                            radius=8.0)) == 0


def test_matches_satisfy_kitti_epipolar_geometry(kitti_seq):
    gt = kitti_seq.ground_truth.poses
    fe = FrontendConfig(n_features=1500)
    det = OrbDetector(fe)
    a, b = (prepare_frame(kitti_seq[i], fe, det) for i in (0, 1))
    pairs = match_descriptors(a.features.descriptors, b.features.descriptors)
    assert len(pairs) > 150
    K = a.intrinsics.K
    T_b_a = se3.invert(se3.relative(gt[0], gt[1]))
    F = np.linalg.inv(K).T @ se3.skew(T_b_a[:3, 3]) @ T_b_a[:3, :3] @ np.linalg.inv(K)
    ha = np.c_[a.features.uv[pairs[:, 0]], np.ones(len(pairs))]
    hb = np.c_[b.features.uv[pairs[:, 1]], np.ones(len(pairs))]
    lines = ha @ F.T
    d = np.abs(np.sum(lines * hb, 1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert np.median(d) < 1.5 and np.mean(d < 2.0) > 0.85


def _bf_reference(da, db, ratio, max_hamming, cross_check):
    """The matching rule on cv2.BFMatcher's DMatch objects, one at a time (without the mutual check,
    one-to-one as match_descriptors keeps it: the closest a of each b)."""
    from lvo.frontend.features import _unique_by_distance, hamming

    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    found = [(m[0].queryIdx, m[0].trainIdx) for m in bf.knnMatch(da, db, k=2)
             if len(m) == 2 and m[0].distance <= max_hamming and m[0].distance < ratio * m[1].distance]
    if cross_check:
        back = {m.queryIdx: m.trainIdx for m in bf.match(db, da)}
        found = [(i, j) for i, j in found if back.get(j) == i]
    pairs = np.array(sorted(found), np.int64).reshape(-1, 2)
    if not cross_check and len(pairs):
        pairs = _unique_by_distance(pairs, hamming(da[pairs[:, 0]], db[pairs[:, 1]]))
        pairs = pairs[np.argsort(pairs[:, 0])]
    return pairs


def test_matching_gives_the_pairs_of_cv2_bfmatcher(kitti_seq, tum_mini):
    """The brute-force matching (arrays from cv2.batchDistance) against the same rule applied to
    cv2.BFMatcher's knnMatch and match results, on real frames of both samples, with and without
    the mutual check and with a distance cap that binds."""
    from lvo.data.source import open_input

    fe = FrontendConfig()
    det = OrbDetector(fe)
    tum = open_input(tum_mini)
    frames = [prepare_frame(kitti_seq[i], fe, det) for i in (0, 2, 30)] + [prepare_frame(tum[i], fe, det) for i in (0, 3)]
    n = 0
    for a, b in [(frames[0], frames[1]), (frames[1], frames[2]), (frames[3], frames[4]), (frames[4], frames[3])]:
        for ratio, cap, cross in [(0.8, 64, True), (0.9, 40, True), (0.8, 64, False)]:
            got = match_descriptors(a.features.descriptors, b.features.descriptors, ratio, cap, cross)
            ref = _bf_reference(a.features.descriptors, b.features.descriptors, ratio, cap, cross)
            assert np.array_equal(got, ref), (ratio, cap, cross, len(got), len(ref))
            n += len(got)
    assert n > 500
    # ties: repeated descriptors, a side of two, all distances equal, a cap at a distance that occurs
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    cases = [(np.repeat(base, 3, axis=0), base[rng.permutation(6)]), (base, base[:2]),
             (np.zeros((5, 32), np.uint8), np.zeros((4, 32), np.uint8)), (base[:3], np.repeat(base[:3], 2, axis=0))]
    for da, db in cases:
        for ratio, cap, cross in [(0.8, 64, True), (1.0, 256, True), (1.5, 0, True), (0.8, 256, False)]:
            want = _bf_reference(da, db, ratio, cap, cross)
            assert np.array_equal(match_descriptors(da, db, ratio, cap, cross), want), (ratio, cap, cross)


# ----------------------------------------------------------------------------- initializer
@pytest.mark.parametrize("mode", ["orb_only", "depth_aided"])
def test_initializer_pose_agrees_with_gt(synth, mode):
    seq, frames = synth
    depth = GTDepth(frames) if mode == "depth_aided" else None
    init = Initializer(mode, depth, frontend=FE)
    res = None
    for f in frames[5:15]:
        res = init.push(f)
        if res is not None:
            break
    assert res is not None
    assert res.frames_used == res.cur_index - 5 + 1  # counted from the first pushed frame, inclusive
    T_gt = se3.relative(seq.poses[res.ref_index], seq.poses[res.cur_index])
    # two views at 640x192 and 1.3 m of forward motion: the translation direction is noise-limited
    # to a few degrees for the essential matrix (the refined estimate fits the matches better than
    # the ground truth does); PnP against depth-seeded points pins it much tighter
    assert _angle_deg(res.T_ref_cur[:3, 3], T_gt[:3, 3]) < (4.0 if mode == "orb_only" else 1.5)
    assert _rot_err_deg(res.T_ref_cur, T_gt) < (0.3 if mode == "orb_only" else 0.1)
    assert len(res) >= init.M and np.all(np.isfinite(res.points))
    if mode == "orb_only":
        assert res.method == "essential" and np.isclose(np.linalg.norm(res.T_ref_cur[:3, 3]), 1.0)
        assert set(res.source) == {"triangulated"}
    else:
        assert res.method == "depth_pnp" and depth.calls >= 1
        # metric depth in -> metric translation out
        assert abs(np.linalg.norm(res.T_ref_cur[:3, 3]) / np.linalg.norm(T_gt[:3, 3]) - 1) < 0.03


def test_depth_aided_landmarks_match_gt(synth):
    seq, frames = synth
    init = Initializer("depth_aided", GTDepth(frames, scale=1.0), frontend=FE)
    res = None
    for f in frames[0:10]:
        res = init.push(f)
        if res is not None:
            break
    assert res is not None and "depth" in set(res.source)
    # independent reference: the landmarks seen from the *current* camera (GT pose) must land on
    # the current frame's GT depth at their current-frame observations
    T_cur_ref = se3.relative(seq.poses[res.cur_index], seq.poses[res.ref_index])
    p_cur = se3.transform_points(T_cur_ref, res.points)
    z_gt, valid = sample_depth(frames[res.cur_index].depth.astype(np.float64), res.uv_cur, W, H)
    rel = np.abs(p_cur[valid, 2] - z_gt[valid]) / z_gt[valid]
    assert valid.sum() > 50 and np.median(rel) < 0.02 and np.mean(rel < 0.1) > 0.85
    K = res.intrinsics.K
    uv = p_cur[:, :2] / p_cur[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.median(np.linalg.norm(uv - res.uv_cur, axis=1)) < 1.0


def test_orb_only_initializer_on_kitti(kitti_seq):
    gt = kitti_seq.ground_truth.poses
    init = Initializer("orb_only", frontend=FrontendConfig(n_features=1500))
    res = None
    for i in range(20, 30):
        res = init.push(kitti_seq[i])
        if res is not None:
            break
    assert res is not None and res.frames_used == res.cur_index - 20 + 1
    T_gt = se3.relative(gt[res.ref_index], gt[res.cur_index])
    assert _angle_deg(res.T_ref_cur[:3, 3], T_gt[:3, 3]) < 6.0
    assert _rot_err_deg(res.T_ref_cur, T_gt) < 0.5


def test_degenerate_motion(synth):
    """No motion and pure rotation: ORB-only refuses (no parallax); depth-aided needs none."""
    seq, frames = synth
    f0 = frames[0]
    # no motion: the same image again and again
    init = Initializer("orb_only", frontend=FE)
    assert all(init.push(f0) is None for _ in range(4))
    assert "parallax" in init.last_attempt.reason or "triangulated" in init.last_attempt.reason
    # pure rotation: 4 degrees of yaw about the first camera's centre
    R = se3.so3_exp(np.array([0.0, np.radians(4.0), 0.0]))
    T_w_rot = se3.make(R, np.zeros(3))
    rgb, depth = seq.renderer.render(T_w_rot)
    img = rgb.astype(np.float32)
    rot = Frame(1, 0.1, img, (np.clip(img @ [0.299, 0.587, 0.114], 0, 1) * 255 + 0.5).astype(np.uint8),
                seq.intrinsics, "", depth)
    init = Initializer("orb_only", frontend=FE)
    assert init.push(f0) is None and init.push(rot) is None and init.push(rot) is None
    depth_fn = GTDepth([f0, rot])
    init = Initializer("depth_aided", depth_fn, frontend=FE)
    init.push(f0)
    res = init.push(rot)
    assert res is not None and res.frames_used == 2
    assert _rot_err_deg(res.T_ref_cur, T_w_rot) < 0.2
    assert np.linalg.norm(res.T_ref_cur[:3, 3]) < 0.05


# ----------------------------------------------------------------------------- faults
def test_faults_black_saturated_nan_depth(synth):
    seq, frames = synth
    nan_depth = lambda img: np.full(img.shape[:2], np.nan)
    init = Initializer("depth_aided", nan_depth, frontend=FE)
    assert init.push(_black(frames[0])) is None and init.last_attempt.stage == "skipped"
    assert init.push(_black(frames[1], 1.0)) is None  # saturated
    res = None
    for f in frames[2:8]:
        res = init.push(f)
        if res is not None:
            break
    # NaN depth: depth-aided falls back to the geometric (ORB-only) test, never a NaN
    assert res is not None and res.method == "essential"
    assert res.frames_used == res.cur_index + 1  # the two unusable frames count
    assert np.all(np.isfinite(res.points)) and np.all(np.isfinite(res.T_ref_cur))
    # tracking: a black frame is a flagged failure, the next frame tracks again
    tr = Tracker.from_init(res, depth_fn=nan_depth, config=TR, frontend=FE)
    nxt = res.cur_index + 1
    r1 = tr.track(frames[nxt])
    bad = tr.track(_black(frames[nxt + 1]))
    assert r1.ok and not bad.ok and bad.reason and np.all(np.isfinite(bad.T_w_c)) and tr.n_lost == 1
    r3 = tr.track(frames[nxt + 2])
    assert r3.ok and tr.consecutive_failures == 0
    assert np.all(np.isfinite(tr.map.points))
    assert not np.any(tr.map.source == "depth")  # NaN depth seeded nothing


def test_many_bad_frames_in_a_row(synth):
    seq, frames = synth
    init = Initializer("orb_only", frontend=FE)
    for _ in range(30):
        assert init.push(_black(frames[0])) is None
    assert init.frames_pushed == 30 and init.reference_index is None


# ----------------------------------------------------------------------------- tracking
def _track(frames, mode, depth, config=TR):
    init = Initializer(mode, depth, frontend=FE)
    res = None
    for f in frames:
        res = init.push(f)
        if res is not None:
            break
    tr = Tracker.from_init(res, depth_fn=depth, config=config, frontend=FE)
    poses = {res.ref_index: np.eye(4), res.cur_index: res.T_ref_cur}
    results = []
    for f in frames[res.cur_index + 1:]:
        r = tr.track(f)
        results.append(r)
        poses[f.index] = r.T_w_c
    return res, tr, poses, results


def test_tracking_depth_aided_metric(synth):
    seq, frames = synth
    res, tr, poses, results = _track(frames, "depth_aided", GTDepth(frames))
    assert all(r.ok for r in results) and tr.n_lost == 0
    assert any(r.is_keyframe for r in results) and all(r.keyframe_reason for r in results if r.is_keyframe)
    idx = sorted(poses)
    path = np.sum(np.linalg.norm(np.diff(seq.poses[idx][:, :3, 3], axis=0), axis=1))
    for i in idx:
        T_gt = se3.relative(seq.poses[res.ref_index], seq.poses[i])
        assert np.linalg.norm(poses[i][:3, 3] - T_gt[:3, 3]) < 0.015 * path
        assert _rot_err_deg(poses[i], T_gt) < 0.5
    # observations: ids are map landmarks, pixels reproject with the tracked pose
    r = results[-1]
    assert len(r.landmark_ids) == r.n_inliers >= 30
    assert np.all(np.isin(r.landmark_ids, tr.map.ids))
    K = r.intrinsics.K
    pc = se3.transform_points(se3.invert(r.T_w_c), r.points_w)
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.max(np.linalg.norm(uv - r.uv, axis=1)) < 2.6
    # tracked landmarks carry the descriptor of their latest match (the last frame's keypoints)
    ff = prepare_frame(frames[r.frame_index], FE, OrbDetector(FE))
    # (the ones matched to a keypoint: those followed by optical flow, the last n_followed, are not)
    n_kp = len(r.landmark_ids) - r.n_followed
    rows = tr.map.rows(r.landmark_ids[:n_kp])
    assert np.sum(rows >= 0) >= 30
    for row, p in zip(rows, r.uv[:n_kp]):
        if row >= 0:  # the keypoint(s) at that pixel (several octaves may share it)
            at = np.flatnonzero(np.linalg.norm(ff.features.uv - p, axis=1) < 1e-9)
            assert any(np.array_equal(tr.map.descriptors[row], ff.features.descriptors[k]) for k in at)


def _tracking_three_frames(frames):
    """A depth-aided map and a tracker that has tracked the three frames after it: (the
    initialization, the tracker, the index of the next frame)."""
    init = Initializer("depth_aided", GTDepth(frames), frontend=FE)
    res = next(r for r in (init.push(f) for f in frames) if r is not None)
    tr = Tracker.from_init(res, depth_fn=GTDepth(frames), config=TR, frontend=FE)
    start = res.cur_index + 1
    for f in frames[start:start + 3]:
        assert tr.track(f).ok
    return res, tr, start + 3


def test_tracking_falls_back_to_constant_velocity(synth, monkeypatch):
    """A caller's guess 5 m off: the constant-velocity prediction is tried next, and tracking
    holds without the global descriptor matching (disabled here)."""
    import lvo.frontend.tracker as tracker_mod

    seq, frames = synth
    res, tr, start = _tracking_three_frames(frames)
    def no_global(*args, **kwargs):
        raise AssertionError("global matching was used")
    monkeypatch.setattr(tracker_mod, "match_descriptors", no_global)
    for f in frames[start:start + 4]:
        wrong = tr._T_last @ se3.vec_to_mat(np.array([5.0, 0.0, -5.0, 0.0, 0.2, 0.0]))
        r = tr.track(f, wrong)
        assert r.ok and r.n_inliers >= 30
        T_gt = se3.relative(seq.poses[res.ref_index], seq.poses[f.index])
        assert _rot_err_deg(r.T_w_c, T_gt) < 0.5


def test_tracking_falls_back_to_the_last_pose(synth, monkeypatch):
    """The motion changed (a shake, a stop) and no caller's guess: the constant-velocity
    prediction is 5 m off, the last pose itself is tried next, and the frame tracks to the true
    pose without the global descriptor matching (made to find nothing here)."""
    import lvo.frontend.tracker as tracker_mod

    seq, frames = synth
    res, tr, start = _tracking_three_frames(frames)
    calls = []
    def no_global(*args, **kwargs):
        calls.append(1)
        return np.zeros((0, 2), np.int64)
    monkeypatch.setattr(tracker_mod, "match_descriptors", no_global)
    for f in frames[start:start + 4]:
        # a velocity of 5 m and 11 degrees a frame the camera did not have
        tr._T_prev = tr._T_last @ se3.vec_to_mat(np.array([-5.0, 0.0, 5.0, 0.0, -0.2, 0.0]))
        r = tr.track(f)
        assert r.ok and r.n_inliers >= 30
        T_gt = se3.relative(seq.poses[res.ref_index], seq.poses[f.index])
        assert _rot_err_deg(r.T_w_c, T_gt) < 0.5
        assert np.linalg.norm(r.T_w_c[:3, 3] - T_gt[:3, 3]) < 0.05 * max(1.0, np.linalg.norm(T_gt[:3, 3]))
    assert len(calls) == 4  # the global matching was tried before it and found nothing


# ----------------------------------------------------------------------------- detected once per frame
def _same_features(a, b):
    fa, fb = a.features, b.features
    return (np.array_equal(fa.uv, fb.uv) and np.array_equal(fa.descriptors, fb.descriptors)
            and np.array_equal(fa.octave, fb.octave) and np.array_equal(a.intrinsics.K, b.intrinsics.K))


def test_recent_keeps_the_last_entries_put():
    from lvo.recent import Recent

    r = Recent(2)
    r.put("a", 1)
    r.put("b", 2)
    r.put("a", 3)  # put again: the newest
    r.put("c", 4)  # forgets the oldest, "b"
    assert (r.get("a"), r.get("b"), r.get("c"), len(r)) == (3, None, 4, 2)
    r.trim(1)
    assert (r.get("a"), r.get("c"), r.keep) == (None, 4, 1)
    with pytest.raises(ValueError):
        r.trim(0)
    with pytest.raises(ValueError):
        Recent(0)


def test_frame_features_remember_each_frame(synth):
    """FrameFeatures hands back the front frame of a frame it has seen (same index and image
    object), identical to a fresh detection; another image is detected anew; at most ``keep``."""
    _, frames = synth
    cache = FrameFeatures(FE, keep=3)
    first = cache(frames[0])
    assert cache(frames[0]) is first and (cache.misses, cache.hits) == (1, 1)
    assert _same_features(first, prepare_frame(frames[0], FE, OrbDetector(FE)))
    # the same index with another image object (equal pixels or not) is not taken for it
    other = dataclasses.replace(frames[0], image=frames[0].image.copy())
    again = cache(other)
    assert again is not first and cache.misses == 2 and again.image is other.image
    for f in frames[1:4]:  # three more frames: frame 0 drops out
        cache(f)
    assert cache(other) is not again and cache.misses == 6
    with pytest.raises(ValueError):
        Tracker(None, TR, FE, features=FrameFeatures(FrontendConfig()))  # another resolution: refused


def test_lexsort_int_is_numpys_lexsort():
    """The combined-key sort orders candidate matches exactly as np.lexsort does, ties (equal
    major and minor keys, frequent with Hamming distances) in input order included."""
    rng = np.random.default_rng(5)
    for n, hi_major, hi_minor in ((0, 1, 1), (1, 3, 3), (5000, 40, 257), (20000, 3000, 9)):
        major = rng.integers(0, hi_major, n)
        minor = rng.integers(0, hi_minor, n)
        assert np.array_equal(lexsort_int(minor, major), np.lexsort((minor, major)))
    signed = rng.integers(-5, 5, 300)  # negative keys: numpy's own lexsort
    assert np.array_equal(lexsort_int(signed, signed[::-1].copy()), np.lexsort((signed, signed[::-1])))


def test_shared_frame_features_track_the_same(synth):
    """The initializer and the tracker reading features from a FrameFeatures filled beforehand (as
    the start-up check does) give the same map and poses as detecting themselves, and detect none
    of the frames already seen."""
    _, frames = synth

    def run(features):
        init = Initializer("depth_aided", GTDepth(frames), frontend=FE, features=features)
        res = next(r for r in (init.push(f) for f in frames) if r is not None)
        tr = Tracker.from_init(res, GTDepth(frames), TR, FE, detector=init.detector, features=features)
        tracked = [tr.track(f) for f in frames[res.cur_index + 1:res.cur_index + 7]]
        return res, tracked

    warm = FrameFeatures(FE, keep=len(frames))
    for f in frames[:8]:
        warm(f)
    res_a, tr_a = run(None)
    res_b, tr_b = run(warm)
    last = res_b.cur_index + 6
    assert warm.misses == max(8, last + 1) and warm.hits == min(8, last + 1)
    assert np.array_equal(res_a.T_ref_cur, res_b.T_ref_cur) and np.array_equal(res_a.points, res_b.points)
    assert all(a.ok and b.ok for a, b in zip(tr_a, tr_b))
    for a, b in zip(tr_a, tr_b):
        assert np.array_equal(a.T_w_c, b.T_w_c) and np.array_equal(a.landmark_ids, b.landmark_ids)
        assert a.is_keyframe == b.is_keyframe


def _umeyama_sim3(src, dst):
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(xd.T @ xs / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (xs ** 2).sum(1).mean()
    return s, R, mu_d - s * R @ mu_s


def test_tracking_orb_only_up_to_scale(synth):
    seq, frames = synth
    # the front end alone has no bundle adjustment (the pipeline's keyframe graph is that): an
    # ORB-only map drifts in scale, so it is checked over 16 tracked frames, up to Sim(3)
    res, tr, poses, results = _track(frames[:18], "orb_only", None)
    assert len(results) >= 15 and all(r.ok for r in results)
    idx = [i for i in sorted(poses)]
    est = np.array([poses[i][:3, 3] for i in idx])
    gt = np.array([se3.relative(seq.poses[res.ref_index], seq.poses[i])[:3, 3] for i in idx])
    s, R, t = _umeyama_sim3(est, gt)
    ate = np.sqrt(np.mean(np.sum((est @ (s * R).T + t - gt) ** 2, 1)))
    path = np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1))
    assert ate < 0.02 * path, (ate, path)


def test_the_frames_before_a_map_are_tracked_backwards_into_it(synth):
    """A map built late (frames from 12 on): a tracker from it, fed the earlier frames newest first,
    places every one of them (its keyframes add landmarks of their own), up to Sim(3) as close to the
    synthetic world's poses as forward tracking is; localizing each against the first map alone
    places fewer."""
    seq, frames = synth
    init = Initializer("orb_only", None, frontend=FE)
    res = next(r for r in (init.push(f) for f in frames[12:]) if r is not None)
    fwd = Tracker.from_init(res, config=TR, frontend=FE)
    back = fwd.backwards(res)
    assert np.allclose(back.pose, np.eye(4)) and len(back.map) == len(res)
    earlier = [prepare_frame(f, FE, fwd.detector) for f in frames[res.ref_index - 1::-1]]
    results = [back.track(f) for f in earlier]
    assert all(r.ok for r in results) and len(results) == res.ref_index
    made = [r for r in results if r.is_keyframe]
    assert made and sum(len(r.new_landmarks) for r in made) > 0
    idx = [res.ref_index, res.cur_index] + [r.frame_index for r in results]
    est = np.array([T[:3, 3] for T in [np.eye(4), res.T_ref_cur] + [r.T_w_c for r in results]])
    gt = np.array([se3.relative(seq.poses[res.ref_index], seq.poses[i])[:3, 3] for i in idx])
    s, R, t = _umeyama_sim3(est, gt)
    ate = np.sqrt(np.mean(np.sum((est @ (s * R).T + t - gt) ** 2, 1)))
    path = np.sum(np.linalg.norm(np.diff(gt[np.argsort(idx)], axis=0), axis=1))
    assert ate < 0.02 * path, (ate, path)
    # the first map alone, around the nearest later pose
    alone, guess = 0, np.eye(4)
    for f in earlier:
        found = fwd.localize(f, guess)
        if found is not None:
            alone, guess = alone + 1, found[0]
    assert alone < len(results), alone


def test_new_landmarks_are_triangulated_against_the_keyframe_before_last_too(synth):
    seq, frames = synth
    init = Initializer("orb_only", None, frontend=FE)
    res = next(r for r in (init.push(f) for f in frames[:18]) if r is not None)
    kfs = {}
    for k in (1, 2):
        tr = Tracker.from_init(res, config=dataclasses.replace(TR, triangulate_keyframes=k), frontend=FE)
        results = [tr.track(f) for f in frames[res.cur_index + 1:18]]
        assert all(r.ok for r in results)
        kfs[k] = [r for r in results if r.is_keyframe]
        assert len(kfs[k]) >= 3
    # each landmark's other view is one of the k keyframes before (the initialization's current frame
    # is the first); its depth against the synthetic world's, in the map's unit (the median ratio over
    # the tracked landmarks), by the keyframe it was triangulated against (0: previous, 1: before)
    err: dict = {(k, b): [] for k in kfs for b in (0, 1)}
    for k, rs in kfs.items():
        chain = [res.cur_index] + [r.frame_index for r in rs]
        for j, r in enumerate(rs):
            assert set(r.new_landmarks.other_views()) <= set(chain[max(0, j + 1 - k): j + 1])
            nl, gt = r.new_landmarks, frames[r.frame_index].depth
            z_tr, ok_tr = sample_depth(gt, r.uv, W, H)
            s = np.median(se3.transform_points(se3.invert(r.T_w_c), r.points_w)[ok_tr, 2] / z_tr[ok_tr])
            z_gt, ok = sample_depth(gt, nl.uv, W, H)
            for b, f in ((0, chain[j]), (1, chain[j - 1] if j else -2)):
                sel = ok & (nl.frames_before() == f)
                err[k, b] += list(np.abs(nl.depth[sel] / (s * z_gt[sel]) - 1))
    assert not err[1, 1] and len(err[2, 1]) >= 20
    # the longer baseline's landmarks are as good as one keyframe back (measured: 9 % against 15 %)
    assert np.median(err[2, 1]) < np.median(err[1, 0]), (np.median(err[2, 1]), np.median(err[1, 0]))


def test_the_refill_pass_runs_where_the_first_pass_falls_short_of_its_cap(kitti_seq, tum_mini):
    """The refill at the lower FAST threshold is skipped where the first ORB pass filled its cap: on
    kitti_mini seq1 (1226x370) it does on every frame checked, and the refill, forced, would change
    under 2 % of the keypoints kept; on TUM fr1/rpy (640x480, blurred) the first pass falls short of
    its cap and the refill adds keypoints to the buckets left short."""
    from lvo.data.source import open_input
    from lvo.frontend.features import prepare_frame

    cfg = FrontendConfig()
    skip = OrbDetector(cfg)
    forced = OrbDetector(cfg)
    forced._cap = 10**9  # never capped: the refill always runs
    cap = skip._cap
    for t in (0, 15, 30, 45):
        gray = prepare_frame(kitti_seq[t], cfg, skip).gray
        assert len(skip._orb_hi.detect(gray, None)) >= cap
        a, b = skip.detect(gray), forced.detect(gray)
        ka = {tuple(np.round(p, 1)) for p in a.uv}
        kb = {tuple(np.round(p, 1)) for p in b.uv}
        assert len(ka ^ kb) <= 0.02 * len(kb), (t, len(ka ^ kb), len(kb))
    tum = open_input(tum_mini)
    no_refill = OrbDetector(dataclasses.replace(cfg, min_fast_threshold=cfg.fast_threshold))
    for t in (0, 150):
        gray = prepare_frame(tum[t], cfg, skip).gray
        assert len(skip._orb_hi.detect(gray, None)) < cap
        assert len(skip.detect(gray).uv) > len(no_refill.detect(gray).uv)


def test_optical_flow_follows_landmarks_to_their_true_pixels(synth):
    """``TrackerConfig.flow``: the landmarks descriptor matching misses are followed from the last
    frame by Lucas-Kanade flow.  Against the renderer's exact depth and poses, each followed pixel
    lies where the landmark's pixel in the frame before truly moved, and the landmarks are observed
    in more frames than by descriptor matching alone."""
    seq, frames = synth
    depth = GTDepth(frames)
    plain = _track(frames, "depth_aided", depth, dataclasses.replace(TR, flow=False))[3]
    followed = _track(frames, "depth_aided", depth, dataclasses.replace(TR, flow=True))[3]
    assert all(r.ok for r in plain + followed)
    assert sum(r.n_followed for r in followed) > 200 and all(r.n_followed == 0 for r in plain)

    def views_per_landmark(results):
        ids, counts = np.unique(np.concatenate([r.landmark_ids for r in results]), return_counts=True)
        return counts.mean()

    assert views_per_landmark(followed) > 1.2 * views_per_landmark(plain)
    errs = []
    for before, r in zip(followed, followed[1:]):
        K = r.intrinsics.K
        last = dict(zip(before.landmark_ids.tolist(), before.uv))
        T = se3.relative(seq.poses[r.frame_index], seq.poses[before.frame_index])  # T_cur<-before
        gt_depth = frames[before.frame_index].depth
        for lid, uv in zip(r.landmark_ids[len(r.landmark_ids) - r.n_followed:], r.uv[len(r.uv) - r.n_followed:]):
            p0 = last.get(int(lid))
            if p0 is None:
                continue
            z, ok = sample_depth(gt_depth, p0[None], W, H, None)
            if not ok[0]:
                continue
            X = se3.transform_points(T, backproject_points(p0[None], z, K))
            true_uv = X[:, :2] / X[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            errs.append(np.linalg.norm(true_uv[0] - uv))
    errs = np.array(errs)
    assert len(errs) > 100
    # the pixel a frame before is a keypoint's or itself followed; the renderer's depth at a
    # keypoint's pixel is exact, so the spread is the flow's (and the keypoint's sub-pixel) error
    assert np.median(errs) < 0.5 and np.percentile(errs, 90) < 1.5, (np.median(errs), np.percentile(errs, 90))
