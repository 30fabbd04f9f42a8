"""``lvo-eval``: trajectory and depth evaluation.  Thin over :mod:`lvo.eval`.

    lvo-eval traj --ref GT --est EST [EST ...] --format kitti|tum|euroc [--camera-yaml SENSOR.yaml]
                  [--align none|se3|sim3] [--kitti-align none|se3|sim3|7dof|6dof|scale|scale_7dof]
                  [--rpe evo|kitti|tum] [--delta D] [--max-diff 0.01]
                  [--json OUT] [--plot OUT.png] [--save-results DIR]
    lvo-eval table RUN_DIR [RUN_DIR ...] --out DIR [--ref SEQ=FILE ...]
    lvo-eval depth --pred DIR --gt DIR [--protocol kitti|tum] [--max-depth M] [--json OUT]

Everything is computed before anything is written; outputs are written atomically.  Bad input
gives one line ``error: FILE[:LINE]: message`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from functools import partial
from pathlib import Path

from ..errors import InputError, cli_entry
from .common import add_verbose, setup_logging

logger = logging.getLogger(__name__)

KITTI_ALIGN_CHOICES = ("none", "se3", "sim3", "7dof", "6dof", "scale", "scale_7dof")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lvo-eval",
        description="Evaluate trajectories (evo ATE, snippet ATE, "
        "KITTI t_err/r_err, RPE) and depth maps (Eigen protocol).",
    )
    add_verbose(p)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser(
        "traj",
        help="trajectories against a reference",
        description="One row per estimate: ATE (evo APE, translation), Zhou et al.'s 5-frame "
        "snippet ATE, KITTI t_err/r_err (KITTI format; the devkit's or the "
        "kitti-odom-eval toolbox's protocol) and RPE (evo's, kitti-odom-eval's or "
        "TUM's).",
    )
    t.add_argument("--ref", required=True, help="reference (ground-truth) trajectory file")
    t.add_argument("--est", required=True, nargs="+", help="estimated trajectory file(s)")
    t.add_argument(
        "--format",
        required=True,
        choices=("kitti", "tum", "euroc"),
        dest="fmt",
        help="kitti: 12 numbers a line (one pose per frame, equal counts) or 13 with a leading "
        "frame index (frames may be missing); tum: 't x y z qx qy qz qw', associated by "
        "timestamp; euroc: the reference is EuRoC ground truth (state_groundtruth_estimate0/"
        "data.csv, body frame) turned into camera poses with --camera-yaml, the estimates "
        "TUM files",
    )
    t.add_argument(
        "--camera-yaml",
        type=Path,
        metavar="SENSOR_YAML",
        help="euroc: the camera's sensor.yaml (mav0/cam0/sensor.yaml) whose T_BS maps camera to body",
    )
    t.add_argument(
        "--align",
        default="sim3",
        choices=("none", "se3", "sim3"),
        help="Umeyama alignment of the estimate for ATE and RPE (default sim3, as evo_ape -as)",
    )
    t.add_argument(
        "--kitti-align",
        default="none",
        choices=KITTI_ALIGN_CHOICES,
        help="protocol of the KITTI segment metric: none (the devkit: no alignment, the default), "
        "se3/sim3 (evo's Umeyama first), or the kitti-odom-eval toolbox's 7dof, 6dof, scale "
        "(least-squares scale), scale_7dof (7-DoF fit, only its scale applied), which also "
        "report the toolbox's ATE and RPE",
    )
    t.add_argument(
        "--rpe",
        default="evo",
        choices=("evo", "kitti", "tum"),
        help="RPE protocol: evo (rmse at --delta frames, default), kitti (kitti-odom-eval: mean of "
        "consecutive frame pairs), tum (evaluate_rpe.py: pairs --delta s apart, rmse in m/s "
        "and deg/s; needs timestamps)",
    )
    t.add_argument(
        "--delta",
        type=float,
        default=None,
        help="RPE spacing: frames for --rpe evo/kitti (default 1), seconds for --rpe tum (default 1)",
    )
    t.add_argument(
        "--max-diff",
        type=float,
        default=0.01,
        help="TUM/EuRoC: largest timestamp difference of an associated pair, seconds (default 0.01)",
    )
    t.add_argument("--json", type=Path, help="write the figures as JSON (estimate file name -> figures)")
    t.add_argument(
        "--plot", type=Path, help="write a top-view PNG here and the error over distance beside it (<stem>_error.png)"
    )
    t.add_argument(
        "--save-results",
        type=Path,
        metavar="DIR",
        help="write evo result archives (<estimate>_ape.zip, for evo_res) into DIR",
    )

    tb = sub.add_parser(
        "table",
        help="a table over several lvo-run folders (run-to-run spread)",
        description="Gather lvo-run output folders (report.json and trajectories), group them by "
        "sequence, preset (the run's mode, or LABEL=RUN_DIR) and method, and write "
        "table.md, table.csv (mean, std, max over runs) and one top-view plot of all "
        "runs per sequence.",
    )
    tb.add_argument("runs", nargs="+", metavar="RUN_DIR", help="lvo-run output folder, or LABEL=RUN_DIR")
    tb.add_argument("--out", required=True, type=Path, help="folder for table.md, table.csv and the plots")
    tb.add_argument(
        "--ref",
        nargs="+",
        default=[],
        metavar="SEQ=FILE",
        help="ground truth (KITTI format) to draw and align the trajectories in the plots",
    )

    d = sub.add_parser(
        "depth",
        help="depth maps against ground truth (Eigen protocol)",
        description="Garg crop, depth cap, per-image median scaling, clamp after scaling. "
        "Predictions: 16-bit PNG (metres x 256) or .npy; ground truth: 16-bit PNG; "
        "matched by file stem.",
    )
    d.add_argument("--pred", required=True, type=Path, help="directory of predicted depth maps")
    d.add_argument("--gt", required=True, type=Path, help="directory of ground-truth depth PNGs")
    d.add_argument(
        "--protocol",
        choices=("kitti", "tum"),
        default="kitti",
        help="kitti: GT PNG in metres x 256, cap 80 m, Garg crop; tum: Kinect PNG in metres x 5000, "
        "cap 10 m, whole image (both with per-image median scaling)",
    )
    d.add_argument("--max-depth", type=float, help="depth cap in metres (default: the protocol's)")
    d.add_argument("--min-depth", type=float, default=1e-3, help="smallest valid depth in metres (default 1e-3)")
    d.add_argument("--no-crop", action="store_true", help="evaluate the whole image, not the Garg crop (kitti)")
    d.add_argument("--no-median-scaling", action="store_true", help="no per-image median scaling")
    d.add_argument("--json", type=Path, help="write the metrics as JSON")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _names(paths: list[str]) -> list[str]:
    """JSON keys: file names, or the paths as given where two file names coincide."""
    names = [Path(p).name for p in paths]
    if len(set(names)) == len(names):
        return names
    if len(set(paths)) != len(paths):
        dup = next(p for p in paths if paths.count(p) > 1)
        raise InputError("the same estimate file is given twice", dup)
    return list(paths)


def _write(path: Path, writer) -> None:
    try:
        writer()
    except OSError as exc:
        raise InputError(f"cannot write output ({exc.strerror or exc.__class__.__name__})", path) from None


def _read_reference(args):
    from ..data.trajectory import camera_trajectory, read_euroc_groundtruth, read_sensor_extrinsics, read_trajectory

    if args.fmt != "euroc":
        if args.camera_yaml is not None:
            raise InputError("--camera-yaml goes with --format euroc", args.camera_yaml)
        return read_trajectory(args.ref, args.fmt, reference=True)
    if args.camera_yaml is None:
        raise InputError(
            "--format euroc needs --camera-yaml (the camera's sensor.yaml with T_BS): EuRoC ground "
            "truth is the body (IMU) frame",
            args.ref,
        )
    body = read_euroc_groundtruth(args.ref)
    return camera_trajectory(body, read_sensor_extrinsics(args.camera_yaml))


def _traj(args) -> int:
    from ..data.trajectory import read_trajectory
    from ..eval import (
        error_over_distance_figure,
        evaluate_all,
        format_table,
        protocol_name,
        rpe_label,
        save_ape_results,
        save_figure,
        top_view_figure,
        write_json,
    )

    if args.fmt in ("tum", "euroc") and not args.max_diff >= 0:
        raise InputError(f"--max-diff must be >= 0, got {args.max_diff}")
    if args.fmt != "kitti" and args.kitti_align != "none":
        raise InputError("--kitti-align needs --format kitti (the KITTI segment metric)", args.ref)
    ref = _read_reference(args)
    ref.meta["path"] = args.ref
    fmt = "tum" if args.fmt == "euroc" else args.fmt  # EuRoC: camera poses associated by time
    estimates = {}
    for name, path in zip(_names(args.est), args.est):
        est = read_trajectory(path, fmt)
        est.meta["path"] = path
        est.name = name
        estimates[name] = est
    evaluations = evaluate_all(ref, estimates, fmt, args.align, args.max_diff, args.kitti_align, args.rpe, args.delta)
    figures = {name: ev.figures for name, ev in evaluations.items()}
    plots = []
    if args.plot is not None:
        err_path = args.plot.with_name(args.plot.stem + "_error.png")
        plots = [
            (args.plot, top_view_figure(ref, estimates, fmt, args.align, args.max_diff)),
            (err_path, error_over_distance_figure(ref, estimates, fmt, args.align, args.max_diff)),
        ]
    # All computed: now print and write.
    first = next(iter(figures.values()))
    kitti = f"; KITTI metric: {protocol_name(args.kitti_align)}" if fmt == "kitti" else ""
    print(f"reference {args.ref} ({args.fmt}, align {args.align}{kitti}; RPE: {rpe_label(first['rpe'])})")
    print(format_table(figures))
    if args.json is not None:
        _write(args.json, lambda: write_json(args.json, figures))
    for path, fig in plots:
        _write(path, partial(save_figure, path, fig))
    if args.save_results is not None:
        _write(args.save_results, lambda: save_ape_results(args.save_results, evaluations))
    return 0


def _table(args) -> int:
    from ..data.trajectory import read_kitti
    from ..eval.table import parse_run_args, write_run_table

    refs = {}
    for item in args.ref:
        seq, sep, path = item.partition("=")
        if not sep or not seq or not path:
            raise InputError("give --ref as SEQ=FILE", item)
        refs[seq] = read_kitti(path)
    paths = write_run_table(args.out, parse_run_args(args.runs), references=refs)
    print((paths["table.md"]).read_text().rstrip())
    print(f"outputs in {args.out}")
    return 0


def _depth(args) -> int:
    from ..eval import METRIC_KEYS, evaluate_depth_dirs, write_json
    from ..eval.depth import DEPTH_PROTOCOLS

    per_metre, cap, crop = DEPTH_PROTOCOLS[args.protocol]
    max_depth = cap if args.max_depth is None else args.max_depth
    crop = crop and not args.no_crop
    res = evaluate_depth_dirs(
        args.pred,
        args.gt,
        args.min_depth,
        max_depth,
        crop=crop,
        median_scaling=not args.no_median_scaling,
        progress=not args.no_progress,
        gt_per_metre=per_metre,
    )
    res.update(
        {
            "protocol": args.protocol,
            "max_depth": max_depth,
            "min_depth": args.min_depth,
            "crop": crop,
            "median_scaling": not args.no_median_scaling,
        }
    )
    print("  ".join(f"{k:>8}" for k in METRIC_KEYS) + "  images")
    print("  ".join(f"{res[k]:8.4f}" for k in METRIC_KEYS) + f"  {res['count']:6d}")
    if args.json is not None:
        _write(args.json, lambda: write_json(args.json, res))
    return 0


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.command == "traj":
        return _traj(args)
    if args.command == "table":
        return _table(args)
    return _depth(args)


if __name__ == "__main__":
    sys.exit(main())
