"""Tables over several runs: the run-to-run spread of each sequence, preset and method.

A run folder is what ``lvo-run`` writes: ``report.json`` (``{"run": {seq: stats}, "estimates":
{seq: {name: figures}}}``, see :mod:`lvo.eval.report`) and the trajectories it produced
(``<seq>_optimized.txt``, ``<seq>_raw.txt``, KITTI format).  :func:`write_run_table` gathers
several such folders (the same sequences run with different seeds, or different presets) and writes

* ``table.md`` and ``table.csv``: one row per sequence, preset and method with the number of runs
  and the mean, std (population, ddof 0, as evo's statistics) and max over the runs of the ATE
  rmse, KITTI t_err and r_err, the snippet ATE mean, the frames lost (percent of the frames) and
  frames/s;
* ``<seq>_runs_top_view.png``: every run's trajectories of that sequence in one top view (one
  colour per preset and method), Sim(3)-aligned to the ground truth where one is given.

Method = the estimate's name without its ``<seq>_`` prefix (``optimized``, ``raw``, or the stem of a
``--compare`` file); preset = the label given as ``LABEL=RUN_DIR``, else the run's ``mode``.
Frames lost and frames/s describe the run, so they are shown on the trajectories the run itself
wrote (those with a trajectory file in the folder) and left empty for ``--compare`` trajectories.
The figures are read from ``report.json`` as the run computed them (its alignments are named in
the table's notes); nothing is re-evaluated.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data.trajectory import Trajectory, read_kitti
from ..errors import InputError
from ..fileio import atomic_write_text

logger = logging.getLogger(__name__)

# (column key, label, figure group, figure key); frames_lost_percent and fps come from the run
METRICS = (
    ("ate_rmse", "ATE rmse [m]", "ate", "rmse"),
    ("t_err_percent", "t_err [%]", "kitti", "t_err_percent"),
    ("r_err_deg_per_100m", "r_err [deg/100 m]", "kitti", "r_err_deg_per_100m"),
    ("snippet_ate", "snippet ATE [m]", "snippet_ate", "mean"),
    ("frames_lost_percent", "frames lost [%]", None, None),
    ("fps", "frames/s", None, None),
)


@dataclass
class RunFolder:
    """One ``lvo-run`` output folder: its figures and run statistics per sequence."""

    path: Path
    label: str | None
    figures: dict[str, dict[str, dict]]  # sequence -> estimate name -> figures
    run_info: dict[str, dict]  # sequence -> run statistics


@dataclass
class TableRow:
    """One sequence, preset and method: the per-run values of each metric (None where absent)."""

    sequence: str
    preset: str
    method: str
    runs: list[Path] = field(default_factory=list)
    values: dict[str, list[float | None]] = field(default_factory=dict)
    trajectories: list[Trajectory] = field(default_factory=list)
    notes: set[str] = field(default_factory=set)

    def stats(self, key: str) -> dict:
        """{"mean", "std", "max", "n"} over the runs that have the metric (None when none has)."""
        vals = np.array([v for v in self.values.get(key, []) if v is not None and math.isfinite(v)], dtype=float)
        if len(vals) == 0:
            return {"mean": None, "std": None, "max": None, "n": 0}
        # about the first run's value: runs that agree give it back exactly, and a spread of exactly 0
        # (the sum of three equal floats divided by 3 is not always that float again)
        dev = vals - vals[0]
        mean, std = float(vals[0] + dev.mean()), float(dev.std())
        return {"mean": mean, "std": std, "max": float(vals.max()), "n": int(len(vals))}


def parse_run_args(items: list[str | Path]) -> list[tuple[str | None, Path]]:
    """``RUN_DIR`` or ``LABEL=RUN_DIR`` -> [(label or None, Path)]."""
    out: list[tuple[str | None, Path]] = []
    for item in items:
        text = str(item)
        label, sep, path = text.partition("=")
        if sep and label and path and not Path(text).exists():
            out.append((label, Path(path)))
        else:
            out.append((None, Path(text)))
    return out


def read_run_folder(path: str | Path, label: str | None = None) -> RunFolder:
    """Read ``report.json`` of an ``lvo-run`` folder; a missing or malformed one -> InputError."""
    path = Path(path)
    if not path.is_dir():
        raise InputError("not a run folder (no such directory)", path)
    rpath = path / "report.json"
    try:
        doc = json.loads(rpath.read_text())
    except FileNotFoundError:
        raise InputError("no report.json: not an lvo-run output folder", rpath) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg})", rpath, exc.lineno) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read file ({exc.__class__.__name__})", rpath) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("estimates"), dict):
        raise InputError("report.json has no 'estimates' section", rpath)
    figures, run_info = doc["estimates"], doc.get("run") or {}
    from .report import _is_flat

    if _is_flat(figures):  # a single-sequence report without sequence keys
        figures, run_info = {"all": figures}, {"all": run_info}
    for seq, figs in figures.items():
        if not isinstance(figs, dict) or not all(isinstance(f, dict) for f in figs.values()):
            raise InputError(f"report.json: sequence {seq!r} does not map estimate names to figures", rpath)
    return RunFolder(path, label, figures, {k: v for k, v in run_info.items() if isinstance(v, dict)})


def _method(seq: str, name: str) -> str:
    return name[len(seq) + 1 :] if name.startswith(f"{seq}_") else name


def _run_stat(info: dict, key: str) -> float | None:
    if key == "fps":
        v = info.get("fps")
        return None if v is None else float(v)
    frames, lost = info.get("frames"), info.get("frames_lost")
    if not frames or lost is None:
        return None
    return 100.0 * float(lost) / float(frames)


def gather_runs(folders: list[RunFolder]) -> list[TableRow]:
    """Group the estimates of all run folders by (sequence, preset, method), in first-seen order."""
    rows: dict[tuple[str, str, str], TableRow] = {}
    for run in folders:
        sequences = list(dict.fromkeys([*run.figures, *run.run_info]))
        for seq in sequences:
            info = run.run_info.get(seq, {})
            preset = run.label or str(info.get("mode") or "run")
            names = list(run.figures.get(seq, {}))
            names += [p.stem for p in sorted(run.path.glob(f"{seq}_*.txt")) if p.stem not in names]
            for name in names:
                figs = run.figures.get(seq, {}).get(name, {})
                key = (seq, preset, _method(seq, name))
                row = rows.setdefault(key, TableRow(*key))
                row.runs.append(run.path)
                traj_path = run.path / f"{name}.txt"
                own = traj_path.is_file()
                for col, _, group, fkey in METRICS:
                    if group is None:
                        v = _run_stat(info, col) if own else None
                    else:
                        v = (figs.get(group) or {}).get(fkey)
                    row.values.setdefault(col, []).append(None if v is None else float(v))
                if own:
                    traj = read_kitti(traj_path)
                    traj.name = f"{preset}/{_method(seq, name)}"
                    row.trajectories.append(traj)
                ate_align = (figs.get("ate") or {}).get("align")
                kitti = figs.get("kitti") or {}
                if ate_align:
                    row.notes.add(f"ATE: evo {ate_align}")
                if kitti.get("protocol") or kitti.get("align"):
                    row.notes.add(f"t_err/r_err: {kitti.get('protocol') or 'KITTI devkit, ' + kitti['align']}")
    return list(rows.values())


def _cell(st: dict, digits: int = 4) -> str:
    if st["mean"] is None:
        return "–"
    return f"{st['mean']:.{digits}f} ± {st['std']:.{digits}f} ({st['max']:.{digits}f})"


def render_table_md(rows: list[TableRow], run_paths: list[Path]) -> str:
    """table.md: per sequence one markdown table, cells ``mean ± std (max)`` over the runs."""
    lines = [
        "# lvo runs",
        "",
        f"{len(run_paths)} run folder(s): " + ", ".join(f"`{p}`" for p in run_paths) + ".",
        "Cells: mean ± std (max) over the runs that have the figure; std is the population std (ddof 0). "
        "Frames lost and frames/s are the run's, shown on the trajectories the run wrote.",
        "",
    ]
    notes = sorted(set().union(*(r.notes for r in rows))) if rows else []
    if notes:
        lines += ["Protocols (as the runs computed them): " + "; ".join(notes) + ".", ""]
    for seq in dict.fromkeys(r.sequence for r in rows):
        lines += [
            f"## Sequence {seq}",
            "",
            "| preset | method | runs | " + " | ".join(m[1] for m in METRICS) + " |",
            "|---|---|---:|" + "---:|" * len(METRICS),
        ]
        for r in (r for r in rows if r.sequence == seq):
            digits = {"frames_lost_percent": 2, "fps": 2}
            cells = [_cell(r.stats(m[0]), digits.get(m[0], 4)) for m in METRICS]
            lines.append(f"| {r.preset} | {r.method} | {len(r.runs)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def render_table_csv(rows: list[TableRow]) -> str:
    """table.csv: sequence, preset, method, runs, then <metric>_mean, _std, _max for each metric."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        ["sequence", "preset", "method", "runs"] + [f"{m[0]}_{s}" for m in METRICS for s in ("mean", "std", "max")]
    )
    for r in rows:
        vals = []
        for m in METRICS:
            st = r.stats(m[0])
            vals += ["" if st[s] is None else repr(st[s]) for s in ("mean", "std", "max")]
        w.writerow([r.sequence, r.preset, r.method, len(r.runs)] + vals)
    return buf.getvalue()


def write_run_table(
    out_dir: str | Path,
    run_dirs: Sequence[str | Path | tuple[str | None, str | Path]],
    references: Mapping[str, Trajectory | str | Path] | None = None,
    align: str = "sim3",
) -> dict[str, Path]:
    """Gather ``run_dirs`` (paths, or (label, path) pairs to name the preset) and write
    ``table.md``, ``table.csv`` and ``<seq>_runs_top_view.png`` into ``out_dir``.

    ``references``: sequence -> ground truth (Trajectory or KITTI file) to draw and ``align`` the
    trajectories in the plots (plotted as they are without one).  Everything is read and computed
    before anything is written; each file is written atomically.  Returns file name -> path.
    """
    from .plots import runs_top_view_figure, save_figure

    items = [(None, Path(d)) if not isinstance(d, tuple) else (d[0], Path(d[1])) for d in run_dirs]
    if not items:
        raise InputError("no run folder to tabulate")
    seen: set[Path] = set()
    for _, p in items:
        if p.resolve() in seen:
            raise InputError("the same run folder is given twice", p)
        seen.add(p.resolve())
    folders = [read_run_folder(p, label) for label, p in items]
    rows = gather_runs(folders)
    refs = {seq: (r if isinstance(r, Trajectory) else read_kitti(r)) for seq, r in (references or {}).items()}
    figures = {}
    for seq in dict.fromkeys(r.sequence for r in rows):
        groups = {f"{r.preset}/{r.method}": r.trajectories for r in rows if r.sequence == seq and r.trajectories}
        if groups:
            figures[f"{seq}_runs_top_view.png"] = runs_top_view_figure(
                refs.get(seq), groups, align, title=f"sequence {seq}: all runs"
            )
    md = render_table_md(rows, [p for _, p in items])
    text_csv = render_table_csv(rows)
    out_dir = Path(out_dir)
    paths = {"table.md": out_dir / "table.md", "table.csv": out_dir / "table.csv"}
    atomic_write_text(paths["table.md"], md)
    atomic_write_text(paths["table.csv"], text_csv)
    for name, fig in figures.items():
        paths[name] = save_figure(out_dir / name, fig)
    return paths
