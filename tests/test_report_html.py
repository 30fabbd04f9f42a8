"""The run report: report.html (self-contained, verdict first, plots, depth strip, features, run
statistics), report.md in the same order, the plots at 5,000 and at 50 frames, and the page as
headless Chromium renders it (skipped without Chromium unless LVO_REQUIRE_BROWSER=1)."""
from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from lvo.cli.run import main
from lvo.data.trajectory import Trajectory
from lvo.eval import evaluate
from lvo.eval import plots as P
from lvo.eval import report as rep
from lvo.eval import visuals as V
from lvo.geometry import se3
from lvo.outputs import open_report, write_outputs, write_runs_report
from lvo.pipeline.types import RunResult

PNG = b"\x89PNG\r\n\x1a\n"
FRAMES = 25
COMPARE_FRAMES = 20   # the --compare file covers frames 0..19 of the 25


# --------------------------------------------------------------------------- a short run's report
class _Dom(HTMLParser):
    """Every element's tag and attributes, in document order, and the text inside each id'd element."""

    def __init__(self):
        super().__init__()
        self.elements: list[tuple[str, dict]] = []
        self.stack: list[str | None] = []
        self.text: dict[str, list[str]] = {}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.elements.append((tag, a))
        if tag not in ("img", "meta", "br", "link", "input", "hr"):
            self.stack.append(a.get("id"))

    def handle_endtag(self, tag):
        if tag not in ("img", "meta", "br", "link", "input", "hr") and self.stack:
            self.stack.pop()

    def handle_data(self, data):
        for ident in self.stack:
            if ident:
                self.text.setdefault(ident, []).append(data)

    def by_id(self, ident: str) -> tuple[str, dict] | None:
        return next(((t, a) for t, a in self.elements if a.get("id") == ident), None)

    def position(self, ident: str) -> int:
        return next(i for i, (_, a) in enumerate(self.elements) if a.get("id") == ident)

    def imgs_after(self, ident: str) -> dict:
        """The first <img> inside (after the start of) the element ``ident``."""
        i = self.position(ident)
        return next(a for t, a in self.elements[i:] if t == "img")


def _dom(text: str) -> _Dom:
    d = _Dom()
    d.feed(text)
    return d


def _external_references(text: str) -> list[str]:
    """Everything in a page that would make a browser fetch from outside it."""
    bad = re.findall(r"(?i)\b(?:https?|ftp|wss?):", text)
    bad += re.findall(r"""(?i)\b(?:src|href|srcset|action|poster|data)\s*=\s*["']?\s*//""", text)
    bad += re.findall(r"(?i)url\(\s*['\"]?\s*(?!data:)[^)'\"]+", text)
    bad += re.findall(r"(?i)@import", text)
    for tag, attrs in _dom(text).elements:
        for key in ("src", "srcset", "poster", "data"):
            if key in attrs and not str(attrs[key]).startswith("data:image/png;base64,"):
                bad.append(f"<{tag} {key}={attrs[key][:40]}>")
        if tag in ("script", "link", "iframe", "object", "embed", "base"):
            bad.append(f"<{tag}>")
    return bad


@pytest.fixture(scope="module")
def short_run(synth_root, tmp_path_factory):
    """A 25-frame run of synthetic 09 with the shipped demo model and a --compare file that lacks
    the last five frames."""
    tmp = tmp_path_factory.mktemp("report")
    gt_lines = (synth_root / "poses" / "09.txt").read_text().splitlines()
    cmp = tmp / "other_vo.txt"
    poses = np.array([[float(x) for x in line.split()] for line in gt_lines[:COMPARE_FRAMES]]).reshape(-1, 3, 4)
    poses[:, :, 3] += np.random.default_rng(5).normal(0, 0.05, (COMPARE_FRAMES, 3))   # another VO: off by 5 cm
    cmp.write_text("".join(f"{i} " + " ".join(f"{v:.9f}" for v in poses[i].ravel()) + "\n"
                           for i in range(COMPARE_FRAMES)))
    out = tmp / "out"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["--root", str(synth_root), "--sequence", "09", "--max-frames", str(FRAMES), "--compare", str(cmp),
                   "--out", str(out), "--no-progress"])
    assert rc == 0
    return out, buf.getvalue()


@pytest.mark.slow
def test_cli_last_line_names_the_report(short_run):
    out, printed = short_run
    assert printed.rstrip("\n").splitlines()[-1] == f"report: {out / 'report.html'}"
    assert (out / "report.html").is_file()


@pytest.mark.slow
def test_html_is_self_contained_and_embeds_the_pngs_beside_it(short_run):
    out, _ = short_run
    text = (out / "report.html").read_text()
    assert _external_references(text) == []
    assert 'http-equiv="Content-Security-Policy"' in text and "default-src 'none'" in text
    dom = _dom(text)
    for ident, name in (("top-view-09", "09_top_view.png"), ("error-over-distance-09", "09_error_over_distance.png"),
                        ("depth-09", "09_depth.png"), ("features-09", "09_features.png")):
        assert dom.by_id(ident) is not None, ident
        src = dom.imgs_after(ident)["src"]
        data = base64.b64decode(src.split(",", 1)[1])
        assert data == (out / name).read_bytes(), name       # the embedded image is the PNG beside the report
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 200


def _verdict_cells(text: str, seq: str) -> tuple[list[str], dict[str, list[tuple[str, bool]]]]:
    """The verdict table of ``seq`` as the page writes it: (column labels, {estimate: [(cell, marked)]})."""
    table = re.search(rf'<table class="verdict" id="verdict-{seq}">(.*?)</table>', text, re.S).group(1)
    heads = re.findall(r"<th>(.*?)</th>", table)
    rows = {}
    for name, body in re.findall(r'<tr data-estimate="([^"]+)">(.*?)</tr>', table, re.S):
        rows[name] = [(cell, 'class="best"' in attrs) for attrs, cell in re.findall(r"<td([^>]*)>(.*?)</td>", body)]
    return heads, rows


@pytest.mark.slow
def test_html_order_and_verdict_against_report_json(short_run):
    out, _ = short_run
    text = (out / "report.html").read_text()
    dom = _dom(text)
    order = [dom.position(i) for i in ("verdict-09", "top-view-09", "error-over-distance-09", "depth-09",
                                       "features-09", "run-stats-09")]
    assert order == sorted(order)
    assert dom.by_id("run-stats-09")[0] == "details"
    doc = json.loads((out / "report.json").read_text())
    figs, run = doc["estimates"]["09"], doc["run"]["09"]
    heads, rows = _verdict_cells(text, "09")
    assert list(rows) == ["09_optimized", "09_raw", "09_other_vo"]
    assert heads[:5] == ["estimate", "ATE rmse [m]", "snippet ATE [m]", "t_err [%]", "r_err [deg/100 m]"]
    col = {h: i - 1 for i, h in enumerate(heads)}
    for name, cells in rows.items():
        assert cells[0][0] == {"09_optimized": "optimized", "09_raw": "raw network", "09_other_vo": "other_vo"}[name]
        assert cells[1 + col["ATE rmse [m]"]][0] == rep._num(figs[name]["ate"]["rmse"], 4)
        assert cells[1 + col["snippet ATE [m]"]][0] == rep._num(figs[name]["snippet_ate"]["mean"], 4)
    # the smallest ATE in report.json (evo's figure) is the one marked, and only it
    ate = {name: figs[name]["ate"]["rmse"] for name in rows}
    marked = [name for name, cells in rows.items() if cells[1 + col["ATE rmse [m]"]][1]]
    assert marked == [min(ate, key=ate.get)]
    # frames: the run's own statistics on its trajectory; the compare file lacks FRAMES - COMPARE_FRAMES frames
    assert rows["09_optimized"][1 + col["frames lost"]][0] == str(run["frames_lost"])
    assert rows["09_optimized"][1 + col["frames unestimated"]][0] == str(run["frames_interpolated"])
    assert rows["09_other_vo"][1 + col["frames unestimated"]][0] == str(FRAMES - COMPARE_FRAMES)
    assert rows["09_raw"][1 + col["frames/s"]][0] == "–"


@pytest.mark.slow
def test_run_statistics_each_have_a_meaning(short_run):
    out, _ = short_run
    run = json.loads((out / "report.json").read_text())["run"]["09"]
    missing = [key for key, _, _, meaning in rep.stat_rows(run) if not meaning]
    assert missing == []
    dom = _dom((out / "report.html").read_text())
    keys = [a["data-key"] for t, a in dom.elements if t == "tr" and "data-key" in a]
    assert set(run) <= set(keys)


@pytest.mark.slow
def test_markdown_in_the_same_order_with_relative_image_links(short_run):
    out, _ = short_run
    md = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert links == ["09_top_view.png", "09_error_over_distance.png", "09_depth.png", "09_features.png"]
    for link in links:
        assert (out / link).read_bytes()[:8] == PNG
    verdict_at = md.index("| estimate | ATE rmse [m]")
    assert verdict_at < md.index("](09_top_view.png)") < md.index("](09_depth.png)") < md.index("### Run statistics")
    assert md.index("### Run statistics") > md.index("### Trajectory figures")
    assert "| figure | 09_raw | 09_optimized | 09_other_vo |" in md


# --------------------------------------------------------------------------- the images' content
def test_pick_frames_hand_computed():
    assert V.pick_frames(25, 4) == [0, 8, 16, 24]
    assert V.pick_frames(25, 3, last=23) == [0, 12, 23]
    assert V.pick_frames(3, 5) == [0, 1, 2]
    assert V.pick_frames(25, 2, keyframes=[30, 9, 3, 5]) == [3, 9]    # out of range dropped, sorted
    assert V.pick_frames(25, 4, keyframes=[2, 4]) == [2, 4]
    assert V.pick_frames(25, 4, keyframes=[]) == [0, 8, 16, 24]


def test_feature_matches_obey_the_true_epipolar_geometry(synth_root):
    """The green (inlier) motion vectors against the renderer's exact poses: x_a^T [t]x R x_b = 0
    with T_a->b = T_w_a^-1 T_w_b (Sampson distance, pixels)."""
    from lvo.data.kitti import KittiOdometrySequence

    seq = KittiOdometrySequence(synth_root, "09")
    gt = seq.ground_truth.poses
    views = V.feature_views([(seq[i], seq[i + 1]) for i in (3, 40)])
    for v in views:
        assert len(v.uv) > 100 and v.inliers.sum() > 50
        K = seq[v.index].intrinsics.K
        T = se3.invert(gt[v.index]) @ gt[v.next_index]
        t = T[:3, 3]
        E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T[:3, :3]
        F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
        xa = np.c_[v.uv_from, np.ones(len(v.uv_from))][v.inliers]
        xb = np.c_[v.uv_to, np.ones(len(v.uv_to))][v.inliers]
        Fxb, Ftxa = xb @ F.T, xa @ F
        num = np.einsum("ij,ij->i", xa, Fxb)
        sampson = np.abs(num) / np.sqrt(Fxb[:, 0] ** 2 + Fxb[:, 1] ** 2 + Ftxa[:, 0] ** 2 + Ftxa[:, 1] ** 2)
        assert np.median(sampson) < 0.5 and np.mean(sampson < 2.0) > 0.9


def test_depth_strip_shows_the_networks_depth_on_one_log_scale(synth_root):
    from lvo.data.kitti import KittiOdometrySequence
    from lvo.pipeline import load_predictor

    seq = KittiOdometrySequence(synth_root, "09")
    pred = load_predictor()
    vis = V.collect_visuals(seq, {"frames": 30, "keyframes_list": [4, 11, 20]}, pred, depth_frames=2)
    assert vis.keyframes_known and [d.index for d in vis.depth] == [4, 20]
    for d in vis.depth:  # each frame alone through the network: the same depth
        alone = pred.predict_depth(seq[d.index].image[None].astype(np.float32))[0]
        np.testing.assert_allclose(d.depth, alone, rtol=1e-4, atol=1e-5)
    fig = V.depth_strip_figure(vis.depth)
    shown = [im for ax in fig.axes if "predicted depth" in ax.get_title() for im in ax.images]
    assert len(shown) == 2
    valid = np.concatenate([d.depth[d.depth > 0].ravel() for d in vis.depth])
    lo, hi = np.percentile(valid, [2, 98])
    for im, d in zip(shown, vis.depth):
        np.testing.assert_array_equal(np.asarray(im.get_array()), d.depth)
        assert type(im.norm).__name__ == "LogNorm" and np.isclose(im.norm.vmin, lo) and np.isclose(im.norm.vmax, hi)


# --------------------------------------------------------------------------- plots at 5,000 and 50 frames
def _curve(n: int, step: float, seed: int) -> np.ndarray:
    k = np.arange(n - 1)
    rel = se3.vec_to_mat(np.c_[np.zeros(n - 1), np.zeros(n - 1), np.full(n - 1, step),
                               np.zeros(n - 1), 0.02 * np.sin(2 * np.pi * k / max(n, 2)), np.zeros(n - 1)])
    return se3.chain(rel)


def _noisy(poses: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    out = poses.copy()
    out[:, :3, 3] += np.random.default_rng(seed).normal(0, sigma, (len(poses), 3))
    return out


def _is_marker_line(line) -> bool:
    return line.get_marker() not in (None, "None", "", " ")


def test_plots_at_5000_frames_are_decimated_without_markers():
    gt = Trajectory(_curve(5000, 0.5, 0), name="gt")
    est = Trajectory(_noisy(gt.poses, 0.4, 1), name="est")
    est.poses[2718, :3, 3] += 25.0          # one spike the error curve must keep
    fig = P.top_view_figure(gt, {"est": est})
    ax = fig.axes[0]
    budget = P.line_budget(fig)
    paths = [ln for ln in ax.lines if not _is_marker_line(ln)]
    marks = [ln for ln in ax.lines if _is_marker_line(ln)]
    assert len(paths) == 2 and len(marks) == 4          # two trajectories, a start and an end each
    assert all(len(ln.get_xdata()) == 1 for ln in marks)
    for ln in paths:
        assert 100 < len(ln.get_xdata()) <= budget < 5000
    ref_line = paths[0]
    assert ref_line.get_xdata()[0] == gt.poses[0, 0, 3] and ref_line.get_ydata()[-1] == gt.poses[-1, 2, 3]
    np.testing.assert_allclose([marks[1].get_xdata()[0], marks[1].get_ydata()[0]], gt.poses[-1, [0, 2], 3])
    assert ax.get_aspect() == 1.0
    fig = P.error_over_distance_figure(gt, {"est": est})
    (line,) = fig.axes[0].lines
    assert not _is_marker_line(line) and len(line.get_ydata()) <= P.line_budget(fig)
    ate_max = evaluate(gt, {"est": est})["est"]["ate"]["max"]       # evo's APE: the worst pose
    assert np.isclose(np.max(line.get_ydata()), ate_max, rtol=1e-9)


def test_plots_at_50_frames_keep_every_pose_equal_axes_start_and_end():
    gt = Trajectory(_curve(50, 0.8, 0), name="gt")
    est = Trajectory(_noisy(gt.poses, 0.05, 3), name="est")
    fig = P.top_view_figure(gt, {"est": est})
    ax = fig.axes[0]
    paths = [ln for ln in ax.lines if not _is_marker_line(ln)]
    marks = [ln for ln in ax.lines if _is_marker_line(ln)]
    np.testing.assert_array_equal(paths[0].get_xdata(), gt.poses[:, 0, 3])
    np.testing.assert_array_equal(paths[0].get_ydata(), gt.poses[:, 2, 3])
    assert len(paths[1].get_xdata()) == 50
    # start (open circle) and end (filled square) of each trajectory, at its first and last drawn point
    for k, path in enumerate(paths):
        start, end = marks[2 * k], marks[2 * k + 1]
        assert start.get_marker() == "o" and end.get_marker() == "s"
        assert (start.get_xdata()[0], start.get_ydata()[0]) == (path.get_xdata()[0], path.get_ydata()[0])
        assert (end.get_xdata()[0], end.get_ydata()[0]) == (path.get_xdata()[-1], path.get_ydata()[-1])
    assert ax.get_aspect() == 1.0
    assert {"start", "end"} <= {t.get_text() for t in ax.get_legend().get_texts()}
    (line,) = P.error_over_distance_figure(gt, {"est": est}).axes[0].lines
    assert len(line.get_ydata()) == 50


def test_envelope_keeps_every_peak():
    y = np.random.default_rng(0).random(20000)
    y[[123, 9876, 19999]] = [5.0, -3.0, 4.0]
    idx = P.envelope_indices(y, 800)
    assert len(idx) <= 802 and np.all(np.diff(idx) > 0) and idx[0] == 0 and idx[-1] == 19999
    assert {123, 9876, 19999} <= set(idx.tolist())


# --------------------------------------------------------------------------- verdict, several sequences, runs
def test_verdict_marks_the_better_value():
    figs = {"s_optimized": {"ate": {"rmse": 0.5}, "snippet_ate": {"mean": 0.02}},
            "s_raw": {"ate": {"rmse": 0.9}, "snippet_ate": {"mean": 0.01}},
            "s_orb": {"ate": {"rmse": 0.5}, "snippet_ate": {"mean": 0.03}}}
    v = rep.verdict(figs, {"fps": 12.0, "frames_lost": 3, "frames_interpolated": 0}, "s",
                    {"s_orb": {"frames_unestimated": 4}})
    by = {r.method: r for r in v.rows}
    assert [r.method for r in v.rows] == ["optimized", "raw", "orb"]
    assert "ate" in by["optimized"].best and "ate" in by["orb"].best and "ate" not in by["raw"].best
    assert by["raw"].best == {"snippet_ate"}
    assert "fps" not in by["optimized"].best            # one value: nothing to compare
    assert "unestimated" in by["optimized"].best and by["orb"].values["unestimated"] == 4
    assert "44% lower than the raw network's 0.900 m" in v.sentence and "equal to orb's 0.500 m" in v.sentence


def _run_results(seed: int) -> list[RunResult]:
    out = []
    for seq, n in (("09", 120), ("10", 90)):
        gt = Trajectory(_curve(n, 0.9, 0), 0.1 * np.arange(n), name=f"{seq}_gt")
        raw = Trajectory(_noisy(gt.poses, 0.3, 100 + seed), gt.timestamps.copy(), name=f"{seq}_raw")
        opt = Trajectory(_noisy(gt.poses, 0.1, seed), gt.timestamps.copy(), name=f"{seq}_optimized")
        out.append(RunResult(seq, raw, opt, gt, {"mode": "full", "frames": n, "fps": 20.0 + seed,
                                                  "frames_lost": seed, "seconds": 1.0}))
    return out


def test_several_sequences_open_with_the_table_across_them(tmp_path):
    out = tmp_path / "out"
    write_outputs(out, _run_results(1), {})
    text = (out / "report.html").read_text()
    assert _external_references(text) == []
    dom = _dom(text)
    assert dom.position("across") < dom.position("seq-09") < dom.position("seq-10")
    figs = json.loads((out / "report.json").read_text())["estimates"]
    across = "".join(dom.text["across"])
    for seq in ("09", "10"):
        for m in ("raw", "optimized"):
            assert f"{figs[seq][f'{seq}_{m}']['ate']['rmse']:.4f}" in across
    md = (out / "report.md").read_text()
    assert md.index("## Across sequences") < md.index("## Sequence 09") < md.index("## Sequence 10")
    assert "no depth maps or feature frames" in md       # no sequence handed over: said, not hidden


def test_runs_report_tables_the_spread(tmp_path):
    from lvo.eval.table import write_run_table

    dirs = []
    for seed in (1, 2, 3):
        dirs.append(tmp_path / f"run-{seed}")
        write_outputs(dirs[-1], _run_results(seed), {})
    write_run_table(tmp_path, dirs)
    page = write_runs_report(tmp_path, dirs)
    text = page.read_text()
    assert _external_references(text) == []
    dom = _dom(text)
    across = "".join(dom.text["across"])
    ates = [json.loads((d / "report.json").read_text())["estimates"]["09"]["09_optimized"]["ate"]["rmse"]
            for d in dirs]
    assert f"{np.mean(ates):.4f} ± {np.std(ates):.4f} ({np.max(ates):.4f})" in across
    hrefs = [a["href"] for t, a in dom.elements if t == "a"]
    assert {"run-1/report.html", "run-2/report.html", "run-3/report.html"} <= set(hrefs)
    assert all((tmp_path / h).is_file() for h in hrefs)
    assert dom.by_id("runs-top-view-09") is not None
    assert (tmp_path / "report.md").read_text().index("## Across sequences") == \
        (tmp_path / "report.md").read_text().index("##")


# --------------------------------------------------------------------------- --open
def test_open_report_never_fails_without_a_browser(monkeypatch, tmp_path):
    import webbrowser

    page = tmp_path / "report.html"
    page.write_text("<html></html>")
    seen = []
    monkeypatch.setattr(webbrowser, "open", lambda uri: seen.append(uri) or True)
    assert open_report(page) is True and seen == [page.resolve().as_uri()]
    monkeypatch.setattr(webbrowser, "open", lambda uri: False)
    assert open_report(page) is False

    def refuse(uri):
        raise webbrowser.Error("could not locate runnable browser")

    monkeypatch.setattr(webbrowser, "open", refuse)
    assert open_report(page) is False


def test_cli_open_flag_opens_the_report(synth_root, tmp_path, monkeypatch, capsys):
    import webbrowser

    seen = []
    monkeypatch.setattr(webbrowser, "open", lambda uri: seen.append(uri) or True)
    out = tmp_path / "out"
    assert main(["--root", str(synth_root), "--sequence", "10", "--geometry-only", "--max-frames", "12",
                 "--out", str(out), "--no-progress", "--open"]) == 0
    assert seen == [(out / "report.html").resolve().as_uri()]
    assert capsys.readouterr().out.rstrip().splitlines()[-1] == f"report: {out / 'report.html'}"
    md = (out / "report.md").read_text()
    assert "no depth network in this run" in md and "](10_features.png)" in md and "](10_depth.png)" not in md


# --------------------------------------------------------------------------- headless Chromium
def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("LVO_REQUIRE_BROWSER") == "1":
        pytest.fail("LVO_REQUIRE_BROWSER=1 but no chromium on PATH (Debian: apt-get install -y chromium)")
    pytest.skip("no headless browser: install Debian's chromium package to render the report")


def _browse(browser: str, page: Path, tmp: Path, *args: str) -> tuple[str, list[str]]:
    """Run headless Chromium on ``page``: (stdout, the URLs the page itself requested, from the net log)."""
    netlog = tmp / f"netlog-{len(list(tmp.glob('netlog-*')))}.json"
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
           f"--user-data-dir={tmp / 'profile'}", f"--log-net-log={netlog}", *args, page.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    events = json.loads(netlog.read_text())
    names = {v: k for k, v in events["constants"]["logEventTypes"].items()}
    fetched = []
    for e in events["events"]:   # the page's own requests: those made for the file:// top-level site
        p = e.get("params") or {}
        if names.get(e["type"]) == "URL_REQUEST_START_JOB" and "site=file://" in str(p.get("site_for_cookies")):
            fetched.append(str(p.get("url")))
    return proc.stdout, [u for u in fetched if not u.startswith(("file:", "data:"))]


@pytest.fixture
def browser() -> str:
    return _chromium()


@pytest.mark.slow
def test_report_in_headless_chromium(browser, short_run, tmp_path):
    out, _ = short_run
    page = out / "report.html"
    # the net log sees a page's fetches: a page with outside resources shows them, ours none
    control = tmp_path / "control.html"
    control.write_text('<!DOCTYPE html><html><body><img src="http://example.invalid/x.png"></body></html>')
    _, fetched = _browse(browser, control, tmp_path, "--dump-dom")
    assert fetched == ["http://example.invalid/x.png"]
    dom_text, fetched = _browse(browser, page, tmp_path, "--dump-dom")
    assert fetched == []
    dom = _dom(dom_text)
    assert dom.by_id("verdict-09")[0] == "table"
    assert [a["data-estimate"] for t, a in dom.elements if t == "tr" and "data-estimate" in a] == \
        ["09_optimized", "09_raw", "09_other_vo"]
    for ident in ("top-view-09", "error-over-distance-09", "depth-09"):
        assert dom.by_id(ident)[0] == "figure"
        assert dom.imgs_after(ident)["src"].startswith("data:image/png;base64,")
    # the screenshot: the plots and the depth strip are drawn on it, where the page puts them
    shot = tmp_path / "report.png"
    _, fetched = _browse(browser, page, tmp_path, "--window-size=1400,4200", f"--screenshot={shot}")
    assert fetched == []
    screen = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert screen is not None and screen.shape[:2] == (4200, 1400)
    for name in ("09_top_view.png", "09_error_over_distance.png", "09_depth.png"):
        score = _found(screen, cv2.imread(str(out / name), cv2.IMREAD_COLOR))
        assert score > 0.95, (name, score)
    mirrored = cv2.flip(cv2.imread(str(out / "09_top_view.png"), cv2.IMREAD_COLOR), 1)  # not on the page
    assert _found(screen, mirrored) < 0.8


def _found(screen: np.ndarray, img: np.ndarray) -> float:
    """How well ``img`` appears somewhere in ``screen`` at its own size (the page shows images at
    their natural size where they fit): the best normalized cross-correlation, 1 for the very pixels."""
    return float(cv2.matchTemplate(screen, img, cv2.TM_CCOEFF_NORMED).max())
