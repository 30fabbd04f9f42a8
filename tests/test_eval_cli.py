"""``lvo-eval`` end to end: JSON content, plots, evo result archives, and bad input (exit 2, one
message naming the file, no output file)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lvo.cli.eval import main
from lvo.data.frames import encode_depth_png
from lvo.data.trajectory import Trajectory, write_kitti, write_tum
from lvo.fileio import atomic_write_png
from lvo.geometry import se3

DATA = Path(__file__).parents[2] / "shared" / "data" / "trajectories"
needs_data = pytest.mark.usefixtures("trajectories_dir")  # skips without ../shared, fails under LVO_REQUIRE_DATA=1
PNG = b"\x89PNG\r\n\x1a\n"


def _traj(n=40, seed=0):
    rng = np.random.default_rng(seed)
    rel = se3.vec_to_mat(np.concatenate([rng.normal([0, 0, 1.0], 0.2, (n - 1, 3)),
                                         rng.normal(0, 0.05, (n - 1, 3))], axis=1))
    return se3.chain(rel)


def _bad(capsys, argv, culprit: Path, *outputs: Path):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and str(culprit) in err and "Traceback" not in err
    assert len(err.splitlines()) == 1
    for out in outputs:
        assert not out.exists()
        assert not any(out.parent.glob(f".{out.name}*")) if out.parent.exists() else True
    return err


@needs_data
def test_traj_kitti_end_to_end(tmp_path, capsys):
    from evo.tools import file_interface

    out_json, plot, res_dir = tmp_path / "o" / "figs.json", tmp_path / "o" / "top.png", tmp_path / "res"
    rc = main(["traj", "--ref", str(DATA / "KITTI_00_gt.txt"), "--est", str(DATA / "KITTI_00_ORB.txt"),
               "--format", "kitti", "--align", "sim3", "--json", str(out_json), "--plot", str(plot),
               "--save-results", str(res_dir)])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "KITTI_00_ORB.txt" in stdout and "0.9377" in stdout
    figs = json.loads(out_json.read_text())
    assert list(figs) == ["KITTI_00_ORB.txt"]
    f = figs["KITTI_00_ORB.txt"]
    assert set(f) == {"ate", "snippet_ate", "kitti", "rpe"}
    assert f["ate"]["rmse"] == pytest.approx(0.937709073611404, rel=1e-9) and f["ate"]["pairs"] == 4541
    assert f["kitti"]["t_err_percent"] == pytest.approx(0.69973, abs=5e-6)
    assert f["kitti"]["r_err_deg_per_100m"] == pytest.approx(0.25335, abs=5e-6)
    assert {"mean", "std", "count"} <= set(f["snippet_ate"]) and f["snippet_ate"]["count"] == 4537
    assert f["rpe"]["trans_rmse"] == pytest.approx(0.027822, abs=1e-6) and f["rpe"]["rot_rmse_deg"] > 0
    assert plot.read_bytes()[:8] == PNG
    assert (tmp_path / "o" / "top_error.png").read_bytes()[:8] == PNG
    res = file_interface.load_res_file(res_dir / "KITTI_00_ORB_ape.zip", load_trajectories=True)
    assert res.stats["rmse"] == pytest.approx(0.937709073611404, rel=1e-12)
    assert "Sim(3)" in res.info["title"] and len(res.np_arrays["error_array"]) == 4541
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["figs.json", "top.png", "top_error.png"]


@needs_data
def test_traj_tum_two_estimates(tmp_path, capsys):
    other = tmp_path / "sub" / "fr2_desk_ORB.txt"  # same file name in another folder: keys become paths
    other.parent.mkdir()
    other.write_text((DATA / "fr2_desk_ORB.txt").read_text())
    out = tmp_path / "f.json"
    main(["traj", "--ref", str(DATA / "fr2_desk_groundtruth.txt"), "--est", str(DATA / "fr2_desk_ORB.txt"),
          str(other), "--format", "tum", "--align", "se3", "--max-diff", "0.01", "--json", str(out)])
    figs = json.loads(out.read_text())
    assert list(figs) == [str(DATA / "fr2_desk_ORB.txt"), str(other)]
    for f in figs.values():
        assert "kitti" not in f
        assert f["ate"]["rmse"] == pytest.approx(0.008118977562045396, rel=1e-9) and f["ate"]["pairs"] == 2174
    assert len(capsys.readouterr().out.strip().splitlines()) == 1 + 2 + 2


def test_traj_bad_inputs(tmp_path, capsys):
    gt = _traj(40)
    ref = tmp_path / "gt.txt"
    write_kitti(ref, Trajectory(gt))
    out = tmp_path / "out" / "f.json"
    plot = tmp_path / "out" / "p.png"
    base = ["--format", "kitti", "--json", str(out), "--plot", str(plot)]
    # mismatched pose counts (KITTI)
    short = tmp_path / "short.txt"
    write_kitti(short, Trajectory(gt[:39]))
    err = _bad(capsys, ["traj", "--ref", str(ref), "--est", str(short), *base], short, out, plot)
    assert "equal pose counts" in err
    # malformed line: names file and line
    bad = tmp_path / "bad.txt"
    lines = ref.read_text().splitlines()
    lines[6] = lines[6] + " 7"
    bad.write_text("\n".join(lines) + "\n")
    err = _bad(capsys, ["traj", "--ref", str(ref), "--est", str(bad), *base], bad, out, plot)
    assert f"{bad}:7:" in err
    # missing and empty estimates; a good estimate first must not leave output behind either
    good = tmp_path / "good.txt"
    write_kitti(good, Trajectory(gt))
    _bad(capsys, ["traj", "--ref", str(ref), "--est", str(good), str(tmp_path / "nope.txt"), *base],
         tmp_path / "nope.txt", out, plot)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    _bad(capsys, ["traj", "--ref", str(ref), "--est", str(good), str(empty), *base], empty, out, plot)
    # TUM: no timestamp pairs within --max-diff
    t = 100.0 + 0.1 * np.arange(40)
    tref, test_ = tmp_path / "gt.tum", tmp_path / "late.tum"
    write_tum(tref, Trajectory(gt, t))
    write_tum(test_, Trajectory(gt, t + 0.05))
    err = _bad(capsys, ["traj", "--ref", str(tref), "--est", str(test_), "--format", "tum", "--max-diff", "0.01",
                        "--json", str(out)], test_, out)
    assert "max-diff" in err
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_traj_console_script_exit_status(tmp_path):
    ref = tmp_path / "gt.txt"
    write_kitti(ref, Trajectory(_traj(10)))
    missing = tmp_path / "missing.txt"
    proc = subprocess.run([sys.executable, "-c", "import sys; from lvo.cli.eval import main; sys.exit(main())",
                           "traj", "--ref", str(ref), "--est", str(missing), "--format", "kitti"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert str(missing) in proc.stderr and "Traceback" not in proc.stderr


def _depth_dirs(tmp_path, n=2):
    rng = np.random.default_rng(1)
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    pred_dir.mkdir()
    for i in range(n):
        gt = np.round(rng.uniform(3, 50, (30, 90)) * 256) / 256
        atomic_write_png(gt_dir / f"{i:04d}.png", encode_depth_png(gt))
        np.save(pred_dir / f"{i:04d}.npy", (0.1 * gt).astype(np.float32))
    return gt_dir, pred_dir


def test_depth_cli(tmp_path, capsys):
    gt_dir, pred_dir = _depth_dirs(tmp_path)
    out = tmp_path / "d.json"
    assert main(["depth", "--pred", str(pred_dir), "--gt", str(gt_dir), "--json", str(out), "--no-progress"]) == 0
    res = json.loads(out.read_text())
    assert res["count"] == 2 and res["abs_rel"] == pytest.approx(0, abs=1e-6) and res["a1"] == 1.0
    assert res["max_depth"] == 80.0 and res["median_scaling"] is True
    assert "abs_rel" in capsys.readouterr().out
    # no median scaling: a prediction at a tenth of the depth -> abs_rel 0.9 before clamping
    main(["depth", "--pred", str(pred_dir), "--gt", str(gt_dir), "--no-median-scaling", "--json", str(out),
          "--no-progress"])
    assert json.loads(out.read_text())["abs_rel"] == pytest.approx(0.9, rel=1e-5)
    # bad: a directory with no depth files, and an unreadable prediction
    empty = tmp_path / "empty"
    empty.mkdir()
    out2 = tmp_path / "d2.json"
    _bad(capsys, ["depth", "--pred", str(empty), "--gt", str(gt_dir), "--json", str(out2)], empty, out2)
    broken = pred_dir / "0001.npy"
    broken.write_bytes(b"garbage")
    _bad(capsys, ["depth", "--pred", str(pred_dir), "--gt", str(gt_dir), "--json", str(out2), "--no-progress"],
         broken, out2)
