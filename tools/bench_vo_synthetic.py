#!/usr/bin/env python
"""The fused trajectory against the raw network and the geometry alone, on synthetic 09 and 10.

Renders the held-out synthetic sequences (seed 0, 128x416), runs ``lvo-run``'s pipeline with
the demo model (or ``--checkpoint``) and without networks (geometry only: ORB initialization,
PnP, reprojection factors), and prints one JSON object per sequence with full-trajectory ATE
(Sim(3)-aligned, evo), snippet ATE and KITTI t_err/r_err (after Sim(3) alignment) of the raw chained network poses, the
optimized trajectory and the geometry-only run, plus frames/s.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--sequences", default="09,10")
    ap.add_argument("--root", help="use sequences already rendered here")
    ap.add_argument("--camera-height", type=float, default=1.65,
                    help="also a metric run with the ground-plane scale (0: none)")
    args = ap.parse_args(argv)

    from lvo import pipeline
    from lvo.data.synthetic import parse_sequences, sequence_name, write_synthetic_dataset
    from lvo.eval import ate, report

    cfg = pipeline.load_run_config()
    predictor = pipeline.load_predictor(args.checkpoint)
    seqs = [sequence_name(i) for i in parse_sequences(args.sequences)]
    out = {}
    with tempfile.TemporaryDirectory(prefix="lvo-bench-vo-") as tmp:
        root = args.root or tmp
        if args.root is None:
            write_synthetic_dataset(tmp, parse_sequences(args.sequences), frames=args.frames, height=128, width=416,
                                    texture="normal", lighting="normal", seed=0, progress=False)
        for name in seqs:
            seq = pipeline.open_sequence(root, name, cfg)
            full = pipeline.run_sequence(seq, predictor, cfg, progress=False)
            geo = pipeline.run_sequence(seq, None, cfg, progress=False)
            figs = report.evaluate(full.ground_truth, {"raw": full.raw, "optimized": full.optimized,
                                                       "geometry_only": geo.optimized}, kitti_align="sim3")
            out[name] = {
                k: {"ate_rmse": v["ate"]["rmse"], "snippet_ate_mean": v["snippet_ate"]["mean"],
                    "snippet_ate_std": v["snippet_ate"]["std"], "t_err_percent": v["kitti"]["t_err_percent"],
                    "r_err_deg_per_100m": v["kitti"]["r_err_deg_per_100m"]} for k, v in figs.items()}
            out[name]["frames"] = len(seq)
            out[name]["path_length_m"] = float(full.ground_truth.path_lengths()[-1])
            out[name]["fps"] = {"lvo": full.stats["fps"], "geometry_only": geo.stats["fps"]}
            out[name]["mode"] = full.stats["mode"]
            out[name]["keyframes"] = full.stats["keyframes"]
            out[name]["frames_lost"] = {"lvo": full.stats["frames_lost"], "geometry_only": geo.stats["frames_lost"]}
            if args.camera_height:
                # metric scale from the ground plane (the synthetic camera rides 1.65 m above the road)
                met = pipeline.run_sequence(seq, predictor, cfg, progress=False, camera_height=args.camera_height)
                a_sim = ate(met.ground_truth, met.optimized, align="sim3")
                a_se3 = ate(met.ground_truth, met.optimized, align="se3")
                out[name]["metric"] = {"camera_height_m": args.camera_height,
                                       "scale_error_percent": 100.0 * (1.0 / a_sim["scale"] - 1.0),
                                       "ate_se3": a_se3["rmse"], "ate_sim3": a_sim["rmse"],
                                       "metric_scale": met.stats["metric_scale"],
                                       "metric_keyframes": met.stats["metric_keyframes"],
                                       "keyframes": met.stats["keyframes"]}
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
