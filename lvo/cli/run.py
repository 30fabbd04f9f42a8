"""``lvo-run``: the main job.  Thin over :mod:`lvo.pipeline` and :mod:`lvo.outputs`."""

from __future__ import annotations

import argparse
import datetime as _dt
import re
import sys
import tempfile
from pathlib import Path

from ..errors import InputError, cli_entry
from ..outdir import StagedFolder, check_output_folder
from .common import add_verbose, setup_logging

#: exit status of a run that finished but whose result means nothing (see the README)
EXIT_NOT_A_RESULT = 3


class RunOutputNames:
    """The top-level names an ``lvo-run`` output folder holds (what ``--overwrite`` may replace):
    trajectories, report, table, evo archives, plots and images, per-run folders."""

    PATTERN = re.compile(
        r"(.+_(raw|optimized)\.(txt|tum)|.+_frames\.csv|report\.(json|md|html)|table\.(md|csv)|.+_ape\.zip"
        r"|.+\.png|run-\d+|(.+_)?adapted\.pt)"
    )

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self.PATTERN.fullmatch(name) is not None

    def __iter__(self):
        return iter(())

    def __len__(self) -> int:
        return 0


RUN_OUTPUTS = RunOutputNames()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lvo-run",
        description="Run learned-depth visual odometry on a camera's frames (KITTI odometry or raw, TUM RGB-D, "
        "EuRoC, a ROS bag, an image folder or a video) and report ATE, snippet ATE, RPE and KITTI "
        "t_err/r_err for the raw network and the optimized trajectory.",
    )
    p.add_argument(
        "--input",
        nargs="+",
        metavar="PATH",
        help="what to run: a KITTI odometry sequence folder or raw drive, a TUM RGB-D or EuRoC folder, "
        "a ROS bag, a folder of images or a video file (the layout is detected)",
    )
    p.add_argument("--root", help="KITTI odometry root (holding sequences/ and poses/), with --sequence")
    p.add_argument("--sequence", nargs="+", help="sequence name(s), e.g. 09 10 or seq1")
    p.add_argument(
        "--camera",
        metavar="FILE",
        help="camera YAML (lvo's own, ROS camera_info or ORB-SLAM settings) for --input; replaces the "
        "layout's own calibration (TUM defaults, EuRoC sensor.yaml, a bag's camera_info)",
    )
    p.add_argument("--camera-name", help="which camera of the layout: KITTI 0-3, EuRoC cam0/cam1, TUM fr1/fr2/fr3")
    p.add_argument("--topic", help="image topic of a ROS bag (needed when it has several)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--start", type=int, default=0, help="first frame to use")
    p.add_argument("--end", type=int, help="frame to stop before (exclusive)")
    p.add_argument(
        "--max-diff",
        type=float,
        default=0.02,
        help="seconds: TUM/EuRoC association of depth and ground truth with the frames (default 0.02)",
    )
    p.add_argument(
        "--depth-source",
        choices=("network", "sensor"),
        default="network",
        help="sensor: the sensor's depth (TUM RGB-D, a depth/ folder) in the initializer and the depth "
        "priors instead of the network's (an RGB-D mode)",
    )
    p.add_argument(
        "--camera-height",
        type=float,
        metavar="H",
        help="metres (KITTI: 1.65): recover the metric scale from the ground plane in the depth",
    )
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped demo model)")
    p.add_argument("--config", help="run config YAML (default: the built-in defaults, see --print-config)")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the run config (the defaults, or --config's) as YAML and exit",
    )
    p.add_argument("--out", help="output folder (default: runs/<sequence>-<time>)")
    p.add_argument("--max-frames", type=int, help="use only the first N frames of each sequence")
    p.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="FILE",
        help="reference trajectories to compare with (KITTI format; SEQ=FILE with several sequences)",
    )
    p.add_argument("--geometry-only", action="store_true", help="no network priors: ORB geometry alone")
    p.add_argument(
        "--demo", action="store_true", help="render a short synthetic sequence and run it with the shipped demo model"
    )
    p.add_argument(
        "--batch-lm",
        action="store_true",
        help="finish with a batch Levenberg-Marquardt pass over the last graph segment "
        "(the whole graph with graph.segment_frames: 0)",
    )
    p.add_argument("--seed", type=int, help="RANSAC seed (frontend.ransac_seed; 0: OpenCV's fixed sampling)")
    p.add_argument(
        "--runs",
        type=int,
        default=1,
        help="run every sequence N times with seeds SEED, SEED+1, ... into OUT/run-<seed>/ and write "
        "OUT/table.md and table.csv (mean, std, max over the runs)",
    )
    p.add_argument(
        "--adapt",
        nargs="?",
        const="offline",
        choices=("offline", "online"),
        help="fine-tune the networks self-supervised on the sequence first (offline, the default) or while it "
        "runs (online); the adapted model is written to OUT/adapted.pt",
    )
    p.add_argument("--adapt-steps", type=int, help="offline adaptation: optimizer steps (default: lvo.adapt's)")
    p.add_argument("--adapt-seconds", type=float, help="offline adaptation: a time budget in seconds")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier lvo-run output in --out (refused otherwise; other files are never removed)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--open", action="store_true", help="open OUT/report.html in the default web browser at the end")
    add_verbose(p)
    return p


def _compare_map(items: list[str], sequences: list[str]) -> dict[str, list[Path]]:
    out: dict[str, list[Path]] = {s: [] for s in sequences}
    for item in items:
        seq, sep, file = item.partition("=")
        if sep and seq in out:
            out[seq].append(Path(file))
        elif len(sequences) == 1:
            out[sequences[0]].append(Path(item))
        else:
            raise InputError("with several sequences give --compare as SEQ=FILE", item)
    for paths in out.values():
        for path in paths:
            if not path.is_file():
                raise InputError("comparison trajectory not found", path)
    return out


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    import dataclasses

    from .. import outputs, pipeline  # heavy imports after argument parsing

    if args.max_frames is not None and args.max_frames < 2:
        raise InputError("must be at least 2", "--max-frames")
    if args.runs < 1:
        raise InputError("must be at least 1", "--runs")
    if args.seed is not None and args.seed < 0:
        raise InputError("must be >= 0", "--seed")
    config = pipeline.load_run_config(args.config)
    if args.print_config:
        sys.stdout.write(pipeline.config_yaml(config))
        return 0
    if args.batch_lm:
        config = dataclasses.replace(config, batch_lm=True)
    if args.seed is not None:
        config = dataclasses.replace(config, frontend=dataclasses.replace(config.frontend, ransac_seed=args.seed))
    if args.camera_height is not None and not (0 < args.camera_height < 100):
        raise InputError(f"must be a height in metres, got {args.camera_height}", "--camera-height")
    if args.demo:
        if args.root or args.sequence or args.input:
            raise InputError("--demo takes no --root/--sequence/--input", "--demo")
        out = Path(args.out) if args.out else Path("runs") / f"demo-{_dt.datetime.now():%Y%m%d-%H%M%S}"
        check_output_folder(out, args.overwrite, own_names=RUN_OUTPUTS)
        with tempfile.TemporaryDirectory(prefix="lvo-demo-") as tmp:
            root, sequences = pipeline.render_demo_sequence(Path(tmp), progress=not args.no_progress)
            summary = _run(root, sequences, args, config, out, outputs, pipeline)
    elif args.input:
        if args.root or args.sequence:
            raise InputError("give --input, or --root with --sequence, not both", "--input")
        seqs = [_open_input(path, args) for path in args.input]
        out = (
            Path(args.out)
            if args.out
            else Path("runs") / f"{'-'.join(s.name for s in seqs)}-{_dt.datetime.now():%Y%m%d-%H%M%S}"
        )
        check_output_folder(out, args.overwrite, own_names=RUN_OUTPUTS)
        summary = _run_sequences(seqs, args, config, out, outputs, pipeline)
    else:
        if not args.root or not args.sequence:
            raise InputError("give --input PATH, or --root and --sequence (or --demo)", "lvo-run")
        out = (
            Path(args.out)
            if args.out
            else Path("runs") / f"{'-'.join(args.sequence)}-{_dt.datetime.now():%Y%m%d-%H%M%S}"
        )
        check_output_folder(out, args.overwrite, own_names=RUN_OUTPUTS)
        summary = _run(Path(args.root), args.sequence, args, config, out, outputs, pipeline)
    print(summary)
    print(f"outputs in {out}")
    print(f"report: {out / 'report.html'}")
    if args.open:
        outputs.open_report(out / "report.html")
    for seq, why in getattr(args, "not_results", []):
        print(f"warning: {seq}: {why}: not a result (exit status {EXIT_NOT_A_RESULT})", file=sys.stderr)
    return EXIT_NOT_A_RESULT if getattr(args, "not_results", []) else 0


def _open_input(path: str, args):
    from ..data.source import open_input

    return open_input(
        path,
        camera=args.camera,
        topic=args.topic,
        stride=args.stride,
        start=args.start,
        end=args.end,
        depth=args.depth_source == "sensor",
        camera_name=args.camera_name,
        max_diff=args.max_diff,
    )


def _run(root, sequences, args, config, out, outputs, pipeline) -> str:
    if args.camera or args.topic or args.camera_name:
        raise InputError("--camera, --camera-name and --topic go with --input", "--root")
    seqs = [
        pipeline.open_sequence(
            root, name, config, stride=args.stride, start=args.start, end=args.end, depth=args.depth_source == "sensor"
        )
        for name in sequences
    ]  # every sequence is checked before any runs
    return _run_sequences(seqs, args, config, out, outputs, pipeline)


def _check_before_running(seqs, args, predictor, compare, outputs) -> None:
    """Everything about the inputs that can be checked before the first frame runs."""
    import numpy as np

    from ..data.trajectory import Trajectory

    for seq in seqs:
        n = len(seq) if args.max_frames is None else min(len(seq), args.max_frames)
        need = predictor.n_frames if predictor is not None else 2
        if n < need:
            what = f"the pose network's window needs {need}" if predictor is not None else "a run needs 2"
            raise InputError(f"{n} frames to run, but {what}", seq.dir if args.max_frames is None else "--max-frames")
        like = Trajectory(np.tile(np.eye(4), (n, 1, 1)), np.asarray(seq.times[:n], dtype=np.float64))
        for path in compare.get(seq.name, []):
            outputs.read_comparison(path, like)  # one pose per frame run (or frame-indexed within them)


def _adapt(seq, predictor, args, config, pipeline):
    """The networks a sequence runs with under ``--adapt``: ``(predictor, online adapter or None, figures)``.

    Offline: :func:`lvo.adapt.adapt` first (its model is kept for OUT/adapted.pt); the figures hold the
    adaptation's record and, before and after, the start-up domain check and (with ground truth) the
    raw network's ATE and snippet ATE.  Online: a fresh copy of the networks and an OnlineAdapter
    that steps between frames."""
    if not args.adapt:
        return predictor, None, {}
    if predictor is None:
        raise InputError("adaptation needs the networks (not --geometry-only)", "--adapt")
    from ..adapt import OnlineAdapter, adapt

    if args.adapt == "online":
        own = pipeline.load_predictor(args.checkpoint)  # the adapter swaps its weights: one copy per sequence
        return own, OnlineAdapter(own, seed=config.frontend.ransac_seed), {"adapt_mode": "online"}
    result = adapt(
        seq,
        predictor,
        steps=args.adapt_steps,
        seconds=args.adapt_seconds,
        seed=config.frontend.ransac_seed,
        progress=not args.no_progress,
    )
    args.adapted = getattr(args, "adapted", {})
    args.adapted[seq.name] = result
    rec = result.record
    figures = {
        "adapt_mode": "offline",
        "adapt_steps": rec.get("steps"),
        "adapt_seconds": rec.get("seconds"),
        "adapt_photometric_before": rec.get("photometric_before"),
        "adapt_photometric_after": rec.get("photometric_after"),
        "adapt_stopped": None if not rec.get("stopped") else str(rec["stopped"]),
    }
    figures.update(_adaptation_figures(seq, predictor, result.predictor, args, config))
    return result.predictor, None, figures


def _adaptation_figures(seq, before, after, args, config) -> dict:
    """The start-up check and the raw network chain before and after adaptation."""
    import numpy as np

    from ..adapt import raw_chain
    from ..data.source import evaluation_reference
    from ..data.trajectory import Trajectory
    from ..eval.report import evaluate_one
    from ..pipeline.domain import network_in_domain

    n = len(seq) if args.max_frames is None else min(len(seq), args.max_frames)
    head = [seq[i] for i in range(min(n, 17))]
    out = {}
    for tag, pred in (("before", before), ("after", after)):
        dom = network_in_domain(head, pred, config.frontend, config.domain, settle=False)  # the same pairs
        out[f"adapt_in_domain_{tag}"] = dom["in_domain"]
        out[f"adapt_depth_inlier_fraction_{tag}"] = dom["depth_inlier_fraction"]
        out[f"adapt_rot_deg_{tag}"] = dom["rot_deg"]
    ref, how, max_diff = evaluation_reference(seq)
    if ref is not None:
        if how == "frames":
            ref = Trajectory(ref.poses[:n], np.asarray(seq.times[:n], dtype=np.float64), name="reference")
        fmt = "tum" if how == "timestamps" else "kitti"
        for tag, pred in (("before", before), ("after", after)):
            raw = Trajectory(raw_chain(pred, seq, count=n), np.asarray(seq.times[:n], dtype=np.float64), name=tag)
            f = evaluate_one(ref, raw, fmt, "sim3", max_diff, "none", tag, "evo", None).figures
            out[f"adapt_raw_ate_{tag}"] = f["ate"]["rmse"]
            out[f"adapt_raw_snippet_{tag}"] = f["snippet_ate"]["mean"]
    return out


def _run_sequences(seqs, args, config, out, outputs, pipeline) -> str:

    compare = _compare_map(args.compare, [s.name for s in seqs])
    predictor = None if args.geometry_only else pipeline.load_predictor(args.checkpoint)
    _check_before_running(seqs, args, predictor, compare, outputs)

    def run_all(cfg):
        results = []
        for seq in seqs:
            run_pred, adapter, figures = _adapt(seq, predictor, args, cfg, pipeline)
            res = pipeline.run_sequence(
                seq,
                run_pred,
                cfg,
                max_frames=args.max_frames,
                progress=not args.no_progress,
                depth_source=args.depth_source,
                camera_height=args.camera_height,
                adapter=adapter,
            )
            res.stats.update(figures)
            results.append(res)
        args.not_results = [(r.sequence, r.stats["verdict_reason"]) for r in results if r.stats["verdict"] != "ok"]
        return results

    visuals = {"sequences": seqs, "predictor": predictor, "frontend": config.frontend}  # the report's images
    try:
        return _write(args, config, out, outputs, run_all, compare, visuals)
    except OSError as exc:  # a full disk, say: the staged outputs are gone, an earlier output is untouched
        raise InputError(f"writing the outputs failed ({exc.strerror or exc}); nothing was written", out) from None


def _save_adapted(folder: Path, args) -> None:
    """The adapted models: ``adapted.pt`` (``<seq>_adapted.pt`` with several sequences), loadable with --checkpoint."""
    from ..adapt import save_adapted

    adapted = getattr(args, "adapted", {})
    for name, result in adapted.items():
        save_adapted(folder / ("adapted.pt" if len(adapted) == 1 else f"{name}_adapted.pt"), result)


def _write(args, config, out, outputs, run_all, compare, visuals) -> str:
    import dataclasses

    if args.runs == 1:
        results = run_all(config)
        with StagedFolder(out, args.overwrite, own_names=RUN_OUTPUTS) as tmp:  # the whole set, or nothing
            _save_adapted(tmp, args)
            return outputs.write_outputs(tmp, results, compare, **visuals)
    from ..eval.table import write_run_table

    first = config.frontend.ransac_seed
    with StagedFolder(out, args.overwrite, own_names=RUN_OUTPUTS) as tmp:
        run_dirs, refs = [], {}
        for seed in range(first, first + args.runs):
            cfg = dataclasses.replace(config, frontend=dataclasses.replace(config.frontend, ransac_seed=seed))
            run_dirs.append(tmp / f"run-{seed}")
            results = run_all(cfg)
            outputs.write_outputs(run_dirs[-1], results, compare, **visuals)
            refs.update({r.sequence: r.ground_truth for r in results if r.ground_truth is not None})
        paths = write_run_table(tmp, run_dirs, references=refs)
        outputs.write_runs_report(tmp, run_dirs)
        return paths["table.md"].read_text().rstrip()


if __name__ == "__main__":
    sys.exit(main())
