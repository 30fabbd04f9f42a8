"""Issue 13 on the run and evaluation side: meaningless results refused or flagged, every bad input
caught before the run, with the file named, exit status 2 (3 for a run whose result means nothing)
and no traceback.  (The training, checkpoint and synthetic-writer cases: test_reliability_train.py.)"""
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from lvo.cli.eval import main as eval_main
from lvo.cli.run import EXIT_NOT_A_RESULT
from lvo.data.trajectory import Trajectory, read_kitti, write_kitti, write_tum


def _cli(module, *args):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def _refused(proc, *words):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    for w in words:
        assert w in proc.stderr, (w, proc.stderr)


def _kitti_copy(kitti_mini, root, frames, image_of):
    """A KITTI-layout sequence ``root/sequences/s`` whose frame i is ``image_of(i)``, with seq1's calibration."""
    src = kitti_mini / "sequences" / "seq1"
    dst = root / "sequences" / "s"
    (dst / "image_0").mkdir(parents=True)
    shutil.copy(src / "calib.txt", dst / "calib.txt")
    (dst / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(frames)))
    for i in range(frames):
        cv2.imwrite(str(dst / "image_0" / f"{i:06d}.png"), image_of(i))
    return root


@pytest.mark.parametrize("kind, verdict", [("static", "static"), ("black", "no_geometry")])
def test_a_run_that_means_nothing_says_so(kitti_mini, tmp_path, kind, verdict):
    """Identical frames (a camera at rest) and black frames (no features) finish, report why the result
    means nothing and exit with status 3; at rest the optimized trajectory stays at the origin."""
    first = cv2.imread(str(kitti_mini / "sequences" / "seq1" / "image_0" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    image = first if kind == "static" else np.zeros_like(first)
    root = _kitti_copy(kitti_mini, tmp_path / "data", 24, lambda i: image)
    out = tmp_path / "out"
    proc = _cli("lvo.cli.run", "--root", root, "--sequence", "s", "--out", out, "--no-progress")
    assert proc.returncode == EXIT_NOT_A_RESULT, proc.stderr
    assert "Traceback" not in proc.stderr and "not a result" in proc.stderr
    md = (out / "report.md").read_text()
    assert verdict in md
    if kind == "static":
        opt = read_kitti(out / "s_optimized.txt").poses
        assert np.allclose(opt, np.eye(4))
        assert "did not move" in proc.stderr


def test_sequence_names_stay_under_the_root(kitti_mini, tmp_path):
    for name in ("../poses", "/etc", ".."):
        _refused(_cli("lvo.cli.run", "--root", kitti_mini, "--sequence", name, "--out", tmp_path / "o"),
                 "not a path")
    assert not (tmp_path / "o").exists()


def test_too_few_frames_for_the_window_is_refused_before_running(kitti_mini, tmp_path):
    _refused(_cli("lvo.cli.run", "--root", kitti_mini, "--sequence", "seq1", "--max-frames", "3",
                  "--out", tmp_path / "o"), "--max-frames", "needs 5")


def test_comparison_with_the_wrong_length_is_refused_before_running(kitti_mini, tmp_path):
    gt = read_kitti(kitti_mini / "poses" / "seq1.txt")
    short = tmp_path / "orb.txt"
    write_kitti(short, Trajectory(gt.poses[:30]))
    proc = _cli("lvo.cli.run", "--root", kitti_mini, "--sequence", "seq1", "--compare", short, "--out",
                tmp_path / "o", "--no-progress")
    _refused(proc, "orb.txt", "30 poses")
    assert not (tmp_path / "o").exists()


def _kitti_lines(poses):
    return "".join(" ".join(repr(float(x)) for x in T[:3, :4].ravel()) + "\n" for T in poses)


def test_eval_refuses_a_reference_that_does_not_move(tmp_path):
    n = 30
    ref, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    ref.write_text(_kitti_lines(np.tile(np.eye(4), (n, 1, 1))))
    moving = np.tile(np.eye(4), (n, 1, 1))
    moving[:, 2, 3] = np.linspace(0, 10, n)
    est.write_text(_kitti_lines(moving))
    _refused(_cli("lvo.cli.eval", "traj", "--ref", ref, "--est", est, "--format", "kitti", "--align", "sim3"),
             "gt.txt", "does not move")
    assert eval_main(["traj", "--ref", str(ref), "--est", str(est), "--format", "kitti", "--align", "none"]) == 0


@pytest.mark.parametrize("case, words", [
    ("reflection", ["est.txt:3", "reflection"]),
    ("not_orthonormal", ["est.txt:2", "not orthonormal"]),
    ("singular", ["est.txt:4", "rotation is not a rotation"]),
])
def test_eval_refuses_rotations_that_are_not_rotations(tmp_path, case, words):
    n = 8
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 0, 3] = np.arange(n)
    ref = tmp_path / "gt.txt"
    ref.write_text(_kitti_lines(P))
    bad = P.copy()
    if case == "reflection":
        bad[2, :3, :3] = np.diag([1.0, 1.0, -1.0])
    elif case == "not_orthonormal":
        bad[1, :3, :3] *= 1.1
    else:
        bad[3, :3, :3] = 0.0
    est = tmp_path / "est.txt"
    est.write_text(_kitti_lines(bad))
    _refused(_cli("lvo.cli.eval", "traj", "--ref", ref, "--est", est, "--format", "kitti"), *words)


@pytest.mark.parametrize("case, words", [
    ("unsorted", ["est.tum:4", "out of order"]),
    ("duplicate", ["est.tum:4", "duplicate timestamp"]),
])
def test_eval_refuses_tum_estimates_out_of_time_order(tmp_path, case, words):
    n = 20
    t = np.arange(n) * 0.1
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 0, 3] = np.sin(t)
    P[:, 1, 3] = t
    ref = tmp_path / "gt.tum"
    write_tum(ref, Trajectory(P, t))
    est = tmp_path / "est.tum"
    write_tum(est, Trajectory(P, t))
    lines = est.read_text().splitlines()
    if case == "unsorted":
        lines[2], lines[3] = lines[3], lines[2]
    else:
        lines[3] = lines[2].split(" ", 1)[0] + " " + lines[3].split(" ", 1)[1]
    est.write_text("\n".join(lines) + "\n")
    _refused(_cli("lvo.cli.eval", "traj", "--ref", ref, "--est", est, "--format", "tum"), *words)


def test_run_output_folder_is_protected_and_written_as_a_set(kitti_mini, tmp_path):
    """A second run into the same --out is refused (its files untouched), --overwrite replaces only an
    earlier lvo-run output, and a folder that cannot be written is refused before the run."""
    base = ["lvo.cli.run", "--root", kitti_mini, "--sequence", "seq1", "--geometry-only", "--max-frames", "12",
            "--no-progress", "--out"]
    out = tmp_path / "out"
    assert _cli(*base, out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _refused(_cli(*base, out), str(out), "--overwrite")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    (out / "notes.txt").write_text("mine")
    _refused(_cli(*base, out, "--overwrite"), "notes.txt")
    (out / "notes.txt").unlink()
    assert _cli(*base, out, "--overwrite").returncode == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(before)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no staging folder left
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    _refused(_cli(*base, a_file), "a_file", "not a folder")
    _refused(_cli(*base, a_file / "below"), "a_file")


@pytest.mark.parametrize("focal", ["nan", "inf", "0.0", "-718.856"])
def test_bad_calibration_is_refused_before_any_frame(kitti_mini, tmp_path, focal):
    """lvo-run and lvo-train refuse a calib.txt with a NaN, infinite, zero or negative focal length,
    naming the file, before any frame is processed."""
    root = tmp_path / "data"
    src = kitti_mini / "sequences" / "seq1"
    dst = root / "sequences" / "00"
    shutil.copytree(src, dst)
    lines = (src / "calib.txt").read_text().splitlines()
    fields = lines[0].split()
    fields[1] = focal                     # P0: fx
    lines[0] = " ".join(fields)
    (dst / "calib.txt").write_text("\n".join(lines) + "\n")
    _refused(_cli("lvo.cli.run", "--root", root, "--sequence", "00", "--out", tmp_path / "o", "--no-progress"),
             "calib.txt")
    cfg = tmp_path / "train.yaml"
    cfg.write_text("data: {sequences: ['00'], height: 32, width: 96, workers: 0}\n"
                   "model: {n_frames: 3, depth_width: 0.125, pose_width: 0.125}\n"
                   "optim: {batch_size: 2, max_steps: 2}\nvalidation: {every: 0}\n")
    _refused(_cli("lvo.cli.train", "--config", cfg, "--data", root, "--out", tmp_path / "t", "--no-progress"),
             "calib.txt")
    assert not (tmp_path / "o").exists() and not (tmp_path / "t").exists()


def test_a_full_disk_leaves_nothing_half_written(kitti_mini, tmp_path):
    """Writing the outputs fails part-way (a file-size limit stands in for a full disk): one line naming
    --out, exit 2, no output folder and no staging folder left behind."""
    import resource
    import signal

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a write past the limit fails with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))

    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "lvo.cli.run", "--root", str(kitti_mini), "--sequence", "seq1",
                           "--geometry-only", "--max-frames", "12", "--no-progress", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, preexec_fn=small_files)
    _refused(proc, str(out), "writing the outputs failed")
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
