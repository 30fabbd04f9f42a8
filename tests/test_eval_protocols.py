"""lvo-eval against the protocols the field publishes with, each re-implemented here from its
description and not from lvo's code: the kitti-odom-eval toolbox (frame-indexed KITTI files, its
7dof/6dof/scale/scale_7dof alignments, t_err/r_err, ATE, RPE), TUM's evaluate_rpe.py (pairs 1 s
apart), EuRoC ground truth in the body frame, and bad frame-indexed files."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lvo.cli.eval import main
from lvo.data.trajectory import Trajectory, read_kitti, read_trajectory, write_kitti, write_tum
from lvo.errors import InputError
from lvo.eval import associate, evaluate, snippet_ate_poses
from lvo.geometry import se3

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
KITTI_EVAL = SHARED / "kitti_eval"
TRAJ = SHARED / "trajectories"
needs_kitti_eval = pytest.mark.skipif(not KITTI_EVAL.is_dir(), reason=f"{KITTI_EVAL} not found")
needs_traj = pytest.mark.skipif(not TRAJ.is_dir(), reason=f"{TRAJ} not found")
DROPPED = {"09": 2, "10": 4}  # the frames a windowed learned-VO method cannot estimate


# --- the kitti-odom-eval protocol, written out here on dicts {frame: 4x4} -----------------------

def _tb_load(path: Path) -> dict[int, np.ndarray]:
    """Each line: optional frame index, then 12 numbers; without the index the line count is the frame."""
    poses = {}
    for count, line in enumerate(Path(path).read_text().splitlines()):
        vals = [float(v) for v in line.split()]
        P = np.eye(4)
        P[:3, :4] = np.reshape(vals[-12:], (3, 4))
        poses[int(vals[0]) if len(vals) == 13 else count] = P
    return poses


def _tb_umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool):
    """Umeyama (1991) for 3xN point sets, x onto y: (R, t, c)."""
    n = x.shape[1]
    mx, my = x.mean(axis=1, keepdims=True), y.mean(axis=1, keepdims=True)
    var_x = np.sum((x - mx) ** 2) / n
    u, d, vt = np.linalg.svd((y - my) @ (x - mx).T / n)
    S = np.diag([1.0, 1.0, -1.0 if np.linalg.det(u) * np.linalg.det(vt) < 0 else 1.0])
    R = u @ S @ vt
    c = np.trace(np.diag(d) @ S) / var_x if with_scale else 1.0
    return R, (my - c * R @ mx).ravel(), c


def _tb_angle(E: np.ndarray) -> float:
    return math.acos(max(min(0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0), 1.0), -1.0))


def _toolbox(gt_path: Path, est_path: Path, align: str) -> dict:
    gt, est = _tb_load(gt_path), _tb_load(est_path)
    k0 = sorted(est)[0]
    est0_inv, gt0_inv = np.linalg.inv(est[k0]), np.linalg.inv(gt[k0])
    for k in est:  # both re-based to the estimate's first frame (the toolbox re-bases the frames it has)
        est[k] = est0_inv @ est[k]
        gt[k] = gt0_inv @ gt[k]
    xs = np.array([est[k][:3, 3] for k in est]).T
    ys = np.array([gt[k][:3, 3] for k in est]).T
    if align == "scale":
        s = np.sum(xs * ys) / np.sum(xs * xs)
        for k in est:
            est[k][:3, 3] *= s
    else:
        R, t, s = _tb_umeyama(xs, ys, align != "6dof")
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, t
        for k in est:
            est[k][:3, 3] *= s
            if align in ("7dof", "6dof"):
                est[k] = A @ est[k]
    keys = sorted(gt)
    dist = [0.0]
    for a, b in zip(keys[:-1], keys[1:]):
        dist.append(dist[-1] + float(np.linalg.norm(gt[a][:3, 3] - gt[b][:3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), 10):
        for length in range(100, 900, 100):
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), None)
            if last is None or first not in est or last not in est:
                continue
            E = np.linalg.inv(np.linalg.inv(est[first]) @ est[last]) @ (np.linalg.inv(gt[first]) @ gt[last])
            t_errs.append(np.linalg.norm(E[:3, 3]) / length)
            r_errs.append(_tb_angle(E) / length)
    ate = math.sqrt(np.mean([np.sum((gt[k][:3, 3] - est[k][:3, 3]) ** 2) for k in est]))
    rpe_t, rpe_r = [], []
    for k in sorted(est)[:-1]:
        E = np.linalg.inv(np.linalg.inv(gt[k]) @ gt[k + 1]) @ (np.linalg.inv(est[k]) @ est[k + 1])
        rpe_t.append(np.linalg.norm(E[:3, 3]))
        rpe_r.append(_tb_angle(E))
    return {"t_err_percent": 100 * np.mean(t_errs), "r_err_deg_per_100m": np.degrees(np.mean(r_errs)) * 100,
            "segments": len(t_errs), "ate_rmse": ate, "rpe_trans_mean": np.mean(rpe_t),
            "rpe_rot_mean_deg": np.degrees(np.mean(rpe_r)), "scale": s}


@pytest.fixture(scope="module")
def kitti_eval_files(tmp_path_factory):
    """(gt, estimate) per sequence and variant: the files as shipped, and the estimate in the
    frame-indexed format with its first frames missing (the lines copied verbatim, index in front)."""
    if not KITTI_EVAL.is_dir():
        pytest.skip(f"{KITTI_EVAL} not found")
    tmp = tmp_path_factory.mktemp("indexed")
    out = {}
    for seq, drop in DROPPED.items():
        gt, est = KITTI_EVAL / "poses" / f"{seq}.txt", KITTI_EVAL / "estimates" / f"{seq}.txt"
        lines = est.read_text().splitlines()
        indexed = tmp / f"{seq}.txt"
        if len(lines[0].split()) == 13:  # shipped with the index already
            indexed.write_text(est.read_text())
        else:
            indexed.write_text("".join(f"{i} {line}\n" for i, line in enumerate(lines) if i >= drop))
        out[(seq, "as shipped")] = (gt, est)
        out[(seq, "indexed")] = (gt, indexed)
    return out


def _cli_figures(tmp_path, capsys, argv) -> dict:
    out = tmp_path / "f.json"
    assert main([*argv, "--json", str(out)]) == 0
    capsys.readouterr()
    return next(iter(json.loads(out.read_text()).values()))


@needs_kitti_eval
@pytest.mark.parametrize("variant", ["as shipped", "indexed"])
@pytest.mark.parametrize("seq", ["09", "10"])
@pytest.mark.parametrize("align", ["7dof", "6dof", "scale", "scale_7dof"])
def test_kitti_odom_eval_protocols_match_independent_implementation(kitti_eval_files, tmp_path, capsys, seq,
                                                                    variant, align):
    gt, est = kitti_eval_files[(seq, variant)]
    f = _cli_figures(tmp_path, capsys, ["traj", "--ref", str(gt), "--est", str(est), "--format", "kitti",
                                        "--kitti-align", align])
    want = _toolbox(gt, est, align)
    k = f["kitti"]
    assert k["protocol"] == f"kitti-odom-eval {align}" and k["align"] == align
    assert k["segments"] == want["segments"] > 400
    for key in ("t_err_percent", "r_err_deg_per_100m", "ate_rmse", "rpe_trans_mean", "rpe_rot_mean_deg", "scale"):
        assert k[key] == pytest.approx(want[key], rel=1e-9, abs=1e-12), key
    n = len(_tb_load(est))
    assert f["ate"]["pairs"] == n and k["rpe_pairs"] == n - 1


@needs_kitti_eval
def test_indexed_estimate_ate_rpe_on_common_frames_and_segments_on_full_gt(kitti_eval_files, tmp_path, capsys):
    """ATE/RPE over the frames both have (evo on the cut ground truth); segments laid on the full
    ground truth: a segment whose first or last frame the estimate lacks is not counted."""
    import copy

    from evo.core import metrics
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PosePath3D
    from evo.main_ape import ape

    gt_path, est_path = kitti_eval_files[("09", "indexed")]
    f = _cli_figures(tmp_path, capsys, ["traj", "--ref", str(gt_path), "--est", str(est_path), "--format", "kitti"])
    gt = _tb_load(gt_path)
    est = _tb_load(est_path)
    frames = sorted(est)
    ref_cut = PosePath3D(poses_se3=[gt[k] for k in frames])
    est_evo = PosePath3D(poses_se3=[est[k] for k in frames])
    res = ape(ref_cut, copy.deepcopy(est_evo), PoseRelation.translation_part, align=True, correct_scale=True)
    assert f["ate"]["rmse"] == pytest.approx(res.stats["rmse"], rel=1e-9) and f["ate"]["pairs"] == len(frames)
    aligned = copy.deepcopy(est_evo)
    aligned.align(ref_cut, correct_scale=True)
    m = metrics.RPE(PoseRelation.translation_part, delta=1, delta_unit=Unit.frames, all_pairs=False)
    m.process_data((ref_cut, aligned))
    assert f["rpe"]["trans_rmse"] == pytest.approx(m.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    # devkit segments (no alignment): first frames 0, 10, ... and lengths from the full ground truth,
    # kept where the estimate has the first and the last frame
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff([gt[k][:3, 3] for k in sorted(gt)], axis=0),
                                                           axis=1))])
    segs = [(first, int(np.argmax(dist > dist[first] + L))) for first in range(0, len(gt), 10)
            for L in range(100, 900, 100) if dist[-1] > dist[first] + L]
    kept = [(a, b) for a, b in segs if a in est and b in est]
    assert len(kept) < len(segs) and f["kitti"]["segments"] == len(kept)


def test_estimate_with_a_gap_scores_only_pairs_and_snippets_inside_its_stretches():
    rng = np.random.default_rng(3)
    rel = se3.vec_to_mat(np.concatenate([rng.normal([0, 0, 1.0], 0.1, (59, 3)), rng.normal(0, 0.02, (59, 3))], 1))
    gt = se3.chain(rel)
    noisy = gt @ se3.vec_to_mat(np.concatenate([rng.normal(0, 0.05, (60, 3)), rng.normal(0, 0.01, (60, 3))], 1))
    keep = np.r_[0:25, 31:60]  # frames 25..30 missing
    est = Trajectory(noisy[keep], name="gap", frame_ids=keep)
    f = evaluate(Trajectory(gt, name="gt"), {"gap": est}, fmt="kitti", align="none")["gap"]
    # relative errors of consecutive frames, gap pairs (24, 31) excluded
    pairs = [(a, a + 1) for a in keep if a + 1 in set(keep)]
    errs = [np.linalg.norm((np.linalg.inv(np.linalg.inv(gt[a]) @ gt[b]) @ (np.linalg.inv(noisy[a]) @ noisy[b]))[:3, 3])
            for a, b in pairs]
    assert f["rpe"]["pairs"] == len(pairs) == 52
    assert f["rpe"]["trans_rmse"] == pytest.approx(math.sqrt(np.mean(np.square(errs))), rel=1e-9)
    assert f["ate"]["pairs"] == len(keep)
    # snippets of 5 consecutive frames only: 21 before the gap, 25 after
    assert f["snippet_ate"]["count"] == (25 - 4) + (29 - 4)
    both = snippet_ate_poses(gt[keep], noisy[keep])
    assert both["count"] == len(keep) - 4  # without frames every window would count
    # kitti-odom-eval RPE ("--rpe kitti"): mean over the same consecutive pairs
    k = evaluate(Trajectory(gt, name="gt"), {"gap": est}, fmt="kitti", align="none", rpe="kitti")["gap"]["rpe"]
    assert k["pairs"] == 52 and k["trans"] == pytest.approx(np.mean(errs), rel=1e-9) and k["statistic"] == "mean"


@needs_kitti_eval
def test_rpe_kitti_equals_the_toolbox_7dof_rpe(kitti_eval_files, tmp_path, capsys):
    gt, est = kitti_eval_files[("10", "indexed")]
    f = _cli_figures(tmp_path, capsys, ["traj", "--ref", str(gt), "--est", str(est), "--format", "kitti",
                                        "--align", "sim3", "--rpe", "kitti"])
    want = _toolbox(gt, est, "7dof")
    assert f["rpe"]["protocol"] == "kitti" and f["rpe"]["trans"] == pytest.approx(want["rpe_trans_mean"], rel=1e-7)
    assert f["rpe"]["rot_deg"] == pytest.approx(want["rpe_rot_mean_deg"], rel=1e-7)


# --- bad frame-indexed files ---------------------------------------------------------------------

def _pose_line(k: int) -> str:
    return " ".join(str(v) for v in np.eye(4)[:3, :4].ravel() + np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, k]))


@pytest.mark.parametrize("lines, line, words", [
    ([f"0 {_pose_line(0)}", f"2 {_pose_line(1)}", f"1 {_pose_line(2)}"], 3, "must increase"),
    ([f"0 {_pose_line(0)}", f"# comment", f"0 {_pose_line(1)}"], 3, "duplicate frame index 0"),
    ([f"0 {_pose_line(0)}", _pose_line(1)], 2, "13 on line 1"),
    ([_pose_line(0), f"1 {_pose_line(1)}"], 2, "12 on line 1"),
    ([f"0 {_pose_line(0)}", f"1.5 {_pose_line(1)}"], 2, "non-negative integer"),
    ([f"-1 {_pose_line(0)}"], 1, "non-negative integer"),
])
def test_bad_frame_index_files_are_input_errors_with_line(tmp_path, capsys, lines, line, words):
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as exc:
        read_kitti(path)
    assert exc.value.path == str(path) and exc.value.line == line and words in exc.value.message
    ref = tmp_path / "gt.txt"
    write_kitti(ref, Trajectory(np.tile(np.eye(4), (5, 1, 1))))
    with pytest.raises(SystemExit) as sysexit:
        main(["traj", "--ref", str(ref), "--est", str(path), "--format", "kitti"])
    err = capsys.readouterr().err.strip()
    assert sysexit.value.code == 2 and err.startswith(f"error: {path}:{line}: ") and "Traceback" not in err


def test_estimate_frames_outside_the_reference_are_input_errors(tmp_path):
    gt = Trajectory(np.tile(np.eye(4), (10, 1, 1)), name="gt")
    est = Trajectory(np.tile(np.eye(4), (3, 1, 1)), name="est", frame_ids=np.array([7, 9, 12]), meta={"path": "e.txt"})
    with pytest.raises(InputError, match="frame 12 of the estimate is not in the reference") as exc:
        associate(gt, est, "kitti")
    assert exc.value.path == "e.txt"


def test_frame_indexed_round_trip_and_per_frame_timestamps(tmp_path):
    rng = np.random.default_rng(0)
    poses = se3.vec_to_mat(rng.normal(0, 1, (4, 6)))
    path = tmp_path / "i.txt"
    write_kitti(path, Trajectory(poses, frame_ids=np.array([3, 4, 8, 20])))
    assert all(len(line.split()) == 13 for line in path.read_text().splitlines())
    times = 0.1 * np.arange(30)
    back = read_kitti(path, timestamps=times)
    assert np.array_equal(back.frame_ids, [3, 4, 8, 20]) and np.array_equal(back.poses, poses)
    assert np.allclose(back.timestamps, times[[3, 4, 8, 20]])
    with pytest.raises(InputError, match="frame index 20 but only 10 timestamps"):
        read_kitti(path, timestamps=times[:10])
    write_kitti(tmp_path / "p.txt", Trajectory(poses))
    assert read_kitti(tmp_path / "p.txt").frame_ids is None


def test_compare_file_with_frame_index(tmp_path):
    from lvo.outputs import read_comparison

    like = Trajectory(np.tile(np.eye(4), (10, 1, 1)), 100.0 + np.arange(10.0))
    path = tmp_path / "cmp.txt"
    write_kitti(path, Trajectory(np.tile(np.eye(4), (3, 1, 1)), frame_ids=np.array([2, 5, 9])))
    traj = read_comparison(path, like)
    assert np.array_equal(traj.frame_ids, [2, 5, 9]) and np.array_equal(traj.timestamps, [102.0, 105.0, 109.0])
    write_kitti(path, Trajectory(np.tile(np.eye(4), (2, 1, 1)), frame_ids=np.array([2, 10])))
    with pytest.raises(InputError, match="frame index 10, but the run has 10 frames"):
        read_comparison(path, like)


# --- TUM evaluate_rpe.py, fixed delta 1 s ---------------------------------------------------------

def _tum_read(path: Path) -> dict[float, np.ndarray]:
    traj = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        t, x, y, z, qx, qy, qz, qw = (float(v) for v in line.split())
        q = np.array([qx, qy, qz, qw])
        q *= math.sqrt(2.0 / q.dot(q))
        Q = np.outer(q, q)
        traj[t] = np.array([[1 - Q[1, 1] - Q[2, 2], Q[0, 1] - Q[2, 3], Q[0, 2] + Q[1, 3], x],
                            [Q[0, 1] + Q[2, 3], 1 - Q[0, 0] - Q[2, 2], Q[1, 2] - Q[0, 3], y],
                            [Q[0, 2] - Q[1, 3], Q[1, 2] + Q[0, 3], 1 - Q[0, 0] - Q[1, 1], z],
                            [0, 0, 0, 1.0]])
    return traj


def _closest(L: list[float], t: float) -> int:
    """The script's binary search for the nearest element."""
    lo, hi, best, diff = 0, len(L), 0, abs(L[0] - t)
    while lo < hi:
        mid = (lo + hi) // 2
        if abs(L[mid] - t) < diff:
            diff, best = abs(L[mid] - t), mid
        if t == L[mid]:
            return mid
        if L[mid] > t:
            hi = mid
        else:
            lo = mid + 1
    return best


def _tum_rpe(gt_path: Path, est_path: Path, scale: float = 1.0, delta: float = 1.0) -> dict:
    gt, est = _tum_read(gt_path), _tum_read(est_path)
    sg, se = sorted(gt), sorted(est)
    pairs = [(i, j) for i in range(len(se)) for j in [_closest(se, se[i] + delta)] if j != len(se) - 1]
    max_dt = 2 * np.median(np.diff(sg))
    trans, rot = [], []
    for i, j in pairs:
        g0, g1 = sg[_closest(sg, se[i])], sg[_closest(sg, se[j])]
        if abs(g0 - se[i]) > max_dt or abs(g1 - se[j]) > max_dt:
            continue
        rel = np.linalg.inv(est[se[j]]) @ est[se[i]]
        rel[:3, 3] *= scale
        E = np.linalg.inv(rel) @ (np.linalg.inv(gt[g1]) @ gt[g0])
        trans.append(np.linalg.norm(E[:3, 3]))
        rot.append(math.acos(min(1, max(-1, (np.trace(E[:3, :3]) - 1) / 2))))
    trans, rot = np.array(trans), np.array(rot)
    return {"pairs": len(trans), "trans_rmse": math.sqrt(trans.dot(trans) / len(trans)),
            "rot_rmse_deg": math.sqrt(rot.dot(rot) / len(rot)) * 180 / math.pi, "trans_mean": trans.mean()}


@needs_traj
@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_rpe_tum_matches_evaluate_rpe(tmp_path, capsys, align):
    gt, est = TRAJ / "fr2_desk_groundtruth.txt", TRAJ / "fr2_desk_ORB.txt"
    f = _cli_figures(tmp_path, capsys, ["traj", "--ref", str(gt), "--est", str(est), "--format", "tum",
                                        "--align", align, "--rpe", "tum"])
    scale = 1.0
    if align == "sim3":  # the script's --scale: the Sim(3) scale, from evo directly
        from evo.core import sync
        from evo.tools import file_interface

        r, e = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt)),
                                           file_interface.read_tum_trajectory_file(str(est)), max_diff=0.01)
        scale = e.align(r, correct_scale=True)[2]
    want = _tum_rpe(gt, est, scale)
    r = f["rpe"]
    assert r["protocol"] == "tum" and r["delta"] == 1.0 and r["delta_unit"] == "s" and r["statistic"] == "rmse"
    assert r["pairs"] == want["pairs"] > 1000
    assert r["trans"] == r["trans_rmse"] == pytest.approx(want["trans_rmse"], rel=1e-9)
    assert r["rot_deg"] == pytest.approx(want["rot_rmse_deg"], rel=1e-9)
    assert r["trans_mean"] == pytest.approx(want["trans_mean"], rel=1e-9)


def test_rpe_tum_needs_timestamps(tmp_path, capsys):
    ref = tmp_path / "gt.txt"
    write_kitti(ref, Trajectory(se3.chain(se3.vec_to_mat(np.tile([0, 0, 1.0, 0, 0, 0], (9, 1))))))
    with pytest.raises(SystemExit) as exc:
        main(["traj", "--ref", str(ref), "--est", str(ref), "--format", "kitti", "--rpe", "tum"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "needs timestamps" in err and str(ref) in err


# --- EuRoC ground truth (body frame) with the camera's T_BS ----------------------------------------

def _euroc_case(tmp_path, T_BS):
    from scipy.spatial.transform import Rotation

    t = np.arange(2000) * 0.005  # 10 s at 200 Hz
    T_WC = np.tile(np.eye(4), (len(t), 1, 1))
    T_WC[:, :3, :3] = Rotation.from_euler("xyz", np.c_[0.3 * np.sin(t), 0.2 * np.cos(0.7 * t), 0.5 * t]).as_matrix()
    T_WC[:, :3, 3] = np.c_[2 * np.sin(0.4 * t), np.cos(0.3 * t), 0.2 * t]
    T_WB = T_WC @ np.linalg.inv(T_BS)
    q = Rotation.from_matrix(T_WB[:, :3, :3]).as_quat()  # x y z w
    ns = 1403636579758555392 + np.round(t * 1e9).astype(np.int64)
    gt = tmp_path / "data.csv"
    gt.write_text("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
                  "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
                  "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                  "b_a_RS_S_z [m s^-2]\n"
                  + "".join(f"{n}," + ",".join(repr(float(v)) for v in (*p, qq[3], qq[0], qq[1], qq[2]))
                            + ",0.0" * 9 + "\n" for n, p, qq in zip(ns, T_WB[:, :3, 3], q)))
    # the estimate: the camera at 20 Hz, in another world frame and at half the scale (monocular)
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("z", 1.0).as_matrix()
    S[:3, 3] = [5.0, -1.0, 2.0]
    est_poses = S @ T_WC[::10]
    est_poses[:, :3, 3] = 0.5 * (est_poses[:, :3, 3] - S[:3, 3]) + S[:3, 3]
    est = tmp_path / "est.tum"
    write_tum(est, Trajectory(est_poses, ns[::10] * 1e-9))
    return gt, est, ns


def _write_sensor_yaml(path: Path, T: np.ndarray):
    path.write_text("sensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [" +
                    ", ".join(repr(float(v)) for v in T.ravel()) + "]\nrate_hz: 20\n")


def test_euroc_groundtruth_with_camera_to_body_transform(tmp_path, capsys):
    from evo.tools import file_interface
    from scipy.spatial.transform import Rotation

    T_BS = np.eye(4)
    T_BS[:3, :3] = Rotation.from_euler("xyz", [0.01, -0.02, 1.56]).as_matrix()
    T_BS[:3, 3] = [-0.0216, -0.0647, 0.0098]
    gt, est, ns = _euroc_case(tmp_path, T_BS)
    yaml_path = tmp_path / "sensor.yaml"
    _write_sensor_yaml(yaml_path, T_BS)
    # the body poses as evo's own EuRoC reader gives them
    body = read_trajectory(gt, "euroc")
    ev = file_interface.read_euroc_csv_trajectory(str(gt))
    assert np.allclose(body.poses, np.asarray(ev.poses_se3), atol=1e-12)
    assert np.allclose(body.timestamps, ev.timestamps, atol=1e-6)
    f = _cli_figures(tmp_path, capsys, ["traj", "--ref", str(gt), "--est", str(est), "--format", "euroc",
                                        "--camera-yaml", str(yaml_path), "--align", "sim3"])
    assert f["ate"]["pairs"] == 200 and f["ate"]["rmse"] == pytest.approx(0.0, abs=1e-6)
    assert f["ate"]["scale"] == pytest.approx(2.0, rel=1e-6)
    assert f["rpe"]["trans_rmse"] == pytest.approx(0.0, abs=1e-6)
    # with the body frame taken for the camera (T_BS = I) the lever arm and the rotation show
    _write_sensor_yaml(yaml_path, np.eye(4))
    wrong = _cli_figures(tmp_path, capsys, ["traj", "--ref", str(gt), "--est", str(est), "--format", "euroc",
                                            "--camera-yaml", str(yaml_path), "--align", "sim3"])
    assert wrong["ate"]["rmse"] > 1e-3 and wrong["rpe"]["rot_rmse_deg"] > 0.01


def test_euroc_bad_inputs(tmp_path, capsys):
    gt, est, _ = _euroc_case(tmp_path, np.eye(4))
    with pytest.raises(SystemExit) as exc:
        main(["traj", "--ref", str(gt), "--est", str(est), "--format", "euroc"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--camera-yaml" in err and str(gt) in err
    bad_yaml = tmp_path / "bad.yaml"
    T = np.eye(4)
    T[0, 0] = 2.0
    _write_sensor_yaml(bad_yaml, T)
    with pytest.raises(InputError, match="not a rigid transform") as e:
        from lvo.data.trajectory import read_sensor_extrinsics
        read_sensor_extrinsics(bad_yaml)
    assert e.value.path == str(bad_yaml)
    lines = gt.read_text().splitlines()
    lines[5] = lines[5].split(",", 1)[0] + ",1.0,2.0"
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as e:
        read_trajectory(bad_csv, "euroc")
    assert e.value.line == 6 and e.value.path == str(bad_csv)


# --- the alignment: evo's Umeyama, scipy's Kabsch where evo refuses collinear points ------------

def test_alignment_is_evos_umeyama_and_the_collinear_fallback_is_least_squares():
    from evo.core.geometry import umeyama_alignment
    from scipy.spatial.transform import Rotation

    from lvo.eval import collinear_alignment, umeyama_fit

    rng = np.random.default_rng(5)
    x = rng.normal(0, 3, (3, 40))
    R_true = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    y = 0.7 * R_true @ x + np.array([[1.0], [-2.0], [0.5]]) + rng.normal(0, 0.01, (3, 40))
    for with_scale in (True, False):
        got, want = umeyama_fit(x, y, with_scale), umeyama_alignment(x, y, with_scale)
        assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(got, want))
    # a straight estimate (evo refuses it) mapped onto a straight reference along another direction
    t = np.linspace(0, 50, 60)
    line = np.outer([0.0, 0.0, 1.0], t) + np.array([[3.0], [1.0], [0.0]])
    ref = 2.5 * np.outer(np.array([1.0, 2.0, 2.0]) / 3.0, t) + np.array([[-4.0], [0.0], [7.0]])
    R, tr, s = collinear_alignment(line, ref, with_scale=True)
    assert s == pytest.approx(2.5, rel=1e-12) and np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) > 0
    assert np.allclose(s * R @ line + tr[:, None], ref, atol=1e-9)
    assert np.allclose(umeyama_fit(line, ref, True)[2], 2.5)
