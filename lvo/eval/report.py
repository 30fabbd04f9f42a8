"""All trajectory figures of several estimates against one reference, and the reports built on them.

``evaluate(ref, {"raw": T1, "optimized": T2, ...})`` gives, per estimate::

    {"ate":  {rmse, mean, median, std, max, min, pairs, scale, align},       # evo APE, translation
     "snippet_ate": {mean, std, count, length},                               # Zhou et al. 5-frame
     "kitti": {t_err_percent, r_err_deg_per_100m, r_err_rad_per_m, segments,  # devkit, KITTI input only
               per_length, align, scale},
     "rpe":  {trans_rmse, rot_rmse_deg, ..., pairs, delta_frames}}            # per frame, evo

Figures that cannot exist (a path shorter than 100 m, fewer than 5 poses) are None.
``write_report`` writes ``report.json`` and ``report.md`` atomically; ``format_table`` is the
console table.  ``save_ape_results`` writes evo result archives that ``evo_res`` reads.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from ..data.trajectory import Trajectory
from ..errors import InputError
from ..fileio import atomic_open, atomic_write_text
from .ate import FORMATS, ape_result, ate_from_result, associate, check_align, rpe_from_pair
from .kitti_metric import kitti_metric_pair
from .plots import plot_error_over_distance, plot_top_view  # noqa: F401  (the report API in one place)
from .snippet import snippet_ate_poses


@dataclass
class EstimateEvaluation:
    """Everything computed for one estimate: the JSON-ready ``figures`` and evo's APE ``result``."""

    name: str
    figures: dict
    result: object  # evo.core.result.Result


def evaluate_one(ref: Trajectory, est: Trajectory, fmt: str = "kitti", align: str = "sim3",
                 max_diff: float = 0.01, kitti_align: str = "none", name: str | None = None) -> EstimateEvaluation:
    """All figures of one estimate (see the module docstring); bad input -> InputError naming it."""
    if fmt not in FORMATS:
        raise InputError(f"unknown trajectory format {fmt!r} (kitti or tum)")
    check_align(align)
    check_align(kitti_align)
    pair = associate(ref, est, fmt, max_diff)
    result = ape_result(pair, align)
    figures = {"ate": {**ate_from_result(result, pair.pairs), "align": align}}
    figures["snippet_ate"] = snippet_ate_poses(ref.poses[pair.ref_ids], est.poses[pair.est_ids])
    if fmt == "kitti":
        figures["kitti"] = kitti_metric_pair(pair, kitti_align)
    aligned = result.trajectories[pair.est.name]
    figures["rpe"] = {**rpe_from_pair(pair, aligned, 1), "align": align}
    return EstimateEvaluation(name or est.name or "estimate", figures, result)


def evaluate_all(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str = "kitti", align: str = "sim3",
                 max_diff: float = 0.01, kitti_align: str = "none") -> dict[str, EstimateEvaluation]:
    """:func:`evaluate_one` for each estimate (dict name -> Trajectory), keeping evo's results."""
    if not estimates:
        raise InputError("no estimate to evaluate")
    return {name: evaluate_one(ref, est, fmt, align, max_diff, kitti_align, name) for name, est in estimates.items()}


def evaluate(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str = "kitti", align: str = "sim3",
             max_diff: float = 0.01, kitti_align: str = "none") -> dict[str, dict]:
    """dict name -> figures ({"ate", "snippet_ate", "kitti" (KITTI format only), "rpe"})."""
    return {name: ev.figures for name, ev in evaluate_all(ref, estimates, fmt, align, max_diff, kitti_align).items()}


# --- evo result archives ------------------------------------------------------------------------

def _safe_stem(name: str) -> str:
    stem = Path(name).stem if Path(name).suffix in (".txt", ".tum", ".kitti", ".csv") else Path(name).name
    return re.sub(r"[^A-Za-z0-9._-]+", "_", stem) or "estimate"


def save_ape_results(out_dir: str | Path, evaluations: dict[str, EstimateEvaluation]) -> dict[str, Path]:
    """Write each estimate's evo APE Result to ``out_dir/<name>_ape.zip`` with evo's
    ``file_interface.save_res_file`` (atomically), readable by ``evo_res`` and ``load_res_file``."""
    from evo.tools import file_interface

    out_dir = Path(out_dir)
    paths: dict[str, Path] = {}
    used: set[str] = set()
    for name, ev in evaluations.items():
        stem = _safe_stem(name)
        k, cand = 1, stem
        while cand in used:
            k += 1
            cand = f"{stem}_{k}"
        used.add(cand)
        path = out_dir / f"{cand}_ape.zip"
        with atomic_open(path, "wb") as fh:
            file_interface.save_res_file(fh, ev.result)
        paths[name] = path
    return paths


# --- formatting -----------------------------------------------------------------------------------

def _num(v, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, int):
        return str(v)
    if v != 0 and (abs(v) < 10 ** -(digits - 1) or abs(v) >= 1e6):
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}f}"


# (row label, figure group, key, digits)
_ROWS = (
    ("ATE rmse [m]", "ate", "rmse", 4),
    ("ATE mean [m]", "ate", "mean", 4),
    ("ATE median [m]", "ate", "median", 4),
    ("ATE std [m]", "ate", "std", 4),
    ("ATE max [m]", "ate", "max", 4),
    ("ATE pairs", "ate", "pairs", 0),
    ("ATE alignment scale", "ate", "scale", 6),
    ("snippet ATE mean [m]", "snippet_ate", "mean", 4),
    ("snippet ATE std [m]", "snippet_ate", "std", 4),
    ("snippets", "snippet_ate", "count", 0),
    ("KITTI t_err [%]", "kitti", "t_err_percent", 4),
    ("KITTI r_err [deg/100 m]", "kitti", "r_err_deg_per_100m", 4),
    ("KITTI segments", "kitti", "segments", 0),
    ("RPE trans rmse [m/frame]", "rpe", "trans_rmse", 4),
    ("RPE rot rmse [deg/frame]", "rpe", "rot_rmse_deg", 4),
)

_RUN_ROWS = (
    ("fps", "frames/s"),
    ("frames", "frames"),
    ("keyframes", "keyframes"),
    ("frames_lost", "frames lost"),
    ("init_frames", "initialization frames"),
    ("peak_mb", "peak memory [MB]"),
    ("seconds", "wall time [s]"),
)


def _cell(figures: dict, group: str, key: str, digits: int) -> str:
    g = figures.get(group)
    if g is None:
        return "–"
    v = g.get(key)
    if digits == 0 and v is not None:
        return str(int(v))
    return _num(v, digits)


def _alignment_note(figures: dict) -> str:
    notes = []
    for f in figures.values():
        a = f.get("ate", {}).get("align")
        k = f.get("kitti", {}).get("align") if f.get("kitti") else None
        s = f"ATE/RPE alignment: {a}" + (f"; KITTI metric alignment: {k}" if k else "")
        if s not in notes:
            notes.append(s)
    return "; ".join(notes)


_GROUPS = ("ate", "snippet_ate", "kitti", "rpe")


def _is_flat(figures: dict) -> bool:
    """True for {name: figures}; False for {sequence: {name: figures}} (several sequences)."""
    return bool(figures) and all(isinstance(v, dict) and any(g in v for g in _GROUPS) for v in figures.values())


def _sections(figures: dict, run_info: dict | None) -> list[tuple[str | None, dict, dict]]:
    """[(sequence or None, {name: figures}, run info)] for a flat or a per-sequence report."""
    run_info = dict(run_info or {})
    if _is_flat(figures) or not figures:
        return [(None, figures, run_info)]
    per_seq_info = bool(run_info) and all(k in figures and isinstance(v, dict) for k, v in run_info.items())
    return [(seq, figs, (run_info.get(seq, {}) if per_seq_info else run_info)) for seq, figs in figures.items()]


def _run_rows(info: dict) -> list[str]:
    lines = ["| | |", "|---|---|"]
    shown = set()
    for key, label in _RUN_ROWS:
        if key in info:
            v = info[key]
            lines.append(f"| {label} | {_num(v, 2) if isinstance(v, float) else v} |")
            shown.add(key)
    for key, v in info.items():
        if key not in shown and (v is None or isinstance(v, (str, int, float, bool))):
            lines.append(f"| {key} | {_num(v, 4) if isinstance(v, float) else v} |")
    return lines


def _figure_rows(figures: dict) -> list[str]:
    names = list(figures)
    if not names:
        return ["(no ground truth: no figures)"]
    lines = []
    note = _alignment_note(figures)
    if note:
        lines += [f"_{note}._", ""]
    lines.append("| figure | " + " | ".join(names) + " |")
    lines.append("|---|" + "---:|" * len(names))
    for label, group, key, digits in _ROWS:
        if any(figures[n].get(group) for n in names):
            lines.append(f"| {label} | " + " | ".join(_cell(figures[n], group, key, digits) for n in names) + " |")
    return lines


def render_report_md(figures: dict, run_info: dict | None = None, title: str = "lvo report") -> str:
    """A markdown report: run information rows, then one column per estimate with every figure.

    ``figures``: name -> figures as :func:`evaluate` returns, or sequence -> such a dict (one
    section per sequence); ``run_info``: any of fps, frames, keyframes, frames_lost, init_frames,
    peak_mb, seconds (shown with labels) and other scalar keys (shown as they are), or sequence ->
    such a dict.
    """
    lines = [f"# {title}", ""]
    for seq, figs, info in _sections(figures, run_info):
        h = "##" if seq is None else "###"
        if seq is not None:
            lines += [f"## Sequence {seq}", ""]
        if info:
            lines += [f"{h} Run", ""] + _run_rows(info) + [""]
        lines += [f"{h} Trajectory figures", ""] + _figure_rows(figs) + [""]
    return "\n".join(lines)


def format_table(figures: dict[str, dict]) -> str:
    """Plain-text console table: one row per estimate ({name: figures}) with the main figures."""
    cols = [("ATE rmse", "ate", "rmse", 4), ("pairs", "ate", "pairs", 0), ("scale", "ate", "scale", 4),
            ("snip mean", "snippet_ate", "mean", 4), ("snip std", "snippet_ate", "std", 4)]
    if any(f.get("kitti") for f in figures.values()):
        cols += [("t_err %", "kitti", "t_err_percent", 3), ("r_err deg/100m", "kitti", "r_err_deg_per_100m", 3)]
    cols += [("RPE t [m]", "rpe", "trans_rmse", 4), ("RPE r [deg]", "rpe", "rot_rmse_deg", 4)]
    header = ["estimate"] + [c[0] for c in cols]
    rows = [[name] + [_cell(f, g, k, d) for _, g, k, d in cols] for name, f in figures.items()]
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

    def fmt_row(r):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))

    return "\n".join([fmt_row(header), "  ".join("-" * w for w in widths)] + [fmt_row(r) for r in rows])


def console_table(figures: dict, run_info: dict | None = None) -> str:
    """The end-of-run console summary: per sequence a line of run figures and :func:`format_table`.
    Accepts the same flat or per-sequence ``figures`` / ``run_info`` as :func:`render_report_md`."""
    out = []
    for seq, figs, info in _sections(figures, run_info):
        bits = [f"{label} {_num(info[key], 2) if isinstance(info[key], float) else info[key]}"
                for key, label in _RUN_ROWS if key in info]
        head = (f"sequence {seq}" if seq is not None else "") + (": " if seq is not None and bits else "")
        if head or bits:
            out.append(head + ", ".join(bits))
        out.append(format_table(figs) if figs else "(no ground truth: no figures)")
        out.append("")
    return "\n".join(out).rstrip("\n")


def to_json(obj) -> str:
    """JSON text with non-finite floats written as null (strict JSON)."""
    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if hasattr(o, "item") and callable(o.item):  # numpy scalars
            return clean(o.item())
        return o
    return json.dumps(clean(obj), indent=2, allow_nan=False) + "\n"


def write_json(path: str | Path, obj) -> Path:
    atomic_write_text(path, to_json(obj))
    return Path(path)


def write_report(out_dir: str | Path, figures: dict, run_info: dict | None = None,
                 title: str = "lvo report") -> tuple[Path, Path]:
    """Write ``report.json`` ({"run": run_info, "estimates": figures}, as given: flat or per
    sequence) and ``report.md`` (:func:`render_report_md`) atomically."""
    out_dir = Path(out_dir)
    md = render_report_md(figures, run_info, title)
    text = to_json({"run": run_info or {}, "estimates": figures})
    jpath, mpath = out_dir / "report.json", out_dir / "report.md"
    atomic_write_text(jpath, text)
    atomic_write_text(mpath, md)
    return jpath, mpath
