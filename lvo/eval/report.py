"""All trajectory figures of several estimates against one reference, and the reports built on them.

``evaluate(ref, {"raw": T1, "optimized": T2, ...})`` gives, per estimate::

    {"ate":  {rmse, mean, median, std, max, min, pairs, scale, align},       # evo APE, translation
     "snippet_ate": {mean, std, count, length},                               # Zhou et al. 5-frame
     "kitti": {t_err_percent, r_err_deg_per_100m, r_err_rad_per_m, segments,  # KITTI input only
               per_length, align, scale, protocol,
               [ate_rmse, rpe_trans_mean, rpe_rot_mean_deg, rpe_pairs]},      # kitti-odom-eval only
     "rpe":  {trans, rot_deg, trans_rmse, rot_rmse_deg, ..., pairs,           # evo, kitti or tum
              protocol, statistic, delta, delta_unit}}

``kitti.protocol`` names the segment metric's protocol ("KITTI devkit", "KITTI devkit, evo sim3
alignment", "kitti-odom-eval 7dof", ...); ``rpe.protocol`` the RPE's, whose published statistic
(rmse or mean) is ``rpe.trans`` / ``rpe.rot_deg``.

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
from .ate import FORMATS, ape_result, associate, ate_from_result, check_align
from .kitti_metric import check_kitti_align, kitti_metric_pair
from .plots import plot_error_over_distance, plot_top_view  # noqa: F401  (the report API in one place)
from .rpe_protocols import check_rpe, relative_pose_error
from .snippet import snippet_ate_poses


@dataclass
class EstimateEvaluation:
    """Everything computed for one estimate: the JSON-ready ``figures`` and evo's APE ``result``."""

    name: str
    figures: dict
    result: object  # evo.core.result.Result


def evaluate_one(ref: Trajectory, est: Trajectory, fmt: str = "kitti", align: str = "sim3",
                 max_diff: float = 0.01, kitti_align: str = "none", name: str | None = None,
                 rpe: str = "evo", delta: float | None = None) -> EstimateEvaluation:
    """All figures of one estimate (see the module docstring); bad input -> InputError naming it.

    ``kitti_align``: the KITTI metric's protocol (:data:`lvo.eval.kitti_metric.KITTI_ALIGN_MODES`);
    ``rpe``/``delta``: the RPE protocol (:data:`lvo.eval.rpe.RPE_PROTOCOLS`) and its spacing."""
    if fmt not in FORMATS:
        raise InputError(f"unknown trajectory format {fmt!r} (kitti or tum)")
    check_align(align)
    check_kitti_align(kitti_align)
    check_rpe(rpe)
    pair = associate(ref, est, fmt, max_diff)
    result = ape_result(pair, align)
    ate_fig = {**ate_from_result(result, pair.pairs), "align": align}
    figures = {"ate": ate_fig}
    figures["snippet_ate"] = snippet_ate_poses(ref.poses[pair.ref_ids], est.poses[pair.est_ids],
                                               frames=pair.frames)
    if fmt == "kitti":
        figures["kitti"] = kitti_metric_pair(pair, kitti_align, ref.poses)
    aligned = result.trajectories[pair.est.name]
    figures["rpe"] = {**relative_pose_error(rpe, pair, aligned, ref, est, ate_fig["scale"], delta), "align": align}
    return EstimateEvaluation(name or est.name or "estimate", figures, result)


def evaluate_all(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str = "kitti", align: str = "sim3",
                 max_diff: float = 0.01, kitti_align: str = "none", rpe: str = "evo",
                 delta: float | None = None) -> dict[str, EstimateEvaluation]:
    """:func:`evaluate_one` for each estimate (dict name -> Trajectory), keeping evo's results."""
    if not estimates:
        raise InputError("no estimate to evaluate")
    return {name: evaluate_one(ref, est, fmt, align, max_diff, kitti_align, name, rpe, delta)
            for name, est in estimates.items()}


def evaluate(ref: Trajectory, estimates: dict[str, Trajectory], fmt: str = "kitti", align: str = "sim3",
             max_diff: float = 0.01, kitti_align: str = "none", rpe: str = "evo",
             delta: float | None = None) -> dict[str, dict]:
    """dict name -> figures ({"ate", "snippet_ate", "kitti" (KITTI format only), "rpe"})."""
    return {name: ev.figures
            for name, ev in evaluate_all(ref, estimates, fmt, align, max_diff, kitti_align, rpe, delta).items()}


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
    ("ATE SE(3) rmse [m]", "ate_se3", "rmse", 4),
    ("metric scale error [%]", "ate_se3", "scale_error_percent", 2),
    ("snippet ATE mean [m]", "snippet_ate", "mean", 4),
    ("snippet ATE std [m]", "snippet_ate", "std", 4),
    ("snippets", "snippet_ate", "count", 0),
    ("KITTI t_err [%]", "kitti", "t_err_percent", 4),
    ("KITTI r_err [deg/100 m]", "kitti", "r_err_deg_per_100m", 4),
    ("KITTI segments", "kitti", "segments", 0),
    ("kitti-odom-eval ATE [m]", "kitti", "ate_rmse", 4),
    ("kitti-odom-eval RPE trans mean [m]", "kitti", "rpe_trans_mean", 4),
    ("kitti-odom-eval RPE rot mean [deg]", "kitti", "rpe_rot_mean_deg", 4),
    ("RPE trans", "rpe", "trans", 4),
    ("RPE rot", "rpe", "rot_deg", 4),
    ("RPE pairs", "rpe", "pairs", 0),
)


def rpe_label(rpe: dict | None) -> str:
    """'evo rmse, 1 frame(s)' / 'kitti mean, 1 frame(s)' / 'tum rmse, 1 s': what an RPE figure is."""
    if not rpe:
        return ""
    proto, stat = rpe.get("protocol", "evo"), rpe.get("statistic", "rmse")
    d = rpe.get("delta", rpe.get("delta_frames", 1))
    unit = rpe.get("delta_unit", "frames")
    return f"{proto} {stat}, {d:g} s" if unit == "s" else f"{proto} {stat}, {int(d)} frame(s)"


def _rpe_units(rpe: dict | None) -> tuple[str, str]:
    if rpe and rpe.get("delta_unit") == "s" and rpe.get("delta") == 1.0:
        return "m/s", "deg/s"
    return "m", "deg"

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
        kit = f.get("kitti") or {}
        k = kit.get("protocol") or kit.get("align")
        s = f"ATE/RPE alignment: {a}" + (f"; KITTI metric: {k}" if k else "")
        if f.get("rpe") and f["rpe"].get("protocol"):
            s += f"; RPE: {rpe_label(f['rpe'])}"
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
    first_rpe = next((figures[n].get("rpe") for n in names if figures[n].get("rpe")), None)
    units = {"trans": _rpe_units(first_rpe)[0], "rot_deg": _rpe_units(first_rpe)[1]}
    for label, group, key, digits in _ROWS:
        if not any(figures[n].get(group) for n in names):
            continue
        if group == "kitti" and all((figures[n].get("kitti") or {}).get(key) is None for n in names) \
                and key in ("ate_rmse", "rpe_trans_mean", "rpe_rot_mean_deg"):
            continue  # kitti-odom-eval figures only where that protocol ran
        if key in units:
            stat = (first_rpe or {}).get("statistic", "rmse")
            label = f"{label} {stat} [{units[key]}]"
            if key == "trans" and not any("trans" in (figures[n].get("rpe") or {}) for n in names):
                key = "trans_rmse"
            elif key == "rot_deg" and not any("rot_deg" in (figures[n].get("rpe") or {}) for n in names):
                key = "rot_rmse_deg"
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
    cols = [("ATE rmse", "ate", "rmse", 4), ("pairs", "ate", "pairs", 0), ("scale", "ate", "scale", 4)]
    if any(f.get("ate_se3") for f in figures.values()):
        cols += [("ATE SE3", "ate_se3", "rmse", 4)]
    cols += [("snip mean", "snippet_ate", "mean", 4), ("snip std", "snippet_ate", "std", 4)]
    if any(f.get("kitti") for f in figures.values()):
        cols += [("t_err %", "kitti", "t_err_percent", 3), ("r_err deg/100m", "kitti", "r_err_deg_per_100m", 3)]
    if any((f.get("kitti") or {}).get("ate_rmse") is not None for f in figures.values()):
        cols += [("odom ATE", "kitti", "ate_rmse", 4), ("odom RPE t [m]", "kitti", "rpe_trans_mean", 4),
                 ("odom RPE r [deg]", "kitti", "rpe_rot_mean_deg", 4)]
    first_rpe = next((f.get("rpe") for f in figures.values() if f.get("rpe")), None)
    tu, ru = _rpe_units(first_rpe)
    key_t, key_r = ("trans", "rot_deg") if first_rpe and "trans" in first_rpe else ("trans_rmse", "rot_rmse_deg")
    cols += [(f"RPE t [{tu}]", "rpe", key_t, 4), (f"RPE r [{ru}]", "rpe", key_r, 4)]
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
