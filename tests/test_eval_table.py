"""Tables over several run folders (lvo.eval.table, ``lvo-eval table``): run folders written by
lvo's own output writer, the spread recomputed here from each folder's report.json."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from lvo.cli.eval import main
from lvo.data.trajectory import Trajectory, write_kitti
from lvo.errors import InputError
from lvo.eval import write_run_table
from lvo.geometry import se3
from lvo.outputs import write_outputs
from lvo.pipeline.types import RunResult

PNG = b"\x89PNG\r\n\x1a\n"
FRAMES = {"09": 260, "10": 160}


def _ground_truth(seq: str) -> Trajectory:
    n = FRAMES[seq]
    k = np.arange(n - 1)
    rel = se3.vec_to_mat(np.c_[np.zeros(n - 1), np.zeros(n - 1), np.ones(n - 1),
                               np.zeros(n - 1), 0.01 * np.sin(0.05 * k), np.zeros(n - 1)])
    return Trajectory(se3.chain(rel), 0.1 * np.arange(n), name=f"{seq}_gt")


def _noisy(gt: Trajectory, seed: int, sigma: float, name: str) -> Trajectory:
    rng = np.random.default_rng(seed)
    n = len(gt)
    rel = se3.relative(gt.poses[:-1], gt.poses[1:]) @ se3.vec_to_mat(
        np.c_[rng.normal(0, sigma, (n - 1, 3)), rng.normal(0, sigma / 20, (n - 1, 3))])
    return Trajectory(se3.chain(rel), gt.timestamps.copy(), name=name)


def _run_folder(root: Path, name: str, seed: int, mode: str, compare: dict | None = None) -> Path:
    results = []
    for seq in FRAMES:
        gt = _ground_truth(seq)
        stats = {"mode": mode, "frames": len(gt), "frames_lost": seed % 4, "fps": 20.0 + seed, "seconds": 1.0}
        results.append(RunResult(sequence=seq, raw=_noisy(gt, 100 + seed, 0.05, f"{seq}_raw"),
                                 optimized=_noisy(gt, seed, 0.02, f"{seq}_optimized"), ground_truth=gt, stats=stats))
    out = root / name
    write_outputs(out, results, compare or {})
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    cmp = root / "other_method.txt"
    write_kitti(cmp, _noisy(_ground_truth("09"), 7, 0.03, "other"))
    full = [_run_folder(root, f"full_seed{s}", s, "full", {"09": [cmp]} if s == 1 else None) for s in (1, 2, 3)]
    geo = _run_folder(root, "geo_seed1", 5, "geometry_only")
    return root, full, geo


def _report(run: Path) -> dict:
    return json.loads((run / "report.json").read_text())


def _csv_rows(path: Path) -> dict[tuple[str, str, str], dict]:
    with open(path, newline="") as fh:
        return {(r["sequence"], r["preset"], r["method"]): r for r in csv.DictReader(fh)}


def test_table_spread_over_runs(runs, tmp_path):
    root, full, geo = runs
    out = tmp_path / "table"
    paths = write_run_table(out, [*full, ("geometry", geo)], references={"09": _ground_truth("09")})
    assert set(paths) == {"table.md", "table.csv", "09_runs_top_view.png", "10_runs_top_view.png"}
    for name in ("09_runs_top_view.png", "10_runs_top_view.png"):
        assert paths[name].read_bytes()[:8] == PNG
    rows = _csv_rows(paths["table.csv"])
    assert set(rows) == {(s, p, m) for s in FRAMES for p, m in (("full", "raw"), ("full", "optimized"),
                                                               ("geometry", "raw"), ("geometry", "optimized"))} \
        | {("09", "full", "other_method")}
    reports = [_report(r) for r in full]
    for seq in FRAMES:
        for method in ("raw", "optimized"):
            row = rows[(seq, "full", method)]
            assert row["runs"] == "3"
            for col, group, key in (("ate_rmse", "ate", "rmse"), ("t_err_percent", "kitti", "t_err_percent"),
                                    ("r_err_deg_per_100m", "kitti", "r_err_deg_per_100m"),
                                    ("snippet_ate", "snippet_ate", "mean")):
                vals = np.array([rep["estimates"][seq][f"{seq}_{method}"][group][key] for rep in reports])
                assert float(row[f"{col}_mean"]) == pytest.approx(vals.mean(), rel=1e-12), col
                assert float(row[f"{col}_std"]) == pytest.approx(vals.std(), rel=1e-12), col
                assert float(row[f"{col}_max"]) == pytest.approx(vals.max(), rel=1e-12), col
                assert float(row[f"{col}_std"]) > 0, col  # different seeds: the spread shows
            lost = np.array([100.0 * rep["run"][seq]["frames_lost"] / rep["run"][seq]["frames"] for rep in reports])
            fps = np.array([rep["run"][seq]["fps"] for rep in reports])
            assert float(row["frames_lost_percent_mean"]) == pytest.approx(lost.mean(), rel=1e-12)
            assert float(row["frames_lost_percent_max"]) == pytest.approx(lost.max(), rel=1e-12)
            assert float(row["fps_mean"]) == pytest.approx(fps.mean(), rel=1e-12)
            assert float(row["fps_std"]) == pytest.approx(fps.std(), rel=1e-12)
    geo_row = rows[("09", "geometry", "optimized")]
    assert geo_row["runs"] == "1" and float(geo_row["ate_rmse_std"]) == 0.0
    cmp_row = rows[("09", "full", "other_method")]  # a --compare trajectory: in one run, no run statistics
    assert cmp_row["runs"] == "1" and cmp_row["fps_mean"] == "" and cmp_row["frames_lost_percent_mean"] == ""
    assert float(cmp_row["ate_rmse_mean"]) == pytest.approx(
        _report(full[0])["estimates"]["09"]["09_other_method"]["ate"]["rmse"], rel=1e-12)
    md = paths["table.md"].read_text()
    assert "## Sequence 09" in md and "## Sequence 10" in md and "| full | optimized | 3 |" in md
    assert "t_err/r_err: KITTI devkit, evo sim3 alignment" in md and "ATE: evo sim3" in md


def test_table_cli_and_bad_inputs(runs, tmp_path, capsys):
    root, full, geo = runs
    gt = tmp_path / "09_gt.txt"
    write_kitti(gt, _ground_truth("09"))
    out = tmp_path / "t"
    assert main(["table", *map(str, full), f"geo={geo}", "--out", str(out), "--ref", f"09={gt}"]) == 0
    assert "| geo | optimized | 1 |" in capsys.readouterr().out
    assert (out / "table.csv").is_file() and (out / "09_runs_top_view.png").read_bytes()[:8] == PNG

    def bad(argv, culprit, line=None):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and "Traceback" not in err and len(err.splitlines()) == 1
        assert err.startswith(f"error: {culprit}" + (f":{line}:" if line else ""))

    out2 = tmp_path / "t2"
    empty = tmp_path / "not_a_run"
    empty.mkdir()
    bad(["table", str(full[0]), str(empty), "--out", str(out2)], empty / "report.json")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "report.json").write_text('{\n  "run": {},\n  "estimates": {\n')
    bad(["table", str(broken), "--out", str(out2)], broken / "report.json", 4)
    bad(["table", str(full[0]), str(full[0]), "--out", str(out2)], full[0])
    bad(["table", str(tmp_path / "missing"), "--out", str(out2)], tmp_path / "missing")
    assert not out2.exists()
    with pytest.raises(InputError, match="no run folder"):
        write_run_table(out2, [])


def test_runs_that_agree_have_their_value_as_mean_and_no_spread():
    """Three runs with the same figure: its mean is that figure and its spread exactly 0 (numpy's mean
    of three copies of this value is off by one unit in the last place, and its std is 5.6e-17)."""
    from lvo.eval.table import TableRow

    x = 0.384871747143818
    assert np.mean([x, x, x]) != x  # the case this guards
    row = TableRow("09", "full", "raw", values={"ate_rmse": [x, x, x], "snippet": [0.1, 0.2, None]})
    st = row.stats("ate_rmse")
    assert st == {"mean": x, "std": 0.0, "max": x, "n": 3}
    sn = row.stats("snippet")
    assert sn["n"] == 2 and sn["mean"] == pytest.approx(0.15) and sn["std"] == pytest.approx(np.std([0.1, 0.2]))
