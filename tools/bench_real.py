#!/usr/bin/env python
"""The fusion against its own inputs on every real sample and the synthetic world; prints JSON.

    python tools/bench_real.py [--only seq1 tum 09 10] [--frames 400] [--no-adapt | --adapt-only]
                               [--adapt-steps N] [--adapted-dir DIR] [--config RUN.yaml] [--out FILE]

Sequences: kitti_mini ``seq1`` at its full resolution (1226x370), tum_mini freiburg1_rpy
(``tum``, 300 frames, evaluated by timestamps against the motion-capture stream, max_diff
0.02 s) and the synthetic world's 09 and 10 (``--frames`` frames, 128x416, seed 0, rendered
into a temporary folder).  For each, with the shipped demo model and then (unless
``--no-adapt``) with the model adapted offline on the sequence (:func:`lvo.adapt.adapt`, as
``lvo-run --adapt`` does):

* ``optimized``: ``lvo-run``'s fused trajectory (:func:`lvo.pipeline.run_sequence`);
* ``raw``: the raw network chain of the same run;
* ``geometry_only``: the pipeline without networks (ORB initialization, PnP, reprojection factors);
* ``baseline``: the plain OpenCV ORB + essential-matrix VO (:func:`lvo.baselines.opencv_mono_vo`);

each as ``{"ate": Sim(3) ATE RMSE (m), "snippet": 5-frame snippet ATE (mean)}``.  Also
``frames_unestimated`` (frames whose pose neither the front end nor a network factor gave),
``mode`` and ``verdict``, ``fps`` (the pipeline end to end, networks included, frames read
before the clock starts) and ``baseline_fps`` measured beside it in the same process (with
``--repeat N`` the medians of N runs of each, alternated: ``fps_runs``, ``baseline_fps_runs``), and
``checks``: the issue's done-when comparisons.  With ``--seeds N`` the pipeline also runs with
``frontend.ransac_seed`` 1..N-1 (``optimized_seeds``: every run's ATE and snippet ATE, their
medians): a single run's figure moves by tens of per cent with the seed.  ``--adapted-dir`` keeps the adapted models
(``<seq>.pt``) and reuses them when present.  ``machine`` gives the load average: frames/s are
wall-clock on a shared machine; compare only figures from the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared" / "data"
if not SHARED.is_dir():  # a worktree beside /work/main
    SHARED = Path("/work/shared/data")


class _Frames:
    """A sequence with its frames read once, so the clock measures the pipeline and not the disk."""

    def __init__(self, seq):
        self.seq = seq
        self.frames = [seq[i] for i in range(len(seq))]
        self.name = seq.name
        self.dir = getattr(seq, "dir", None)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def __getattr__(self, key):
        return getattr(self.seq, key)


def open_sequences(names: list[str], frames: int, tmp: Path) -> dict:
    from lvo.data.source import open_input
    from lvo.data.synthetic import write_synthetic_dataset

    out = {}
    for name in names:
        if name == "seq1":
            seq = open_input(SHARED / "kitti_mini" / "sequences" / "seq1")
            spec = {"gt": seq.ground_truth, "fmt": "kitti", "max_diff": 0.01, "evaluation": "frames"}
        elif name == "tum":
            seq = open_input(SHARED / "tum_mini" / "rgbd_dataset_freiburg1_rpy")
            spec = {"gt": seq.ground_truth_raw, "fmt": "tum", "max_diff": 0.02, "evaluation": "timestamps"}
        elif name in ("09", "10"):
            root = tmp / f"synth_{name}"
            if not (root / "sequences" / name).is_dir():
                write_synthetic_dataset(root, [int(name)], frames=frames, height=128, width=416, texture="normal",
                                        lighting="normal", seed=0, progress=False)
            seq = open_input(root / "sequences" / name)
            spec = {"gt": seq.ground_truth, "fmt": "kitti", "max_diff": 0.01, "evaluation": "frames"}
        else:
            raise SystemExit(f"unknown sequence {name!r} (seq1, tum, 09, 10)")
        out[name] = (_Frames(seq), spec)
    return out


def figures(spec: dict, traj) -> dict | None:
    from lvo.eval import ate, snippet_ate

    if traj is None:
        return None
    a = ate(spec["gt"], traj, fmt=spec["fmt"], max_diff=spec["max_diff"])
    s = snippet_ate(spec["gt"], traj, fmt=spec["fmt"], max_diff=spec["max_diff"])
    return {"ate": a["rmse"], "snippet": s["mean"]}


def with_seed(config, seed: int):
    import dataclasses

    return dataclasses.replace(config, frontend=dataclasses.replace(config.frontend, ransac_seed=seed))


def seeded(seq, spec, predictor, config, seeds: int) -> dict | None:
    """The optimized trajectory's figures over RANSAC seeds 1..seeds-1 beside seed 0's (the run-to-run
    spread: one run's figure moves by tens of per cent with the seed)."""
    from lvo.pipeline import run_sequence

    if seeds <= 1:
        return None
    rows = [figures(spec, run_sequence(seq, predictor, with_seed(config, k), progress=False).optimized)
            for k in range(1, seeds)]
    return {"seeds": seeds, "ate_runs": [r["ate"] for r in rows], "snippet_runs": [r["snippet"] for r in rows]}


def bench_one(seq, spec, predictor, config, geometry_only: dict | None, seeds: int = 1, repeat: int = 1) -> dict:
    import numpy as np

    from lvo.baselines import opencv_mono_vo
    from lvo.pipeline import run_sequence

    fps_runs, baseline_fps_runs = [], []
    for k in range(max(1, repeat)):  # lvo and the baseline alternated; the same trajectories every time
        run = run_sequence(seq, predictor, config, progress=False)
        if k == 0:
            r = run
        elif not np.array_equal(run.optimized.poses, r.optimized.poses):
            raise SystemExit(f"{spec.get('name', 'sequence')}: a repeated run gave another trajectory")
        fps_runs.append(run.stats["fps"])
        t0 = time.perf_counter()
        base, _ = opencv_mono_vo(seq.frames)
        baseline_fps_runs.append(len(seq) / (time.perf_counter() - t0))
    fps, baseline_fps = float(np.median(fps_runs)), float(np.median(baseline_fps_runs))
    if geometry_only is None:
        geometry_only = figures(spec, run_sequence(seq, None, config, progress=False).optimized)
    st = r.stats
    opt = figures(spec, r.optimized)
    spread = seeded(seq, spec, predictor, config, seeds)
    if spread is not None:
        spread["ate_runs"].insert(0, opt["ate"])
        spread["snippet_runs"].insert(0, opt["snippet"])
        spread["ate_median"] = float(np.median(spread["ate_runs"]))
        spread["snippet_median"] = float(np.median(spread["snippet_runs"]))
    return {
        "optimized": opt,
        "optimized_seeds": spread,
        "raw": figures(spec, r.raw),
        "geometry_only": geometry_only,
        "baseline": figures(spec, base),
        "frames_unestimated": st.get("frames_unestimated", st.get("frames_interpolated")),
        "mode": st["mode"],
        "verdict": st["verdict"],
        "keyframes": st["keyframes"],
        "fps": fps,
        "baseline_fps": baseline_fps,
        "fps_runs": fps_runs,
        "baseline_fps_runs": baseline_fps_runs,
        "peak_mb": st["peak_mb"],
    }


def checks(row: dict) -> dict:
    """The done-when comparisons of one row."""
    opt, raw, geo, base = row["optimized"], row["raw"], row["geometry_only"], row["baseline"]
    inputs = [x["ate"] for x in (raw, geo) if x is not None]
    return {
        "ate_at_most_best_input": opt["ate"] <= min(inputs) if inputs else None,
        "ate_at_most_baseline": opt["ate"] <= base["ate"],
        "snippet_at_most_raw": None if raw is None else opt["snippet"] <= raw["snippet"],
        "all_frames_estimated": row["frames_unestimated"] == 0,
    }


def adapted_predictor(seq, name: str, args):
    from lvo.adapt import adapt, save_adapted
    from lvo.pipeline import load_predictor

    if args.adapted_dir is not None:
        path = Path(args.adapted_dir) / f"{name}.pt"
        if path.is_file():
            return load_predictor(path), None
    t0 = time.perf_counter()
    result = adapt(seq, load_predictor(None), steps=args.adapt_steps, seed=0, progress=False)
    seconds = time.perf_counter() - t0
    if args.adapted_dir is not None:
        Path(args.adapted_dir).mkdir(parents=True, exist_ok=True)
        save_adapted(Path(args.adapted_dir) / f"{name}.pt", result)
    return result.predictor, seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", default=["seq1", "tum", "09", "10"])
    p.add_argument("--frames", type=int, default=400, help="synthetic frames")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--no-adapt", action="store_true", help="only the shipped model")
    g.add_argument("--adapt-only", action="store_true", help="only the adapted model")
    p.add_argument("--adapt-steps", type=int, default=None)
    p.add_argument("--adapted-dir", type=Path, default=None, help="keep and reuse the adapted models here")
    p.add_argument("--config", type=Path, default=None, help="an lvo-run config file")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    p.add_argument("--repeat", type=int, default=1,
                   help="time lvo and the baseline N times, alternated: fps and baseline_fps are the medians "
                        "(the first run of a process also pays torch's first calls)")
    p.add_argument("--seeds", type=int, default=1,
                   help="also run the pipeline with RANSAC seeds 1..N-1: optimized_seeds holds every run's figures")
    args = p.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from lvo.pipeline import load_predictor, load_run_config

    config = load_run_config(args.config)
    load0 = os.getloadavg()
    out: dict = {"without_adapt": {}, "with_adapt": {}}
    with tempfile.TemporaryDirectory() as tmp:
        seqs = open_sequences(args.only, args.frames, Path(tmp))
        for name, (seq, spec) in seqs.items():
            geo = None
            if not args.adapt_only:
                row = bench_one(seq, spec, load_predictor(None), config, None, args.seeds, args.repeat)
                row["checks"] = checks(row)
                out["without_adapt"][name] = row
                geo = row["geometry_only"]
                print(f"{name}: {json.dumps(row)}", file=sys.stderr)
            if not args.no_adapt:
                pred, adapt_s = adapted_predictor(seq, name, args)
                row = bench_one(seq, spec, pred, config, geo, args.seeds, args.repeat)
                row["adapt_s"] = adapt_s
                row["checks"] = checks(row)
                out["with_adapt"][name] = row
                print(f"{name} adapted: {json.dumps(row)}", file=sys.stderr)
    out["machine"] = {"cores": os.cpu_count(), "load_before": load0, "load_after": os.getloadavg()}
    text = json.dumps(out, indent=2)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
