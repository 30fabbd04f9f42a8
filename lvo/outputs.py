"""What ``lvo-run`` leaves on disk: trajectories (KITTI and TUM), report.json/.md/.html, evo result
archives (``<name>_ape.zip``, readable by ``evo_res``), plots and the report's images (the depth
strip and the feature frames, :mod:`lvo.eval.visuals`).

Everything is computed first and written afterwards, each file atomically, so a failure never
leaves a half-written file behind.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .data.trajectory import Trajectory, read_kitti, write_kitti, write_tum
from .errors import InputError
from .eval import report as rep
from .eval.ate import ate
from .fileio import atomic_write_bytes, atomic_write_text

logger = logging.getLogger(__name__)


def read_comparison(path: Path, like: Trajectory) -> Trajectory:
    """A trajectory given with ``--compare``: KITTI format, one pose per frame, or with a leading
    frame index (13 numbers a line; frames may be missing and are then left out of its figures)."""
    traj = read_kitti(path)
    if traj.frame_ids is None and len(traj) != len(like):
        raise InputError(
            f"{len(traj)} poses, but the run has {len(like)} frames (KITTI files need one pose "
            "per frame, or a frame index on each line)",
            path,
        )
    if traj.frame_ids is not None and traj.frame_ids[-1] >= len(like):
        raise InputError(f"frame index {traj.frame_ids[-1]}, but the run has {len(like)} frames", path)
    stamps = like.timestamps if like.timestamps is not None else np.arange(len(like), dtype=np.float64)
    traj.timestamps = stamps[traj.frames].copy()
    traj.name = Path(path).stem
    return traj


def evaluate_run(res, estimates: dict[str, Trajectory]) -> tuple[dict, dict]:
    """Figures of a run's estimates against its ground truth: ``({name: figures}, {name: evaluation})``.

    Frame-indexed ground truth (KITTI): ATE, snippet ATE, RPE and the devkit's t_err/r_err, all after a
    Sim(3) alignment (monocular trajectories have no metric scale; SC-SfMLearner and DF-VO report the
    devkit segments that way).  Timestamped ground truth (TUM RGB-D, EuRoC): association within
    ``res.max_diff`` seconds, ATE after Sim(3) and the TUM benchmark's RPE per second.  Both add the
    SE(3) ATE (``ate_se3``), the figure that counts for a metric trajectory."""
    gt = res.ground_truth
    if res.evaluation == "timestamps":
        fmt, kw = "tum", {"max_diff": res.max_diff, "rpe": "tum"}
    else:
        fmt, kw = "kitti", {"kitti_align": "sim3"}
    evs = rep.evaluate_all(gt, estimates, fmt=fmt, align="sim3", **kw)
    figures = {name: ev.figures for name, ev in evs.items()}
    metric = res.stats.get("camera_height_m") is not None or res.stats.get("depth_source") == "sensor"
    for name, est in estimates.items():
        figures[name]["ate_se3"] = ate(gt, est, fmt=fmt, align="se3", max_diff=res.max_diff)
        if metric:  # a metric trajectory: the Sim(3) alignment's scale should be 1
            figures[name]["ate_se3"]["scale_error_percent"] = 100.0 * (1.0 / figures[name]["ate"]["scale"] - 1.0)
    return figures, evs


def _sequence_map(sequences) -> dict:
    """{name: sequence} from a mapping, or a list of sequences (their ``name``)."""
    if sequences is None:
        return {}
    if isinstance(sequences, Mapping):
        return {str(k): v for k, v in sequences.items()}
    return {str(s.name): s for s in sequences}


def _report_images(
    seq: str, res, estimates: dict[str, Trajectory], source, predictor, frontend, notes: list[str]
) -> list[rep.ReportImage]:
    """The plots and, where the sequence is given, the depth strip and the features of one
    sequence, rendered to PNG bytes (nothing written yet)."""
    import dataclasses

    from .eval import plots, visuals

    gt = res.ground_truth
    if gt is not None:  # named for people in the legends
        gt = dataclasses.replace(gt, name="ground truth")
    mode = res.stats.get("mode")
    estimates = {rep.method_label(rep.method_of(name, seq), mode): traj for name, traj in estimates.items()}
    fmt = "tum" if res.evaluation == "timestamps" else "kitti"
    kw = {"fmt": fmt, "max_diff": res.max_diff}
    aligned = "Sim(3)-aligned to the ground truth" if gt is not None else "as estimated (no ground truth)"
    images = [
        rep.ReportImage(
            "top_view",
            f"{seq}_top_view.png",
            f"Top view (x-z) of every trajectory, {aligned}; circle: start, square: end",
            plots.figure_png(plots.top_view_figure(gt, estimates, **kw)),
        )
    ]
    if gt is not None:
        images.append(
            rep.ReportImage(
                "error_over_distance",
                f"{seq}_error_over_distance.png",
                "Translation error of each pose (after the same alignment as the ATE) against the distance travelled",
                plots.figure_png(plots.error_over_distance_figure(gt, estimates, **kw)),
            )
        )
    if source is None:
        notes.append("the sequence was not handed to the report: no depth maps or feature frames")
        return images
    vis = visuals.collect_visuals(source, res.stats, predictor, frontend)
    notes += vis.notes
    which = "keyframes" if vis.keyframes_known else "evenly spaced frames (the run's statistics list no keyframes)"
    if vis.depth:
        images.append(
            rep.ReportImage(
                "depth",
                f"{seq}_depth.png",
                f"Predicted depth at {which}: {', '.join(str(v.index) for v in vis.depth)}; one logarithmic colour "
                "scale for the strip, near bright, far dark",
                plots.figure_png(visuals.depth_strip_figure(vis.depth)),
            )
        )
    if vis.features:
        images.append(
            rep.ReportImage(
                "features",
                f"{seq}_features.png",
                "ORB features as the front end detects them (dots) and their descriptor matches into the next frame "
                "(lines: green consistent with the epipolar geometry, red not)",
                plots.figure_png(visuals.features_figure(vis.features)),
            )
        )
    return images


def write_outputs(
    out: str | Path, results: list, compare: dict[str, list[Path]], sequences=None, predictor=None, frontend=None
) -> str:
    """Write every sequence's trajectories, one combined report and the plots; return the console table.

    The report is ``report.md``, ``report.json`` and ``report.html`` (one self-contained page,
    :mod:`lvo.eval.html`).  Optional, for the depth strip and the feature frames of the report:
    ``sequences`` (the sequences the results came from: a list, or {name: sequence}), ``predictor``
    (the networks the run used; None: no depth strip), ``frontend`` (the run's FrontendConfig)."""
    from .eval import html

    out = Path(out)
    figures: dict[str, dict] = {}
    run_info: dict[str, dict] = {}
    evaluations: dict[str, rep.EstimateEvaluation] = {}
    extra: dict[str, dict] = {}
    plots = []
    for res in results:
        seq = res.sequence
        estimates: dict[str, Trajectory] = {}
        if res.raw is not None:
            estimates[f"{seq}_raw"] = res.raw
        estimates[f"{seq}_optimized"] = res.optimized
        extra[seq] = {name: {} for name in estimates}
        for path in compare.get(seq, []):
            name = f"{seq}_{Path(path).stem}"
            estimates[name] = read_comparison(path, res.optimized)
            extra[seq][name] = {"frames_unestimated": len(res.optimized) - len(estimates[name])}
        figures[seq] = {}
        if res.ground_truth is not None:
            figures[seq], evs = evaluate_run(res, estimates)
            evaluations.update(evs)
        run_info[seq] = {
            **res.stats,
            "alignment": "sim3 (ATE, RPE and KITTI t_err/r_err)"
            if res.evaluation == "frames"
            else "sim3 (ATE; RPE per second, TUM protocol)",
        }
        plots.append((seq, res, estimates))
    sources = _sequence_map(sequences)
    images: dict[str, list[rep.ReportImage]] = {}
    notes: dict[str, list[str]] = {}
    for seq, res, estimates in plots:
        notes[seq] = []
        images[seq] = _report_images(seq, res, estimates, sources.get(seq), predictor, frontend, notes[seq])
    out.mkdir(parents=True, exist_ok=True)
    for res in results:
        if res.raw is not None:
            write_kitti(out / f"{res.sequence}_raw.txt", res.raw)
            write_tum(out / f"{res.sequence}_raw.tum", res.raw)
        write_kitti(out / f"{res.sequence}_optimized.txt", res.optimized)
        write_tum(out / f"{res.sequence}_optimized.tum", res.optimized)
        if res.sources is not None:
            write_frame_sources(out / f"{res.sequence}_frames.csv", res)
    for imgs in images.values():
        for img in imgs:
            assert img.png is not None
            atomic_write_bytes(out / img.path, img.png)
    if evaluations:
        rep.save_ape_results(out, evaluations)
    across = None
    if len(results) > 1:  # the table across sequences (issue 12's), from what was just computed
        from .eval.table import RunFolder, gather_runs

        across = gather_runs([RunFolder(out, None, figures, run_info)])
    options: dict[str, Any] = {"images": images, "notes": notes, "extra": extra, "across": across}
    from .pipeline.run import peak_memory_mb

    peak = peak_memory_mb()  # the process's peak so far: the evaluation and the plots included
    for info in run_info.values():
        info["peak_mb"] = max(float(info.get("peak_mb") or 0.0), peak)
    rep.write_report(out, figures, run_info, **options)
    html.write_report_html(out / "report.html", figures, run_info, **options)
    return rep.console_table(figures, run_info)


def write_frame_sources(path: Path, res) -> None:
    """``frame,timestamp,source``: where each frame's optimized pose came from
    (:attr:`lvo.pipeline.types.RunResult.sources`; ``unestimated`` frames are flagged, not estimated)."""
    stamps = res.optimized.timestamps
    lines = ["frame,timestamp,source"]
    for i, src in enumerate(res.sources):
        lines.append(f"{i},{float(stamps[i]):.6f},{src}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_runs_report(out: str | Path, run_dirs: list[str | Path], title: str = "lvo runs") -> Path:
    """The report over ``lvo-run --runs``: ``out/report.html`` and ``out/report.md`` with the table
    across sequences and runs (mean ± std (max), :func:`lvo.eval.table.gather_runs`) first, then per
    sequence the all-runs top view (``<seq>_runs_top_view.png`` where
    :func:`~lvo.eval.table.write_run_table` made it) and a link to each run's own report."""
    from .eval import html
    from .eval.table import gather_runs, read_run_folder

    out = Path(out)
    folders = [read_run_folder(d) for d in run_dirs]
    rows = gather_runs(folders)
    sequences = list(dict.fromkeys(r.sequence for r in rows))
    images: dict[str, list[rep.ReportImage]] = {}
    links: dict[str, list[tuple[str, str]]] = {}
    for seq in sequences:
        png = out / f"{seq}_runs_top_view.png"
        if png.is_file():
            images[seq] = [
                rep.ReportImage(
                    "runs_top_view",
                    png.name,
                    "Every run's trajectories in one top view (one colour per preset and method)",
                    png.read_bytes(),
                )
            ]
        links[seq] = [
            (f"{Path(f.path).name}: its report", _relative(f.path, out))
            for f in folders
            if seq in f.figures or seq in f.run_info
        ]
    figures: dict[str, dict] = {seq: {} for seq in sequences}
    options: dict[str, Any] = {"images": images, "across": rows}

    def linked(name: str) -> dict:
        return {seq: [(text, f"{d}/{name}") for text, d in ls] for seq, ls in links.items()}

    md = rep.render_report_md(figures, {}, title, links=linked("report.md"), **options)
    page = html.render_report_html(figures, {}, title, links=linked("report.html"), **options)
    atomic_write_text(out / "report.md", md)
    atomic_write_text(out / "report.html", page)
    return out / "report.html"


def _relative(path: Path, start: Path) -> str:
    import os

    return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()


def open_report(path: str | Path) -> bool:
    """Open ``path`` in the default web browser (Python's webbrowser); False, with a logged note,
    where there is none (a headless machine): never an error."""
    import webbrowser

    uri = Path(path).resolve().as_uri()
    try:
        ok = bool(webbrowser.open(uri))
    except webbrowser.Error:
        ok = False
    if not ok:
        logger.warning("no web browser to open %s: open it yourself", path)
    return ok
