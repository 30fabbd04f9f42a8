"""``lvo-eval``: trajectory and depth evaluation.  Thin over :mod:`lvo.eval`.

    lvo-eval traj --ref GT --est EST [EST ...] --format kitti|tum [--align none|se3|sim3]
                  [--max-diff 0.01] [--json OUT] [--plot OUT.png] [--save-results DIR]
    lvo-eval depth --pred DIR --gt DIR [--max-depth 80] [--json OUT]

Everything is computed before anything is written; outputs are written atomically.  Bad input
gives one line ``error: FILE[:LINE]: message`` on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputError, cli_entry


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lvo-eval", description="Evaluate trajectories (evo ATE, snippet ATE, "
                                "KITTI t_err/r_err, RPE) and depth maps (Eigen protocol).")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("traj", help="trajectories against a reference",
                       description="One row per estimate: ATE (evo APE, translation), Zhou et al.'s 5-frame "
                                   "snippet ATE, the KITTI devkit t_err/r_err (KITTI format) and per-frame RPE.")
    t.add_argument("--ref", required=True, help="reference (ground-truth) trajectory file")
    t.add_argument("--est", required=True, nargs="+", help="estimated trajectory file(s)")
    t.add_argument("--format", required=True, choices=("kitti", "tum"), dest="fmt",
                   help="kitti: 12 numbers a line, equal pose counts; tum: 't x y z qx qy qz qw', "
                        "associated by timestamp")
    t.add_argument("--align", default="sim3", choices=("none", "se3", "sim3"),
                   help="Umeyama alignment of the estimate for ATE and RPE (default sim3, as evo_ape -as)")
    t.add_argument("--kitti-align", default="none", choices=("none", "se3", "sim3", "scale"),
                   help="alignment before the KITTI devkit metric (default none, as the devkit)")
    t.add_argument("--max-diff", type=float, default=0.01,
                   help="TUM: largest timestamp difference of an associated pair, seconds (default 0.01)")
    t.add_argument("--json", type=Path, help="write the figures as JSON (estimate file name -> figures)")
    t.add_argument("--plot", type=Path, help="write a top-view PNG here and the error over distance beside it "
                                             "(<stem>_error.png)")
    t.add_argument("--save-results", type=Path, metavar="DIR",
                   help="write evo result archives (<estimate>_ape.zip, for evo_res) into DIR")

    d = sub.add_parser("depth", help="depth maps against ground truth (Eigen protocol)",
                       description="Garg crop, depth cap, per-image median scaling, clamp after scaling. "
                                   "Predictions: 16-bit PNG (metres x 256) or .npy; ground truth: 16-bit PNG; "
                                   "matched by file stem.")
    d.add_argument("--pred", required=True, type=Path, help="directory of predicted depth maps")
    d.add_argument("--gt", required=True, type=Path, help="directory of ground-truth depth PNGs")
    d.add_argument("--max-depth", type=float, default=80.0, help="depth cap in metres (default 80)")
    d.add_argument("--min-depth", type=float, default=1e-3, help="smallest valid depth in metres (default 1e-3)")
    d.add_argument("--no-crop", action="store_true", help="evaluate the whole image, not the Garg crop")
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


def _traj(args) -> int:
    from ..data.trajectory import read_trajectory
    from ..eval import error_over_distance_figure, evaluate_all, format_table, save_ape_results, save_figure, \
        top_view_figure, write_json

    if args.fmt == "tum" and not args.max_diff >= 0:
        raise InputError(f"--max-diff must be >= 0, got {args.max_diff}")
    ref = read_trajectory(args.ref, args.fmt)
    ref.meta["path"] = args.ref
    estimates = {}
    for name, path in zip(_names(args.est), args.est):
        est = read_trajectory(path, args.fmt)
        est.meta["path"] = path
        est.name = name
        estimates[name] = est
    evaluations = evaluate_all(ref, estimates, args.fmt, args.align, args.max_diff, args.kitti_align)
    figures = {name: ev.figures for name, ev in evaluations.items()}
    plots = []
    if args.plot is not None:
        err_path = args.plot.with_name(args.plot.stem + "_error.png")
        plots = [(args.plot, top_view_figure(ref, estimates, args.fmt, args.align, args.max_diff)),
                 (err_path, error_over_distance_figure(ref, estimates, args.fmt, args.align, args.max_diff))]
    # All computed: now print and write.
    print(f"reference {args.ref} ({args.fmt}, align {args.align})")
    print(format_table(figures))
    if args.json is not None:
        _write(args.json, lambda: write_json(args.json, figures))
    for path, fig in plots:
        _write(path, lambda: save_figure(path, fig))
    if args.save_results is not None:
        _write(args.save_results, lambda: save_ape_results(args.save_results, evaluations))
    return 0


def _depth(args) -> int:
    from ..eval import METRIC_KEYS, evaluate_depth_dirs, write_json

    res = evaluate_depth_dirs(args.pred, args.gt, args.min_depth, args.max_depth, crop=not args.no_crop,
                              median_scaling=not args.no_median_scaling, progress=not args.no_progress)
    res.update({"max_depth": args.max_depth, "min_depth": args.min_depth, "crop": not args.no_crop,
                "median_scaling": not args.no_median_scaling})
    print("  ".join(f"{k:>8}" for k in METRIC_KEYS) + "  images")
    print("  ".join(f"{res[k]:8.4f}" for k in METRIC_KEYS) + f"  {res['count']:6d}")
    if args.json is not None:
        _write(args.json, lambda: write_json(args.json, res))
    return 0


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "traj":
        return _traj(args)
    return _depth(args)


if __name__ == "__main__":
    sys.exit(main())
