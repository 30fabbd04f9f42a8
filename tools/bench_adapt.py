#!/usr/bin/env python
"""Test-time adaptation benchmark: the networks before and after adapting on each sequence; prints JSON.

    python tools/bench_adapt.py [--only seq1 tum 09 10] [--steps N | --seconds S] [--seed 0]
                                [--frames 400] [--depth-frames 40] [--no-online] [--online-steps 1]
                                [--no-pipeline] [--set KEY=JSON ...]

Sequences: the real samples in ``../shared/data`` (kitti_mini ``seq1``; ``tum``: tum_mini
freiburg1_rpy, opened with its Kinect depth) and the synthetic world's 09 and 10 (rendered here,
128x416, ``--frames`` frames, seed 0).  For each, with the shipped demo model before and after
:func:`lvo.adapt.adapt` (``--steps``/``--seconds``, default :data:`lvo.adapt.DEFAULT_STEPS`):

* ``raw_ate``: Sim(3) ATE (RMSE, m) of the raw network chain (:func:`lvo.adapt.raw.raw_chain`,
  the chaining of :class:`lvo.pipeline.networks.PoseWindows`); TUM by timestamps against the
  motion-capture stream (``max_diff`` 0.02 s), the others frame by frame;
* ``raw_snippet``: the 5-frame snippet ATE (mean) of the same chain;
* ``depth_abs_rel``: Eigen-protocol abs_rel with per-image median scaling on ``--depth-frames``
  evenly spaced frames where the layout has ground-truth depth (synthetic: KITTI protocol, cap
  80 m, Garg crop; TUM: Kinect depth, cap 10 m, no crop), else None;
* ``adapt_s`` (optimizer steps), ``read_s`` (reading the windows), ``steps``, the photometric loss
  before/after and whether the guard rails stopped it.

``pipeline`` (unless ``--no-pipeline``): :func:`lvo.pipeline.run_sequence` with the networks
before and after adapting: the mode the start-up domain check chose (and its figures), the
optimized trajectory's Sim(3) ATE and frames/s.

``online`` (seq1 and 09 unless ``--no-online``): the same networks adapted online by
:class:`lvo.adapt.OnlineAdapter` in a plain loop over the frames (observe the frame, predict the
window ending on it, ``step_budget(--online-steps)`` between frames), against the offline
pre-pass followed by the same loop without adaptation: raw ATE/snippet as the loop predicted
them, the ATE of the online networks' final weights over the whole sequence, and frames/s
(offline: frames over pre-pass plus loop).  Also the adapter in its own thread.

``machine``: the load average before and after and the core count: timings are wall-clock on a
shared machine, compare only figures measured in the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared" / "data"
if not SHARED.is_dir():  # a worktree beside /work/main
    SHARED = Path("/work/shared/data")


def _evenly(n: int, k: int) -> list[int]:
    import numpy as np

    return sorted(set(np.linspace(0, n - 1, min(n, k)).round().astype(int).tolist()))


def evaluate(pred, seq, spec: dict, depth_frames: int, poses=None) -> dict:
    """raw_ate, raw_snippet (and depth_abs_rel where there is ground-truth depth) of ``pred`` on ``seq``."""
    import numpy as np

    from lvo.adapt.raw import raw_chain
    from lvo.data.trajectory import Trajectory
    from lvo.eval import ate, depth_metrics, snippet_ate

    P = raw_chain(pred, seq) if poses is None else poses
    est = Trajectory(P, np.asarray(seq.times, float), name="raw")
    gt = spec["gt"]
    a = ate(gt, est, fmt=spec["fmt"], max_diff=spec["max_diff"])
    s = snippet_ate(gt, est, fmt=spec["fmt"], max_diff=spec["max_diff"])
    out = {"raw_ate": a["rmse"], "raw_snippet": s["mean"], "depth_abs_rel": None}
    if spec["depth"] is not None:
        cap, crop = spec["depth"]
        frames = [i for i in _evenly(len(seq), depth_frames) if seq.depth(i) is not None]
        gts = [seq.depth(i) for i in frames]
        preds = [pred.predict_depth(seq[i].image[None])[0] for i in frames]
        out["depth_abs_rel"] = depth_metrics(gts, preds, max_depth=cap, crop=crop)["abs_rel"]
    return out


def open_sequences(names: list[str], frames: int, tmp: Path) -> dict:
    from lvo.data.source import open_input
    from lvo.data.synthetic import write_synthetic_dataset

    out = {}
    for name in names:
        if name == "seq1":
            seq = open_input(SHARED / "kitti_mini" / "sequences" / "seq1")
            out[name] = (seq, {"gt": seq.ground_truth, "fmt": "kitti", "max_diff": 0.01, "depth": None})
        elif name == "tum":
            seq = open_input(SHARED / "tum_mini" / "rgbd_dataset_freiburg1_rpy", depth=True)
            out[name] = (seq, {"gt": seq.ground_truth_raw, "fmt": "tum", "max_diff": 0.02, "depth": (10.0, False)})
        elif name in ("09", "10"):
            root = tmp / f"synth_{name}"  # one dataset folder per sequence: a written folder is not written into
            if not (root / "sequences" / name).is_dir():
                write_synthetic_dataset(root, [int(name)], frames=frames, height=128, width=416, texture="normal",
                                        lighting="normal", seed=0, progress=False)
            seq = open_input(root / "sequences" / name, depth=True)
            out[name] = (seq, {"gt": seq.ground_truth, "fmt": "kitti", "max_diff": 0.01, "depth": (80.0, True)})
        else:
            raise SystemExit(f"unknown sequence {name!r} (seq1, tum, 09, 10)")
    return out


def run_loop(pred, seq, adapter=None, steps_between: int = 0):
    """Frames through the pose network one at a time (as a run feeds it), optionally adapting
    between frames; returns (raw poses (N, 4, 4), seconds)."""
    import numpy as np

    from lvo.geometry import se3

    n = pred.n_frames
    buf: deque = deque(maxlen=n)
    adj: dict = {}
    t0 = time.perf_counter()
    for t in range(len(seq)):
        frame = seq[t]
        x = pred.prepare_images(frame.image[None])[0]
        if adapter is not None:
            adapter.observe(frame, prepared=x)
        buf.append(x)
        if len(buf) == n:
            T = pred.predict_poses_prepared(list(buf))
            if np.all(np.isfinite(T)):
                for k in range(n - 1):
                    adj.setdefault(t - n + 1 + k, T[k])
        if adapter is not None and steps_between:
            adapter.step_budget(steps=steps_between)
    seconds = time.perf_counter() - t0
    return se3.chain(np.array([adj.get(i, np.eye(4)) for i in range(len(seq) - 1)])), seconds


def online_vs_offline(seq, spec, offline_result, offline_s: float, args) -> dict:
    from lvo.adapt import OnlineAdapter
    from lvo.nets.inference import NetworkPredictor

    N = len(seq)
    plain = NetworkPredictor.from_checkpoint(None, threads=0)
    P, loop_s = run_loop(offline_result.predictor, seq)
    offline = {**evaluate(offline_result.predictor, seq, {**spec, "depth": None}, 0, poses=P),
               "fps": N / (offline_s + loop_s), "fps_loop_only": N / loop_s}
    _, plain_s = run_loop(plain, seq)
    res = {"offline": offline, "no_adaptation_fps": N / plain_s}
    for mode in ("between_frames", "thread"):
        pred = NetworkPredictor.from_checkpoint(None, threads=0)
        adapter = OnlineAdapter(pred, {"lr": args.online_lr} if args.online_lr else None, seed=args.seed,
                                buffer_windows=args.buffer_windows)
        if mode == "thread":
            adapter.start()
            P, s = run_loop(pred, seq, adapter, 0)
            adapter.stop()
        else:
            P, s = run_loop(pred, seq, adapter, args.online_steps)
        fig = evaluate(pred, seq, {**spec, "depth": None}, 0, poses=P)
        final = evaluate(pred, seq, {**spec, "depth": None}, 0)
        res[mode] = {**fig, "fps": N / s, "steps": adapter.record["steps"],
                     "final_weights_raw_ate": final["raw_ate"], "final_weights_raw_snippet": final["raw_snippet"],
                     "stopped": adapter.stopped}
    if not args.no_pipeline:
        for mode in ("between_frames", "thread"):
            res[f"pipeline_{mode}"] = pipeline_online(seq, spec, mode, args)
    return res


def pipeline_online(seq, spec, mode: str, args) -> dict:
    """The full pipeline with online adaptation wired in by hand (observe each frame, then push it;
    ``between_frames``: ``--online-steps`` steps before each push; ``thread``: the adapter's thread)."""
    from lvo.adapt import OnlineAdapter
    from lvo.eval import ate
    from lvo.nets.inference import NetworkPredictor
    from lvo.pipeline import Pipeline

    pred = NetworkPredictor.from_checkpoint(None, threads=0)
    adapter = OnlineAdapter(pred, {"lr": args.online_lr} if args.online_lr else None, seed=args.seed,
                            buffer_windows=args.buffer_windows)
    pipe = Pipeline(pred, name=str(seq.name))
    t0 = time.perf_counter()
    if mode == "thread":
        adapter.start()
    for t in range(len(seq)):
        frame = seq[t]
        adapter.observe(frame)
        if mode == "between_frames":
            adapter.step_budget(steps=args.online_steps)
        pipe.push(frame)
    adapter.stop()
    r = pipe.finish(spec["gt"], "timestamps" if spec["fmt"] == "tum" else "frames", spec["max_diff"])
    seconds = time.perf_counter() - t0
    out = {"mode": r.stats["mode"], "fps": len(seq) / seconds, "steps": adapter.record["steps"],
           "domain_check": r.stats["domain_check"], "stopped": adapter.stopped}
    for key, traj in (("optimized_ate", r.optimized), ("raw_ate", r.raw)):
        out[key] = ate(spec["gt"], traj, fmt=spec["fmt"], max_diff=spec["max_diff"])["rmse"] if traj is not None \
            else None
    return out


def pipeline_run(pred, seq, spec) -> dict:
    """The full pipeline with ``pred``: mode, domain check, optimized and raw ATE, frames/s."""
    from lvo.eval import ate
    from lvo.pipeline import run_sequence

    r = run_sequence(seq, pred, progress=False)
    fig = {"mode": r.stats["mode"], "verdict": r.stats["verdict"], "fps": r.stats["fps"],
           "domain_check": r.stats["domain_check"]}
    for key, traj in (("optimized_ate", r.optimized), ("raw_ate", r.raw)):
        fig[key] = ate(spec["gt"], traj, fmt=spec["fmt"], max_diff=spec["max_diff"])["rmse"] if traj is not None \
            else None
    return fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=["seq1", "tum", "09", "10"])
    ap.add_argument("--steps", type=int)
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=400, help="synthetic frames per sequence")
    ap.add_argument("--depth-frames", type=int, default=40)
    ap.add_argument("--no-online", action="store_true")
    ap.add_argument("--no-pipeline", action="store_true", help="no full-pipeline runs before/after")
    ap.add_argument("--online-steps", type=int, default=1, help="optimizer steps between two frames")
    ap.add_argument("--online-lr", type=float, help="online learning rate (default: the adaptation default)")
    ap.add_argument("--buffer-windows", type=int, default=64)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON", help="adaptation settings, e.g. lr=1e-3")
    ap.add_argument("--synth-root", type=Path, help="rendered synthetic dataset to reuse (else a temporary one)")
    args = ap.parse_args(argv)

    import torch

    from lvo.adapt import adapt
    from lvo.nets.inference import NetworkPredictor

    torch.set_num_threads(1)
    config = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    out: dict = {"machine": {"nproc": os.cpu_count(), "load_before": os.getloadavg()}}
    with tempfile.TemporaryDirectory(prefix="bench_adapt_") as tmp:
        tmp_path = args.synth_root.parent if args.synth_root is not None else Path(tmp)
        if args.synth_root is not None and args.synth_root.name != "synth":
            raise SystemExit("--synth-root must be a folder named synth (as this script renders it)")
        seqs = open_sequences(args.only, args.frames, tmp_path)
        for name, (seq, spec) in seqs.items():
            pred = NetworkPredictor.from_checkpoint(None, threads=0)
            before = evaluate(pred, seq, spec, args.depth_frames)
            t0 = time.perf_counter()
            res = adapt(seq, pred, steps=args.steps, seconds=args.seconds, seed=args.seed, progress=False,
                        config=config)
            total_s = time.perf_counter() - t0
            after = evaluate(res.predictor, seq, spec, args.depth_frames)
            r = res.record
            row = {"before": before, "after": after, "adapt_s": r["seconds"], "read_s": r["read_seconds"],
                   "total_s": total_s, "steps": r["steps"], "photometric_before": r["photometric_before"],
                   "photometric_after": r["photometric_after"], "windows": r["windows"], "frames": len(seq),
                   "stopped": r["stopped"]}
            if not args.no_pipeline:
                row["pipeline"] = {"before": pipeline_run(pred, seq, spec),
                                   "after": pipeline_run(res.predictor, seq, spec)}
            if not args.no_online and name in ("seq1", "09"):
                row["online"] = online_vs_offline(seq, spec, res, total_s, args)
            out[name] = row
            print(f"{name}: {json.dumps(row)}", file=sys.stderr, flush=True)
    out["machine"]["load_after"] = os.getloadavg()
    out["settings"] = {"steps": args.steps, "seconds": args.seconds, "seed": args.seed, "set": config}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
