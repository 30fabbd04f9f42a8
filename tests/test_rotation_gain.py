"""The final trajectory's rotation gain against two-view rotations (lvo.pipeline.rotation_gain)."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lvo.data.kitti import KittiOdometrySequence
from lvo.frontend.features import FrameFeatures
from lvo.geometry import se3
from lvo.pipeline import RunConfig
from lvo.pipeline.rotation_gain import PairRotations, apply_rotation_gain, rotation_gain

GAP = 2


def _drive(n=1500, seed=0):
    """A planar drive in camera axes (y down, z forward): straights and turns of 40-120 deg, with
    a little pitch and roll jitter; one pose per frame."""
    rng = np.random.default_rng(seed)
    yaw_rate = np.zeros(n)
    i = 50
    while i < n - 60:
        length = int(rng.integers(25, 60))
        yaw_rate[i : i + length] = np.radians(rng.uniform(40, 120)) / length * rng.choice([-1, 1])
        i += length + int(rng.integers(40, 120))
    poses = [np.eye(4)]
    for k in range(n - 1):
        step = np.eye(4)
        jitter = rng.normal(0, 2e-4, 3)
        step[:3, :3] = Rotation.from_rotvec([jitter[0], yaw_rate[k], jitter[2]]).as_matrix()
        step[:3, 3] = [0.0, 0.0, 1.0]
        poses.append(poses[-1] @ step)
    return np.array(poses)


def _two_view(poses, noise, seed=1, outliers=0.05):
    """Pair rotations of ``poses`` with noise and a few gross errors, as the essential matrix gives them."""
    rng = np.random.default_rng(seed)
    out = {}
    for k in range(len(poses) - GAP):
        r = Rotation.from_matrix(se3.relative(poses[k], poses[k + GAP])[:3, :3]).as_rotvec()
        r = r + rng.normal(0, noise, 3)
        if rng.random() < outliers:
            r = rng.normal(0, 0.2, 3)
        out[k] = r
    return out


def _heading_error_deg(est, gt):
    return np.degrees(se3.rotation_angle(se3.invert(gt[-1]) @ est[-1]))


def test_an_under_rotating_trajectory_is_measured_and_corrected():
    """A trajectory turning 3 % short: against noisy, outlier-ridden two-view rotations the yaw gain
    reads 1/0.97 within its standard error, only the yaw axis is corrected (pitch and roll carry no
    rotation above the two-view noise), and the final heading error falls by an order of magnitude."""
    gt = _drive()
    short = apply_rotation_gain(gt, np.diag([1.0, 0.97, 1.0]))
    M, info = rotation_gain(short, _two_view(gt, noise=0.004), GAP)
    assert info["applied"] and info["pairs"] == len(gt) - GAP
    yaw = max(info["axes"], key=lambda a: abs(a["axis"][1]))
    assert abs(yaw["axis"][1]) > 0.99 and yaw["applied"]
    assert yaw["gain"] == pytest.approx(1 / 0.97, abs=3 * yaw["se"])
    assert yaw["se"] < 0.01  # a 3 % gain is significant
    assert [a["applied"] for a in info["axes"]].count(True) == 1
    fixed = apply_rotation_gain(short, M)
    before, after = _heading_error_deg(short, gt), _heading_error_deg(fixed, gt)
    assert before > 2.0 and after < 0.1 * before, (before, after)
    # translations are kept in each step's frame
    steps = [np.linalg.norm(se3.relative(fixed[k], fixed[k + 1])[:3, 3]) for k in range(len(gt) - 1)]
    assert np.allclose(steps, 1.0)


def test_an_unbiased_trajectory_is_left_as_it_is():
    """Without a gain to find, nothing is significant and the poses come back unchanged."""
    gt = _drive(seed=3)
    M, info = rotation_gain(gt, _two_view(gt, noise=0.004, seed=4), GAP)
    assert not info["applied"] and np.array_equal(M, np.eye(3))
    assert apply_rotation_gain(gt, M) is gt
    # too few pairs: not measured at all
    M, info = rotation_gain(gt[:20], _two_view(gt[:20], noise=0.004), GAP)
    assert info["pairs"] < 30 and not info["applied"]


def test_pair_rotations_follow_the_synthetic_world(synth_root):
    """The essential-matrix rotations of the renderer's frame pairs against its exact poses."""
    seq = KittiOdometrySequence(synth_root, "09", load_depth=False)
    cfg = RunConfig()
    feats = FrameFeatures(cfg.frontend, keep=4)
    pairs = PairRotations(cfg.frontend, GAP)
    n = 40
    for t in range(n):
        pairs.observe(t, feats(seq[t]))
    assert sorted(pairs.rotations) == list(range(n - GAP))
    gt = seq.ground_truth.poses
    err = [
        np.degrees(
            np.linalg.norm(
                pairs.rotations[k] - Rotation.from_matrix(se3.relative(gt[k], gt[k + GAP])[:3, :3]).as_rotvec()
            )
        )
        for k in pairs.rotations
    ]
    assert np.median(err) < 0.5, np.median(err)


def test_pair_rotations_do_not_depend_on_who_measures_them(synth_root):
    """Pairs measured out of order, some at once as frames come and the rest later (as the prefetch
    worker and the pipeline share them), give the rotations of the frames observed in order, with a
    seeded RANSAC too: each pair draws from its own generator."""
    seq = KittiOdometrySequence(synth_root, "09", load_depth=False)
    cfg = RunConfig()
    frontend = dataclasses.replace(cfg.frontend, ransac_seed=3)
    feats = FrameFeatures(frontend, keep=16)
    ffs = [feats(seq[t]) for t in range(12)]
    in_order = PairRotations(frontend, GAP)
    for t, ff in enumerate(ffs):
        in_order.observe(t, ff)
    shared = PairRotations(frontend, GAP)
    for t, ff in enumerate(ffs):
        shared.add(t, ff)
        if t % 3 == 0:
            shared.measure(t)  # "the worker" keeps ahead on some frames only
    for t, ff in reversed(list(enumerate(ffs))):
        shared.measure(t)  # "the pipeline" measures the rest, last first
    shared.forget(len(ffs) - 1)
    assert sorted(shared.rotations) == sorted(in_order.rotations) == list(range(len(ffs) - GAP))
    for k in in_order.rotations:
        np.testing.assert_array_equal(shared.rotations[k], in_order.rotations[k])
    assert len(shared._recent) == GAP and not shared._measured  # what no later pair needs is gone


def test_one_turn_taken_wrong_is_not_a_gain():
    """A trajectory right everywhere but one sharp turn, taken 20 % short: over the whole run that
    reads as a gain off 1 by several of the fit's standard errors, but only the stretch holding the
    turn says so, and the block jackknife's standard error keeps the correction out."""
    gt = _drive(n=400, seed=5)
    steps = [se3.relative(gt[k], gt[k + 1]) for k in range(len(gt) - 1)]
    turn = int(np.argmax([abs(Rotation.from_matrix(s[:3, :3]).as_rotvec()[1]) for s in steps]))
    est = [gt[0]]
    for k, s in enumerate(steps):
        s = s.copy()
        if abs(k - turn) < 15:
            s[:3, :3] = Rotation.from_rotvec(0.8 * Rotation.from_matrix(s[:3, :3]).as_rotvec()).as_matrix()
        est.append(est[-1] @ s)
    est = np.array(est)
    M, info = rotation_gain(est, _two_view(gt, noise=0.002, seed=6, outliers=0.0), GAP)
    yaw = max(info["axes"], key=lambda a: abs(a["axis"][1]))
    assert abs(yaw["gain"] - 1.0) > 2 * yaw["se"], yaw  # the fit alone would apply it
    assert yaw["se_jackknife"] > yaw["se"] and not yaw["applied"], yaw
    assert np.array_equal(M, np.eye(3))
