"""The synthetic street world: the warp ties renderer, poses and inverse warp together; motion,
determinism, texture/lighting options, the on-disk layout and the lvo-synth CLI."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from lvo.cli.synth import main as synth_main
from lvo.data.frames import encode_depth_png, read_depth_png
from lvo.data.kitti import KittiOdometrySequence
from lvo.data.synthetic import (KITTI_INTRINSICS, SyntheticSequence, parse_sequences, validate_options)
from lvo.errors import InputError
from lvo.fileio import atomic_write_png
from lvo.geometry import se3, se3_torch
from lvo.geometry.camera import backproject
from lvo.geometry.warp import backproject_depth, inverse_warp

H, W = 128, 416


@pytest.fixture(scope="module")
def seqs():
    return {q: SyntheticSequence(q, 200, H, W) for q in (0, 1)}


def _yaw(poses):
    return np.unwrap(np.arctan2(poses[:, 0, 2], poses[:, 2, 2]))


def warp_errors(seq: SyntheticSequence, t: int, s: int):
    """Mean |I_t - warp(I_s)| on co-visible pixels, with the GT pose and with the identity."""
    It, Dt = seq.render_float(t)
    Is, Ds = seq.render_float(s)
    K = torch.tensor(seq.intrinsics.K, dtype=torch.float32)[None]
    target = torch.from_numpy(It).permute(2, 0, 1)[None]
    dt = torch.from_numpy(Dt)[None, None]
    ds = torch.from_numpy(Ds)[None, None]
    # the source depth's 3x3 min and max: a sample must not straddle a depth edge (or the sky, 0)
    d_min = -F.max_pool2d(-ds, 3, 1, 1)
    d_max = F.max_pool2d(ds, 3, 1, 1)
    source = torch.cat([torch.from_numpy(Is).permute(2, 0, 1)[None], d_min, d_max], 1)
    T_ts = torch.tensor(se3.relative(seq.poses[t], seq.poses[s]), dtype=torch.float32)[None]
    warped, valid = inverse_warp(source, dt, T_ts, K)
    T_st = se3_torch.invert(T_ts)
    pts = backproject_depth(dt, torch.linalg.inv(K))
    z = (T_st[:, 2:3, :3] @ pts + T_st[:, 2:3, 3:4]).reshape(dt.shape)
    agree = ((warped[:, 3:4] - z).abs() < 0.03 * z) & ((warped[:, 4:5] - z).abs() < 0.03 * z)
    mask = (valid > 0) & (dt > 0) & agree
    err_gt = (warped[:, :3] - target).abs().mean(1, keepdim=True)[mask].mean().item()
    ident, _ = inverse_warp(source, dt, torch.eye(4)[None], K)
    err_id = (ident[:, :3] - target).abs().mean(1, keepdim=True)[mask].mean().item()
    return err_gt, err_id, mask.float().mean().item()


def test_warp_with_ground_truth_reproduces_neighbour(seqs):
    """THE test: renderer, pose convention and inverse warp agree (straights and turns)."""
    results = []
    for q, seq in seqs.items():
        yaw_rate = np.abs(np.diff(_yaw(seq.poses)))
        turn = int(np.argmax(yaw_rate))
        assert np.degrees(yaw_rate[turn]) > 1.5  # a frame well inside a turn
        for t in (12, turn):
            for s in (t - 1, t + 1):
                gt, ident, frac = warp_errors(seq, t, s)
                results.append((q, t, s, gt, ident, frac))
                assert frac > 0.3, (q, t, s, frac)
                assert gt < 0.02, (q, t, s, gt)
                assert ident > 0.05, (q, t, s, ident)
                assert ident > 4 * gt


def test_warp_detects_a_wrong_pose_convention(seqs):
    """Using T_s->t in place of T_t->s (the classic bug) must fail the same check."""
    seq = seqs[0]
    It, Dt = seq.render_float(20)
    Is, _ = seq.render_float(22)
    K = torch.tensor(seq.intrinsics.K, dtype=torch.float32)[None]
    wrong = torch.tensor(se3.relative(seq.poses[22], seq.poses[20]), dtype=torch.float32)[None]
    right = torch.tensor(se3.relative(seq.poses[20], seq.poses[22]), dtype=torch.float32)[None]
    src = torch.from_numpy(Is).permute(2, 0, 1)[None]
    dt = torch.from_numpy(Dt)[None, None]
    tgt = torch.from_numpy(It).permute(2, 0, 1)[None]
    errs = []
    for T in (right, wrong):
        w, v = inverse_warp(src, dt, T, K)
        m = ((v > 0) & (dt > 0)).expand_as(w)
        errs.append((w - tgt).abs()[m].mean().item())
    assert errs[1] > 2 * errs[0]


def test_render_shapes_depth_and_sky(seqs):
    seq = seqs[0]
    rgb, depth = seq.render(0)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert np.all(depth[-1] > 0)  # the road fills the bottom row
    assert (depth[0] == 0).mean() > 0.05  # some sky at the top
    assert depth.max() <= 125.0
    # the road ahead (bottom rows, middle half) lies on the plane y = +1.65 of the first camera
    pts = backproject(depth, seq.intrinsics.K)[-4:, W // 4: 3 * W // 4].reshape(-1, 3)
    np.testing.assert_allclose(pts[:, 1], 1.65, atol=1e-3)
    assert seq.intrinsics == KITTI_INTRINSICS.resized(W, H)


def test_determinism_and_sequences_differ():
    a = SyntheticSequence(3, 30, 64, 208, seed=5)
    b = SyntheticSequence(3, 30, 64, 208, seed=5)
    c = SyntheticSequence(4, 30, 64, 208, seed=5)
    np.testing.assert_array_equal(a.poses, b.poses)
    ra, rb, rc = a.render(25), b.render(25), c.render(25)
    np.testing.assert_array_equal(ra[0], rb[0])
    np.testing.assert_array_equal(ra[1], rb[1])
    assert not np.allclose(a.poses[-1], c.poses[-1])
    assert np.abs(ra[0].astype(float) - rc[0]).mean() > 10
    d = SyntheticSequence(3, 30, 64, 208, seed=6)
    assert np.abs(ra[0].astype(float) - d.render(25)[0]).mean() > 10


def test_motion_ranges_turns_and_clearance():
    turns = []
    for q in range(11):
        seq = SyntheticSequence(q, 300, 64, 208)
        P = seq.poses
        np.testing.assert_array_equal(P[0], np.eye(4))
        step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
        assert step.min() >= 0.5 and step.max() <= 1.5, (q, step.min(), step.max())
        assert np.abs(np.diff(step)).max() < 0.1  # smooth speed
        np.testing.assert_allclose(P[:, 1, 3], 0.0, atol=1e-12)  # 1.65 m above the road plane
        # pitch and roll: a fraction of a degree (camera y axis stays near world y)
        tilt = np.degrees(np.arccos(np.clip(P[:, 1, 1], -1, 1)))
        assert tilt.max() < 1.0
        np.testing.assert_allclose(seq.times[:3], [0.0, 0.1, 0.2])
        yaw = _yaw(P)
        turns.append(np.degrees(yaw.max() - yaw.min()))
    assert max(turns) >= 90.0
    assert sum(t >= 90.0 for t in turns) >= 3


def test_no_geometry_near_the_path():
    """Every rendered non-ground surface point stays >= 3 m from the whole path (turns included)."""
    for q in (1, 6):
        seq = SyntheticSequence(q, 260, 64, 208)
        yaw_rate = np.abs(np.diff(_yaw(seq.poses)))
        turning = np.nonzero(yaw_rate > np.radians(1.0))[0]
        frames = sorted(set(range(0, 260, 20)) | set(turning[::6].tolist()))
        tree = cKDTree(seq.path.samples(0.25))
        for i in frames:
            _, depth = seq.render(i)
            pts = se3.transform_points(seq.poses[i], backproject(depth, seq.intrinsics.K)[depth > 0])
            above = pts[pts[:, 1] < 1.6]
            if len(above):
                dist, _ = tree.query(above[:, [0, 2]])
                assert dist.min() > 2.95, (q, i, dist.min())


def _contrast(seq, frames):
    g = []
    for i in frames:
        rgb, _ = seq.render(i)
        gray = rgb.astype(np.float64).mean(2)
        g.append(np.abs(np.diff(gray, axis=1)).mean() + np.abs(np.diff(gray, axis=0)).mean())
    return float(np.mean(g))


def test_weak_texture_has_lower_contrast():
    normal = SyntheticSequence(2, 40, 64, 208, texture="normal")
    weak = SyntheticSequence(2, 40, 64, 208, texture="weak")
    np.testing.assert_array_equal(normal.poses, weak.poses)
    np.testing.assert_array_equal(normal.render(20)[1], weak.render(20)[1])  # same geometry
    assert _contrast(weak, (0, 20, 39)) < 0.75 * _contrast(normal, (0, 20, 39))


def test_strong_lighting_clips_and_flickers():
    normal = SyntheticSequence(2, 12, 64, 208, lighting="normal")
    strong = SyntheticSequence(2, 12, 64, 208, lighting="strong")
    stats = {}
    for name, seq in (("normal", normal), ("strong", strong)):
        clipped, means, depths = [], [], []
        for i in range(12):
            rgb, depth = seq.render(i)
            clipped.append((rgb.max(2) == 255).mean())
            means.append(rgb.mean())
            depths.append(depth)
        stats[name] = (np.mean(clipped), np.abs(np.diff(means)).mean(), depths)
    assert stats["strong"][0] > stats["normal"][0] + 0.05
    assert stats["strong"][1] > 3 * stats["normal"][1] + 2.0
    for a, b in zip(stats["normal"][2], stats["strong"][2]):
        np.testing.assert_array_equal(a, b)  # depth untouched by lighting
    # strong lighting is deterministic per frame
    again = SyntheticSequence(2, 12, 64, 208, lighting="strong")
    np.testing.assert_array_equal(strong.render(5)[0], again.render(5)[0])


def test_depth_png_round_trip(seqs, tmp_path):
    _, depth = seqs[1].render(7)
    atomic_write_png(tmp_path / "d.png", encode_depth_png(depth))
    back = read_depth_png(tmp_path / "d.png")
    np.testing.assert_array_equal(back == 0, depth == 0)
    assert np.abs(back - depth)[depth > 0].max() <= 0.5 / 256 + 1e-6


def test_cli_writes_a_kitti_dataset(tmp_path, capsys):
    out = tmp_path / "synth"
    rc = synth_main([str(out), "--sequences", "09,10", "--frames", "5", "--height", "64", "--width", "208",
                     "--no-progress"])
    assert rc == 0
    for name, q in (("09", 9), ("10", 10)):
        ref = SyntheticSequence(q, 5, 64, 208)
        kseq = KittiOdometrySequence(out, name)
        assert len(kseq) == 5 and kseq.camera == 2
        np.testing.assert_allclose(kseq.intrinsics.K, ref.intrinsics.K, rtol=1e-10)
        assert (kseq.intrinsics.width, kseq.intrinsics.height) == (208, 64)
        np.testing.assert_allclose(kseq.ground_truth.poses, ref.poses, atol=1e-12)
        np.testing.assert_allclose(kseq.times, ref.times, atol=1e-9)
        assert kseq.calib["P1"][0, 3] == pytest.approx(-0.54 * ref.intrinsics.fx, rel=1e-9)
        for i in (0, 4):
            rgb, depth = ref.render(i)
            frame = kseq[i]
            np.testing.assert_array_equal((frame.image * 255).round().astype(np.uint8), rgb)
            assert np.abs(frame.depth - depth).max() <= 0.5 / 256 + 1e-6
        gray = KittiOdometrySequence(out, name, camera=0)[2]
        assert gray.gray.shape == (64, 208)
        # odometry runs skip the ground-truth depth reads
        lean = KittiOdometrySequence(out, name, load_depth=False)[4]
        assert lean.depth is None and np.array_equal(lean.image, kseq[4].image)


@pytest.mark.parametrize("args, word", [
    (["--height", "0"], "--height"),
    (["--width", "abc"], "--height/--width"),
    (["--frames", "0"], "--frames"),
    (["--frames", "2.5"], "--frames"),
    (["--sequences", "3-1"], "--sequences"),
    (["--sequences", "x"], "--sequences"),
    (["--sequences", "100"], "--sequences"),
    (["--texture", "shiny"], "--texture"),
    (["--lighting", "disco"], "--lighting"),
    (["--seed", "-1"], "--seed"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, word):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        synth_main([str(out), "--frames", "2", "--no-progress", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and word in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_option_parsing():
    assert parse_sequences("00-10") == list(range(11))
    assert parse_sequences("09,10") == [9, 10]
    assert parse_sequences("5") == [5]
    assert validate_options("3", "64", "208", "weak", "strong", "7") == (3, 64, 208, 7)
    with pytest.raises(InputError):
        SyntheticSequence(0, 5, 64, 208, texture="bumpy")
