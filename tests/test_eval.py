"""lvo.eval against evo's reference figures, the KITTI devkit figures, hand-built cases with known
answers, and independent numpy computations."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lvo.data.frames import encode_depth_png
from lvo.data.trajectory import Trajectory, read_kitti, read_tum
from lvo.errors import InputError
from lvo.eval import (associate, ate, depth_metrics, evaluate, evaluate_depth_dirs, format_table, garg_crop_mask,
                      kitti_metric, kitti_metric_poses, local_snippets, mean_motion, mean_odometry_snippet_ate,
                      render_report_md, rpe, segment_errors, snippet_ate, snippet_ate_from_snippets,
                      snippet_ate_poses, write_report)
from lvo.fileio import atomic_write_png
from lvo.geometry import se3

DATA = Path(__file__).parents[2] / "shared" / "data" / "trajectories"
needs_data = pytest.mark.usefixtures("trajectories_dir")  # skips without ../shared, fails under LVO_REQUIRE_DATA=1


@pytest.fixture(scope="module")
def kitti00():
    return read_kitti(DATA / "KITTI_00_gt.txt"), read_kitti(DATA / "KITTI_00_ORB.txt")


@pytest.fixture(scope="module")
def fr2desk():
    return read_tum(DATA / "fr2_desk_groundtruth.txt", duplicates="first"), read_tum(DATA / "fr2_desk_ORB.txt")


@pytest.fixture(scope="module")
def kitti00_figures(kitti00):
    gt, orb = kitti00
    before = orb.poses.copy()
    figs = evaluate(gt, {"orb": orb}, fmt="kitti", align="sim3")
    assert np.array_equal(orb.poses, before), "evaluation must not mutate the estimate"
    return figs["orb"]


# --- ATE: evo_ape's figures (reference/gtsam_evo_api.md section 6) ---------------------------------

@needs_data
def test_kitti00_ate_sim3_matches_evo_ape(kitti00_figures):
    a = kitti00_figures["ate"]
    assert a["rmse"] == pytest.approx(0.937709073611404, rel=1e-9)
    for key, want in (("mean", 0.872693), ("median", 0.844691), ("std", 0.343083), ("max", 2.693500),
                      ("min", 0.179515)):
        assert a[key] == pytest.approx(want, abs=1.5e-6), key
    assert a["scale"] == pytest.approx(1.0046980765, abs=1e-9)
    assert a["pairs"] == 4541


@needs_data
@pytest.mark.parametrize("align, rmse, scale", [("se3", 1.303449714565045, 1.0), ("none", 7.790289, 1.0)])
def test_kitti00_ate_other_alignments(kitti00, align, rmse, scale):
    a = ate(*kitti00, fmt="kitti", align=align)
    assert a["rmse"] == pytest.approx(rmse, rel=1e-6)
    assert a["scale"] == pytest.approx(scale, abs=1e-12)


@needs_data
def test_fr2desk_ate_tum_association(fr2desk):
    gt, orb = fr2desk
    se3a = ate(gt, orb, fmt="tum", align="se3", max_diff=0.01)
    assert se3a["rmse"] == pytest.approx(0.008118977562045396, rel=1e-9)
    assert se3a["pairs"] == 2174
    assert se3a["mean"] == pytest.approx(0.007492, abs=1e-6) and se3a["max"] == pytest.approx(0.024300, abs=1e-6)
    sim3 = ate(gt, orb, fmt="tum", align="sim3", max_diff=0.01)
    assert sim3["rmse"] == pytest.approx(0.006123163030157291, rel=1e-9)
    assert sim3["scale"] == pytest.approx(0.9969698308, abs=1e-9)
    # evo's sensitivity figures: max_diff 0.005 -> 2107 pairs, rmse 0.008040
    tight = ate(gt, orb, fmt="tum", align="se3", max_diff=0.005)
    assert tight["pairs"] == 2107 and tight["rmse"] == pytest.approx(0.008040, abs=1e-6)


@needs_data
def test_association_ids_point_at_matched_poses(fr2desk):
    gt, orb = fr2desk
    pair = associate(gt, orb, "tum", 0.01)
    assert np.allclose(gt.poses[pair.ref_ids], np.array(pair.ref.poses_se3))
    assert np.allclose(orb.poses[pair.est_ids], np.array(pair.est.poses_se3))
    assert np.all(np.abs(gt.timestamps[pair.ref_ids] - orb.timestamps[pair.est_ids]) <= 0.01)


def _line(n=20, step=1.0):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = step * np.arange(n)
    poses[:, 0, 3] = 0.1 * np.sin(np.arange(n))
    return poses


def test_kitti_count_mismatch_and_empty_are_input_errors():
    ref = Trajectory(_line(20), name="gt.txt")
    est = Trajectory(_line(19), name="est.txt", meta={"path": "/some/est.txt"})
    with pytest.raises(InputError) as exc:
        ate(ref, est, fmt="kitti")
    assert exc.value.path == "/some/est.txt" and "19" in str(exc.value)
    with pytest.raises(InputError, match="empty"):
        ate(ref, Trajectory(np.zeros((0, 4, 4)), name="e.txt"), fmt="kitti")


def test_tum_without_pairs_is_input_error():
    t = np.arange(20) * 0.1
    ref = Trajectory(_line(20), t, name="gt.txt")
    est = Trajectory(_line(20), t + 100.0, name="late.txt")
    with pytest.raises(InputError) as exc:
        ate(ref, est, fmt="tum", max_diff=0.01)
    assert exc.value.path == "late.txt" and "max-diff" in str(exc.value)


# --- RPE --------------------------------------------------------------------------------------------

@needs_data
def test_kitti00_rpe_per_frame(kitti00, kitti00_figures):
    r = kitti00_figures["rpe"]
    assert r["trans_rmse"] == pytest.approx(0.027822, abs=1e-6)  # evo_rpe -as --delta 1
    assert r["pairs"] == 4540
    # rotation: independent numpy computation of the relative-pose error angles after the same Sim(3)
    gt, orb = kitti00
    pair = associate(gt, orb, "kitti")
    from lvo.eval import align_pair
    est, S, s = align_pair(pair, "sim3")
    P = np.array(est.poses_se3)
    Q = gt.poses
    E = np.linalg.inv(se3.relative(Q[:-1], Q[1:])) @ se3.relative(P[:-1], P[1:])
    ang = np.linalg.norm(se3.so3_log(E[:, :3, :3]), axis=-1)
    assert r["rot_rmse_deg"] == pytest.approx(np.degrees(np.sqrt(np.mean(ang ** 2))), rel=1e-6)
    assert rpe(gt, orb, "kitti", "sim3")["trans_rmse"] == pytest.approx(r["trans_rmse"], rel=1e-12)


# --- KITTI devkit metric ------------------------------------------------------------------------

@needs_data
def test_kitti00_devkit_figures(kitti00, kitti00_figures):
    k = kitti00_figures["kitti"]
    assert k["align"] == "none"
    assert k["t_err_percent"] == pytest.approx(0.69973, abs=5e-6)
    assert k["r_err_rad_per_m"] == pytest.approx(0.0000442183, abs=5e-11)
    assert k["r_err_deg_per_100m"] == pytest.approx(0.25335, abs=5e-6)
    assert set(k["per_length"]) == {"100", "200", "300", "400", "500", "600", "700", "800"}
    n = sum(v["segments"] for v in k["per_length"].values())
    assert n == k["segments"] > 3000
    mean_t = sum(v["t_err_percent"] * v["segments"] for v in k["per_length"].values()) / n
    assert mean_t == pytest.approx(k["t_err_percent"], rel=1e-12)
    # the SE(3) alignment is a rigid motion of the whole estimate: relative motions keep their errors
    gt, orb = kitti00
    assert kitti_metric(gt, orb, align="se3")["t_err_percent"] == pytest.approx(k["t_err_percent"], rel=1e-9)


def test_devkit_scaled_straight_line_known_answer():
    n = 1001  # 1 m steps along z, 1000 m
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 2, 3] = np.arange(n, dtype=np.float64)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    res = kitti_metric_poses(gt, est)
    # segments: first frame f every 10, last = f + L + 1 (the first frame *beyond* L m) must exist;
    # the segment is L + 1 m long, its error 0.02 (L + 1) m, divided by the nominal L
    want = {L: len(range(0, n - L - 1, 10)) for L in range(100, 900, 100)}
    assert {int(k): v["segments"] for k, v in res["per_length"].items()} == want
    assert res["segments"] == sum(want.values()) == 440
    for L in want:
        assert res["per_length"][str(L)]["t_err_percent"] == pytest.approx(2.0 * (L + 1) / L, rel=1e-9)
    want_mean = sum(c * 2.0 * (L + 1) / L for L, c in want.items()) / 440
    assert res["t_err_percent"] == pytest.approx(want_mean, rel=1e-9)
    assert res["r_err_rad_per_m"] == pytest.approx(0.0, abs=1e-7)
    seg = segment_errors(gt, est)
    assert np.all(seg["last"] - seg["first"] == seg["length"] + 1)
    # a "scale" alignment removes the scale error
    ref_t, est_t = Trajectory(gt, name="gt"), Trajectory(est, name="est")
    assert kitti_metric(ref_t, est_t, align="scale")["t_err_percent"] == pytest.approx(0.0, abs=1e-6)


def test_devkit_rotation_drift_known_answer():
    n, eps = 501, 1e-4  # straight line along z; the estimate yaws eps rad per frame, positions exact
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 2, 3] = np.arange(n, dtype=np.float64)
    est = gt.copy()
    est[:, :3, :3] = se3.so3_exp(np.outer(np.arange(n) * eps, [0.0, 1.0, 0.0]))
    seg = segment_errors(gt, est, lengths=(100.0, 200.0))
    frames = seg["last"] - seg["first"]
    assert np.allclose(seg["r_err"], frames * eps / seg["length"], rtol=1e-6)
    # trans(E) = R_f^T (d - R_f d) with d = frames along z: ||.|| = 2 frames sin(f eps / 2)
    want_t = 2 * frames * np.sin(seg["first"] * eps / 2) / seg["length"]
    assert np.allclose(seg["t_err"], want_t, atol=1e-12)


def test_devkit_short_path_has_no_segments():
    res = kitti_metric_poses(_line(30), _line(30))
    assert res["segments"] == 0 and res["t_err_percent"] is None and res["per_length"] == {}


# --- snippet ATE --------------------------------------------------------------------------------

def _random_traj(n, seed=0):
    rng = np.random.default_rng(seed)
    rel = se3.vec_to_mat(np.concatenate([rng.normal([0, 0, 1.0], 0.2, (n - 1, 3)),
                                         rng.normal(0, 0.05, (n - 1, 3))], axis=1))
    return se3.chain(rel)


def test_snippet_ate_zero_for_per_snippet_scale_and_rigid_motion():
    gt = _random_traj(40, seed=1)
    snippets = local_snippets(gt)
    assert snippets.shape == (36, 5, 4, 4)
    assert np.allclose(snippets[:, 0], np.eye(4))
    assert np.allclose(snippets[7, 3], se3.relative(gt[7], gt[10]))
    scaled = snippets.copy()
    scaled[:, :, :3, 3] *= np.random.default_rng(2).uniform(0.1, 10, (36, 1, 1))
    res = snippet_ate_from_snippets(list(scaled), snippets)
    assert res["count"] == 36 and res["mean"] == pytest.approx(0, abs=1e-12)
    # a whole trajectory moved by a Sim(3): re-basing removes the motion, the per-snippet scale the scale
    S = se3.make(se3.so3_exp(np.array([0.3, -1.0, 2.0])), np.array([5.0, -2.0, 7.0]))
    moved = S @ gt
    moved[:, :3, 3] = 3.0 * moved[:, :3, 3]
    res = snippet_ate_poses(gt, moved)
    assert res["mean"] == pytest.approx(0, abs=1e-9)


def test_snippet_ate_hand_case():
    gt = np.tile(np.eye(4), (5, 1, 1))
    gt[:, 2, 3] = np.arange(5.0)
    pred = gt.copy()
    pred[4, 0, 3] = 1.0  # last position off by 1 m sideways
    # s = sum(g.p)/sum(p.p) = 30/31; residual^2 = 30 (s-1)^2 + s^2 = 930/961; error = sqrt(930/961)/5
    want = math.sqrt(930.0) / 31.0 / 5.0
    res = snippet_ate_from_snippets([pred], [gt])
    assert res["mean"] == pytest.approx(want, rel=1e-12) and res["std"] == 0 and res["count"] == 1
    # the same snippet seen from a rotated and translated world frame (absolute poses) gives the same
    W = se3.make(se3.so3_exp(np.array([0.0, 0.7, 0.0])), np.array([10.0, 0.0, -3.0]))
    assert snippet_ate_from_snippets([W @ pred], [W @ gt])["mean"] == pytest.approx(want, rel=1e-9)


def test_snippet_ate_over_trajectory_known_case():
    gt = _random_traj(12, seed=3)
    est = gt.copy()
    est[6, :3, 3] += np.array([0.0, 0.5, 0.0])  # one perturbed pose lies in the snippets starting at 2..6
    res = snippet_ate_poses(gt, est)
    assert res["count"] == 8
    # independent: per snippet in a plain loop
    errs = []
    for i in range(8):
        g = np.array([np.linalg.inv(gt[i]) @ gt[i + k] for k in range(5)])[:, :3, 3]
        p = np.array([np.linalg.inv(est[i]) @ est[i + k] for k in range(5)])[:, :3, 3]
        s = np.sum(g * p) / np.sum(p * p)
        errs.append(np.sqrt(np.sum((s * p - g) ** 2)) / 5)
    errs = np.array(errs)
    assert np.all(errs[[0, 1, 7]] < 1e-9) and np.all(errs[2:7] > 1e-3)
    assert res["mean"] == pytest.approx(errs.mean(), rel=1e-9)
    assert res["std"] == pytest.approx(errs.std(), rel=1e-9)
    assert snippet_ate_poses(gt[:4], est[:4])["count"] == 0


@needs_data
def test_snippet_ate_on_reference_trajectories(kitti00_figures, fr2desk):
    s = kitti00_figures["snippet_ate"]
    assert s["count"] == 4541 - 4 and 0 < s["mean"] < 0.1
    t = snippet_ate(*fr2desk, fmt="tum", max_diff=0.01)
    assert t["count"] == 2174 - 4


def test_mean_odometry_baseline():
    M = se3.vec_to_mat(np.array([0.01, -0.02, 1.1, 0.002, 0.01, -0.003]))
    gt = se3.chain(np.repeat(M[None], 30, axis=0))
    assert np.allclose(mean_motion([Trajectory(gt)]), M, atol=1e-12)
    assert mean_odometry_snippet_ate(gt, M)["mean"] == pytest.approx(0, abs=1e-12)
    # two training trajectories with different motions: the mean of their pose vectors
    M2 = se3.vec_to_mat(np.array([0.03, 0.0, 0.9, 0.0, -0.01, 0.0]))
    gt2 = se3.chain(np.repeat(M2[None], 10, axis=0))
    v = (30 * se3.mat_to_vec(M) + 10 * se3.mat_to_vec(M2)) / 40
    assert np.allclose(mean_motion([gt, Trajectory(gt2)]), se3.vec_to_mat(v), atol=1e-12)
    res = mean_odometry_snippet_ate(_random_traj(20, seed=5), M)
    assert res["count"] == 16 and res["mean"] > 0.01


# --- report -------------------------------------------------------------------------------------

def test_report_table_and_files(tmp_path):
    gt = _random_traj(60, seed=7)
    noisy = gt.copy()
    noisy[:, :3, 3] += np.random.default_rng(8).normal(0, 0.05, (60, 3))
    figs = evaluate(Trajectory(gt, name="gt"), {"raw": Trajectory(noisy), "optimized": Trajectory(gt.copy())},
                    fmt="kitti", align="sim3")
    assert set(figs) == {"raw", "optimized"}
    assert set(figs["raw"]) == {"ate", "snippet_ate", "kitti", "rpe"}
    assert figs["optimized"]["ate"]["rmse"] < 1e-9 < figs["raw"]["ate"]["rmse"]
    assert figs["raw"]["kitti"]["segments"] == 0  # under 100 m: no devkit segment
    run = {"fps": 23.5, "keyframes": 12, "frames_lost": 0, "init_frames": 3, "peak_mb": 812.0}
    md = render_report_md(figs, run)
    assert "| figure | raw | optimized |" in md
    for label in ("frames/s", "keyframes", "frames lost", "initialization frames", "peak memory",
                  "ATE rmse", "snippet ATE mean", "RPE trans rmse"):
        assert label in md
    assert f"{figs['raw']['ate']['rmse']:.4f}" in md
    table = format_table(figs).splitlines()
    assert len(table) == 4 and table[2].startswith("raw") and table[3].startswith("optimized")
    jpath, mpath = write_report(tmp_path / "out", figs, run)
    loaded = json.loads(jpath.read_text())
    assert loaded["run"] == run
    assert loaded["estimates"]["raw"]["kitti"]["t_err_percent"] is None
    assert loaded["estimates"]["raw"]["ate"]["rmse"] == figs["raw"]["ate"]["rmse"]
    assert mpath.read_text() == md


def test_report_per_sequence(tmp_path):
    from lvo.eval import console_table

    gt = _random_traj(30, seed=11)
    est = gt.copy()
    est[:, :3, 3] += 0.01
    figs = {"09": evaluate(Trajectory(gt), {"09_raw": Trajectory(est)}), "10": {}}  # 10 has no ground truth
    run = {"09": {"fps": 25.0, "keyframes": 7}, "10": {"fps": 30.0, "keyframes": 9}}
    md = render_report_md(figs, run)
    assert "## Sequence 09" in md and "## Sequence 10" in md and "| 09_raw |" in md.replace("figure | ", "")
    assert md.index("| keyframes | 7 |") < md.index("## Sequence 10") < md.index("| keyframes | 9 |")
    assert "no ground truth" in md
    text = console_table(figs, run)
    assert "sequence 09: frames/s 25.00, keyframes 7" in text and "09_raw" in text
    jpath, _ = write_report(tmp_path, figs, run)
    assert json.loads(jpath.read_text())["estimates"]["10"] == {}


def test_plots_are_pngs(tmp_path):
    from lvo.eval import plot_error_over_distance, plot_top_view

    gt = _random_traj(30, seed=9)
    est = gt.copy()
    est[:, :3, 3] *= 0.5
    ref, ests = Trajectory(gt, name="gt"), {"half": Trajectory(est)}
    for fn, name in ((plot_top_view, "top.png"), (plot_error_over_distance, "err.png")):
        path = fn(tmp_path / name, ref, ests, fmt="kitti", align="sim3")
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_top_view(tmp_path / "nogt.png", None, ests).read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["err.png", "nogt.png", "top.png"]


# --- depth --------------------------------------------------------------------------------------

def test_depth_hand_computed_values():
    gt = np.full((4, 6), 10.0)
    gt[0, :] = 0.0    # no value
    gt[1, 0] = 90.0   # beyond max_depth: excluded
    pred = np.where(np.arange(6)[None, :] % 2 == 0, 11.0, 15.0) * np.ones((4, 1))
    m = depth_metrics(gt, pred, crop=False, median_scaling=False)
    # valid: rows 1-3 minus gt[1, 0] = 17 pixels; at 11 m: cols 2, 4 of row 1 and 3 + 3 in rows 2-3 = 8
    f11, f15 = 8 / 17, 9 / 17
    assert m["count"] == 1
    assert m["abs_rel"] == pytest.approx(0.1 * f11 + 0.5 * f15)
    assert m["sq_rel"] == pytest.approx(0.1 * f11 + 2.5 * f15)
    assert m["rmse"] == pytest.approx(math.sqrt(1 * f11 + 25 * f15))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(1.1) ** 2 * f11 + math.log(1.5) ** 2 * f15))
    assert m["a1"] == pytest.approx(f11) and m["a2"] == 1.0 and m["a3"] == 1.0
    # median scaling: a prediction off by a constant factor is exact after scaling
    exact = depth_metrics(gt, 0.25 * gt, crop=False)
    assert exact["abs_rel"] == pytest.approx(0, abs=1e-9) and exact["a1"] == 1.0
    assert exact["ratio_median"] == pytest.approx(4.0)


def test_depth_clamp_crop_resize_and_per_image_average():
    # clamp after scaling: prediction 100 m where gt is 50 m -> clamped to 80 -> abs_rel 0.6
    gt = np.full((3, 3), 50.0)
    assert depth_metrics(gt, np.full((3, 3), 100.0), crop=False, median_scaling=False)["abs_rel"] == pytest.approx(0.6)
    # the Garg crop of a 100 x 200 image: rows 40..98, cols 7..191
    mask = garg_crop_mask(100, 200)
    assert mask.sum() == 59 * 185 and mask[40, 7] and not mask[39, 7] and not mask[99, 100] and not mask[50, 192]
    gt = np.full((100, 200), 20.0)
    pred = np.full((100, 200), 20.0)
    pred[:40] = 70.0  # gross errors outside the crop
    assert depth_metrics(gt, pred, median_scaling=False)["abs_rel"] == pytest.approx(0, abs=1e-12)
    assert depth_metrics(gt, pred, crop=False, median_scaling=False)["abs_rel"] > 0.5
    # a half-resolution prediction is resized to the GT size
    assert depth_metrics(gt, np.full((50, 100), 22.0), median_scaling=False)["abs_rel"] == pytest.approx(0.1, rel=1e-6)
    # per-image average (not pixel-weighted)
    g1, g2 = np.full((2, 2), 10.0), np.full((4, 4), 10.0)
    m = depth_metrics([g1, g2], [np.full((2, 2), 11.0), np.full((4, 4), 13.0)], crop=False, median_scaling=False)
    assert m["abs_rel"] == pytest.approx(0.2) and m["count"] == 2


def test_depth_directories(tmp_path):
    rng = np.random.default_rng(4)
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gts, preds = [], []
    for i in range(3):
        gt = np.round(rng.uniform(2, 60, (40, 120)) * 256) / 256
        gt[rng.random((40, 120)) < 0.3] = 0
        pred = np.round(gt * rng.uniform(0.8, 1.2, gt.shape) * 0.5 * 256) / 256 + 1.0
        atomic_write_png(gt_dir / f"{i:06d}.png", encode_depth_png(gt))
        if i == 1:
            np.save(pred_dir / f"{i:06d}.npy", pred.astype(np.float32))
        else:
            atomic_write_png(pred_dir / f"{i:06d}.png", encode_depth_png(pred))
        gts.append(gt)
        preds.append(pred.astype(np.float32))
    res = evaluate_depth_dirs(pred_dir, gt_dir, progress=False)
    want = depth_metrics(gts, preds)
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
        assert res[k] == pytest.approx(want[k], rel=1e-5), k
    assert res["count"] == 3
    # errors name the file
    (pred_dir / "000002.png").unlink()
    with pytest.raises(InputError) as exc:
        evaluate_depth_dirs(pred_dir, gt_dir, progress=False)
    assert exc.value.path.endswith("000002.png") and "gt" in exc.value.path
    (pred_dir / "000002.png").write_bytes(b"not a png")
    with pytest.raises(InputError) as exc:
        evaluate_depth_dirs(pred_dir, gt_dir, progress=False)
    assert exc.value.path == str(pred_dir / "000002.png")
    (pred_dir / "000002.png").unlink()
    np.save(pred_dir / "000002.npy", np.zeros((2, 3, 4)))
    with pytest.raises(InputError, match="one"):
        evaluate_depth_dirs(pred_dir, gt_dir, progress=False)
    np.save(pred_dir / "000009.npy", np.ones((40, 120)))
    (pred_dir / "000002.npy").unlink()
    atomic_write_png(pred_dir / "000002.png", encode_depth_png(preds[2]))
    with pytest.raises(InputError) as exc:
        evaluate_depth_dirs(pred_dir, gt_dir, progress=False)
    assert exc.value.path.endswith("000009.npy")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no prediction depth files"):
        evaluate_depth_dirs(empty, gt_dir, progress=False)


def test_collinear_estimate_aligns_with_fallback():
    gt = np.tile(np.eye(4), (50, 1, 1))
    gt[:, 2, 3] = np.arange(50.0)
    est = gt.copy()
    est[:, :3, 3] = 0.5 * est[:, :3, 3] + np.array([1.0, 2.0, 3.0])
    a = ate(Trajectory(gt, name="gt"), Trajectory(est, name="line"), fmt="kitti", align="sim3")
    assert a["rmse"] == pytest.approx(0.0, abs=1e-9) and a["scale"] == pytest.approx(2.0, rel=1e-9)


def test_rotation_gain_tool_finds_an_under_rotation_and_undoes_it(kitti00):
    """tools/rotation_gain.py: a trajectory built from KITTI 00's ground truth with every relative
    rotation shrunk by 3 % has a heading slope of 0.97, and rescaling it by 1 / 0.97 gives the
    ground truth back (devkit t_err 0), while the shrunk one drifts."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "tools" / "rotation_gain.py"
    spec = importlib.util.spec_from_file_location("rotation_gain", path)
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    gt = kitti00[0].poses[:600]
    est = tool.rescaled(gt, 0.97)
    res = tool.figures(gt, est, [1, 10], [1 / 0.97])
    assert res["yaw_slope"]["1"] == pytest.approx(0.97, abs=2e-3)
    assert res["yaw_ratio"]["10"] == pytest.approx(0.97, abs=2e-3)
    assert res["rescaled"]["1.0"]["t_err_percent"] > 1.0
    assert res["rescaled"][str(1 / 0.97)]["t_err_percent"] < 1e-3
    assert np.allclose(tool.rescaled(est, 1 / 0.97), gt, atol=1e-6)


def test_ground_truth_consistency_finds_a_frame_whose_pose_is_off(synth_root, tmp_path):
    """lvo.eval.gt_check: on the synthetic world its exact ground truth explains the images' matches
    as well as their own two-view fit (Sampson ratio about 1, rotation errors within 0.2 deg, none
    flagged); with one frame's pose turned by 0.5 deg about the camera's y axis, exactly the two
    pairs that hold that frame are flagged, each reading a 0.5 deg heading error."""
    import dataclasses

    from lvo.data.source import open_input
    from lvo.eval.gt_check import ground_truth_consistency

    seq = open_input(synth_root / "sequences" / "09")
    exact = ground_truth_consistency(seq, gap=2, max_frames=30)
    assert len(exact["pairs"]) == 28 and exact["flagged"] == []
    assert 0.7 < exact["median_ratio"] < 1.3
    assert max(p["rot_deg"]["angle"] for p in exact["pairs"]) < 0.2

    poses = seq.ground_truth.poses.copy()
    turn = np.eye(4)
    turn[:3, :3] = se3.so3_exp(np.array([0.0, np.radians(0.5), 0.0]))
    poses[15] = poses[15] @ turn
    off = ground_truth_consistency(seq, dataclasses.replace(seq.ground_truth, poses=poses), gap=2, max_frames=30)
    assert off["flagged"] == [[13, 15], [15, 17]]
    by_pair = {tuple(p["frames"]): p for p in off["pairs"]}
    for pair in ((13, 15), (15, 17)):
        assert abs(by_pair[pair]["rot_deg"]["y"]) == pytest.approx(0.5, abs=0.1)
        assert by_pair[pair]["rot_z"] > 2 * exact["median_rot_z"]

    from lvo.eval.plots import ground_truth_consistency_figure, save_figure

    png = save_figure(tmp_path / "gt.png", ground_truth_consistency_figure(off))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_gt_consistency_tool_refuses_a_sequence_without_ground_truth(tmp_path):
    """tools/gt_consistency.py: a folder of images without poses -> one message, exit 2."""
    import subprocess
    import sys

    import cv2

    img = tmp_path / "frames"
    img.mkdir()
    for i in range(3):
        cv2.imwrite(str(img / f"{i:06d}.png"), np.full((48, 64, 3), 40 * i, np.uint8))
    cam = tmp_path / "frames" / "camera.yaml"
    cam.write_text("fx: 50\nfy: 50\ncx: 32\ncy: 24\nwidth: 64\nheight: 48\n")
    tool = Path(__file__).resolve().parents[1] / "tools" / "gt_consistency.py"
    r = subprocess.run([sys.executable, str(tool), str(img)], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "ground truth" in r.stderr
