#!/usr/bin/env python
"""End-to-end speed, memory and accuracy of ``lvo-run`` against a plain OpenCV monocular VO.

Both run on the same frames, each in a child process of its own so that peak memory is each
one's own.  Prints one JSON object::

    {"lvo": {"fps", "peak_mb", "ate_rmse", ...}, "baseline": {"fps", "peak_mb", "ate_rmse", ...},
     "fps_ratio": lvo_fps / baseline_fps, ...}

``--serial`` adds lvo without the next frame prepared ahead on a second core
(:mod:`lvo.pipeline.prefetch`) and ``prefetch_speedup``, the ratio of the two frame rates;
``--config RUN.yaml`` runs lvo with those settings (for example ``graph: {factorization: QR}``).

ATE is Sim(3)-aligned (evo); for paths over 100 m the KITTI devkit's t_err/r_err (Sim(3)-aligned)
of the optimized and the raw network trajectory are added.  Default data: a synthetic 128x416
sequence rendered here.  A KITTI-length run: ``lvo-synth /tmp/long --sequences 00 --frames 4541
--seed 7`` then ``--root /tmp/long --sequence 00``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time


def _lvo(root, sequence, checkpoint, max_frames, geometry_only, q, prefetch=True, config=None):
    from lvo import pipeline
    from lvo.eval import ate
    from lvo.eval.kitti_metric import kitti_metric

    cfg = pipeline.load_run_config(config)
    seq = pipeline.open_sequence(root, sequence, cfg)
    predictor = None if geometry_only else pipeline.load_predictor(checkpoint)
    res = pipeline.run_sequence(seq, predictor, cfg, max_frames=max_frames, progress=False, prefetch=prefetch)
    out = {"fps": res.stats["fps"], "peak_mb": pipeline.peak_memory_mb(), "frames": res.stats["frames"],
           "keyframes": res.stats["keyframes"], "frames_lost": res.stats["frames_lost"],
           "mode": res.stats["mode"]}
    if res.ground_truth is not None:
        for key, traj in (("", res.optimized), ("raw_", res.raw)):
            if traj is None:
                continue
            out[f"{key}ate_rmse"] = ate(res.ground_truth, traj, align="sim3")["rmse"]
            if res.ground_truth.path_lengths()[-1] > 100.0:  # the devkit's shortest segment
                m = kitti_metric(res.ground_truth, traj, align="sim3")
                out[f"{key}t_err_percent"] = m["t_err_percent"]
                out[f"{key}r_err_deg_per_100m"] = m["r_err_deg_per_100m"]
    q.put(out)


def _baseline(root, sequence, max_frames, q):
    from lvo.baselines import opencv_mono_vo
    from lvo.data.kitti import KittiOdometrySequence
    from lvo.data.trajectory import Trajectory
    from lvo.eval import ate
    from lvo.pipeline import peak_memory_mb

    seq = KittiOdometrySequence(root, sequence, load_depth=False)
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    t0 = time.perf_counter()
    traj, stats = opencv_mono_vo(seq[i] for i in range(n))
    secs = time.perf_counter() - t0
    out = {"fps": n / secs, "peak_mb": peak_memory_mb(), "frames": n, "failures": stats["failures"]}
    if seq.ground_truth is not None:
        gt = Trajectory(seq.ground_truth.poses[:n], seq.ground_truth.timestamps[:n])
        out["ate_rmse"] = ate(gt, traj, align="sim3")["rmse"]
    q.put(out)


def _in_child(target, *args, **kwargs):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, q), kwargs=kwargs)
    p.start()
    while True:
        try:
            return q.get(timeout=5)
        except Exception:
            if not p.is_alive():
                raise SystemExit(f"{target.__name__} failed in its child process (exit code {p.exitcode})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", help="KITTI-layout root (default: render a synthetic sequence)")
    ap.add_argument("--sequence", default="09")
    ap.add_argument("--frames", type=int, default=300, help="frames to render for the default data")
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--checkpoint")
    ap.add_argument("--geometry-only", action="store_true")
    ap.add_argument("--config", help="an lvo-run config file (default: the shipped defaults)")
    ap.add_argument("--serial", action="store_true",
                    help="also run lvo without preparing the next frame ahead (lvo.pipeline.prefetch): "
                         "'serial' and 'prefetch_speedup' in the output")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="lvo-bench-run-") as tmp:
        root = args.root
        if root is None:
            from lvo.data.synthetic import write_synthetic_dataset

            root = tmp
            write_synthetic_dataset(tmp, [int(args.sequence)], frames=args.frames, height=128, width=416,
                                    texture="normal", lighting="normal", seed=0, progress=False)
        lvo = _in_child(_lvo, root, args.sequence, args.checkpoint, args.max_frames, args.geometry_only,
                        config=args.config)
        serial = (_in_child(_lvo, root, args.sequence, args.checkpoint, args.max_frames, args.geometry_only,
                            prefetch=False, config=args.config) if args.serial else None)
        base = _in_child(_baseline, root, args.sequence, args.max_frames)
    result = {"lvo": lvo, "baseline": base, "fps_ratio": lvo["fps"] / base["fps"],
              "data": {"root": args.root or "synthetic", "sequence": args.sequence,
                       "resolution": "128x416" if args.root is None else "native"}}
    if serial is not None:
        result["serial"] = serial
        result["prefetch_speedup"] = lvo["fps"] / serial["fps"]
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
