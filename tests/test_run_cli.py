"""lvo-run end to end: output files, the report, several sequences, bad input."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from lvo.cli.run import main
from lvo.data.trajectory import read_kitti, read_tum
from lvo.nets import checkpoint as ckpt


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """Untrained slim networks: exercises the network path, not its accuracy."""
    torch.manual_seed(0)
    arch = {"n_frames": 3, "target": "centre", "depth_width": 0.125, "pose_width": 0.125, "direct": False,
            "min_depth": 0.1, "max_depth": 100.0}
    depth, pose = ckpt.build_networks(arch)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    ckpt.save(path, ckpt.model_payload(arch, (64, 208), depth, pose))
    return path


@pytest.mark.slow
def test_run_writes_every_output(synth_root, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["--root", str(synth_root), "--sequence", "09", "10", "--checkpoint", str(tiny_checkpoint),
               "--max-frames", "25", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "09_optimized" in printed and "ATE" in printed
    for seq in ("09", "10"):
        for kind in ("raw", "optimized"):
            k = read_kitti(out / f"{seq}_{kind}.txt")
            t = read_tum(out / f"{seq}_{kind}.tum")
            assert len(k) == 25 and len(t) == 25
            assert np.allclose(k.poses, t.poses, atol=1e-9)
            assert np.allclose(k.poses[0], np.eye(4), atol=1e-9)
        for plot in ("top_view", "error_over_distance"):
            assert (out / f"{seq}_{plot}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads((out / "report.json").read_text())
    text = json.dumps(rep)
    for key in ("09_raw", "09_optimized", "10_optimized", "snippet_ate", "t_err_percent", "rmse",
                "keyframes", "frames_lost", "init_frames", "peak_mb", "fps"):
        assert key in text, key
    md = (out / "report.md").read_text()
    assert "09_raw" in md and "09_optimized" in md
    from evo.tools import file_interface

    res = file_interface.load_res_file(str(out / "09_optimized_ape.zip"))
    assert np.isclose(res.stats["rmse"], rep["estimates"]["09"]["09_optimized"]["ate"]["rmse"])
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_run_with_comparison(synth_root, tmp_path):
    out = tmp_path / "out"
    gt = synth_root / "poses" / "09.txt"
    lines = gt.read_text().splitlines()[:20]
    ref = tmp_path / "orbslam.txt"
    ref.write_text("\n".join(lines) + "\n")
    assert main(["--root", str(synth_root), "--sequence", "09", "--geometry-only", "--max-frames", "20",
                 "--compare", str(ref), "--out", str(out), "--no-progress"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert "orbslam" in json.dumps(rep)


@pytest.mark.parametrize("args, message", [
    (["--sequence", "99"], "sequence '99' not found"),
    (["--sequence", "09", "--checkpoint", "{bad}"], "bad.pt"),
    (["--sequence", "09", "--compare", "{missing}"], "missing.txt"),
    (["--sequence", "09", "--max-frames", "1"], "--max-frames"),
])
def test_run_bad_input(synth_root, tmp_path, args, message):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    args = [a.replace("{bad}", str(bad)).replace("{missing}", str(tmp_path / "missing.txt")) for a in args]
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "lvo.cli.run", "--root", str(synth_root), *args,
                           "--out", str(out), "--no-progress"], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


@pytest.mark.slow
def test_runs_table_has_spread_across_seeds(synth_root, tmp_path):
    """--runs 3: three seeded runs of synthetic 09 and the table over them; the RANSAC seed moves the
    optimized trajectory, the (deterministic) raw network chain stays the same."""
    import csv

    out = tmp_path / "out"
    assert main(["--root", str(synth_root), "--sequence", "09", "--max-frames", "40", "--runs", "3",
                 "--out", str(out), "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["09_runs_top_view.png", "report.html", "report.md", "run-0",
                                                     "run-1", "run-2", "table.csv", "table.md"]
    rows = {r["method"]: r for r in csv.DictReader((out / "table.csv").open())}
    assert rows["optimized"]["runs"] == "3" and float(rows["optimized"]["ate_rmse_std"]) > 0
    assert float(rows["raw"]["ate_rmse_std"]) == 0
    opt = [read_kitti(out / f"run-{s}" / "09_optimized.txt").poses for s in range(3)]
    assert not np.array_equal(opt[0], opt[1])


def test_run_with_offline_adaptation_writes_a_loadable_model(synth_root, tiny_checkpoint, tmp_path):
    """--adapt: a few steps on the sequence first; OUT/adapted.pt runs again with --checkpoint, and the
    report holds the raw chain and the start-up check before and after."""
    out = tmp_path / "out"
    base = ["--root", str(synth_root), "--sequence", "09", "--max-frames", "20", "--no-progress"]
    assert main([*base, "--checkpoint", str(tiny_checkpoint), "--adapt", "--adapt-steps", "3", "--out", str(out)]) in (0, 3)
    run = json.loads((out / "report.json").read_text())["run"]["09"]
    assert run["adapt_mode"] == "offline" and run["adapt_steps"] == 3
    for key in ("adapt_raw_ate_before", "adapt_raw_ate_after", "adapt_in_domain_before", "adapt_in_domain_after"):
        assert key in run
    assert main([*base, "--checkpoint", str(out / "adapted.pt"), "--out", str(tmp_path / "again")]) in (0, 3)
