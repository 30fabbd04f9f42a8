#!/usr/bin/env python
"""Re-make the shipped demo model ``lvo/models/demo.pt`` from scratch.

    python tools/make_demo_model.py [--work runs/demo] [--config configs/synthetic_cpu.yaml]
           [--frames 600] [--seed 0] [--max-steps N] [--resume] [--no-install]

1. Render synthetic sequences 00-10 (``write_synthetic_dataset``, 128x416, ``--frames`` frames
   each, world ``--seed``) into ``WORK/data`` unless they are already there.
2. Train ``--config`` on sequences 00-08 into ``WORK/train`` (``--resume`` continues an
   interrupted run from its checkpoint).
3. Evaluate on the held-out sequences 09 and 10 (never trained on): depth with the Eigen protocol
   and per-image median scaling over every ``--depth-step``-th frame; the 5-frame snippet ATE
   of the pose network over every ``--snippet-step``-th snippet, next to the mean-odometry
   baseline (the mean motion of the training sequences 00-08, chained).
4. Write ``WORK/eval.json`` and, unless ``--no-install``, copy the inference checkpoint
   (architecture, input size and weights only) to ``lvo/models/demo.pt`` when it is at most
   10 MB and meets the targets (abs_rel <= 0.15 on 09 and 10, snippet ATE below the baseline);
   otherwise exit with status 1 and leave the shipped model alone.

Training is deterministic for a given config, seed and data (the batches are a function of
the step), so a re-run reproduces the model up to floating-point differences between machines.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: see lvo/cli/train.py

REPO = Path(__file__).resolve().parent.parent
ABS_REL_TARGET = 0.15
MAX_BYTES = 10 * 2 ** 20


def dataset_complete(root: Path, names: list[str], frames: int) -> bool:
    for n in names:
        folder = root / "sequences" / n
        if not (folder / "times.txt").is_file() or not (root / "poses" / f"{n}.txt").is_file():
            return False
        if len(list((folder / "image_2").glob("*.png"))) != frames or \
                len(list((folder / "depth").glob("*.png"))) != frames:
            return False
    return True


def evaluate(model_path: Path, data: Path, train_names: list[str], depth_step: int, snippet_step: int) -> dict:
    from lvo.data.kitti import KittiOdometrySequence
    from lvo.eval.snippet import mean_motion
    from lvo.learn.validate import evaluate_depth, evaluate_snippets
    from lvo.nets.inference import NetworkPredictor

    pred = NetworkPredictor.from_checkpoint(model_path)
    motion = mean_motion([KittiOdometrySequence(data, n).ground_truth for n in train_names])
    out = {}
    for name in ("09", "10"):
        seq = KittiOdometrySequence(data, name)
        dm = evaluate_depth(pred, seq, list(range(0, len(seq), depth_step)))
        sm = evaluate_snippets(pred, seq, list(range(0, len(seq) - 4, snippet_step)), motion)
        out[name] = {"depth": dm, "snippet_ate": sm["net"], "snippet_ate_mean_odometry": sm["mean_odometry"]}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description="Render the synthetic world, train the demo model, evaluate it on "
                                            "synthetic 09/10 and install it as lvo/models/demo.pt.")
    p.add_argument("--work", type=Path, default=REPO / "runs" / "demo")
    p.add_argument("--config", type=Path, default=REPO / "configs" / "synthetic_cpu.yaml")
    p.add_argument("--frames", type=int, default=600, help="frames per synthetic sequence (default 600)")
    p.add_argument("--seed", type=int, default=0, help="synthetic world seed (default 0)")
    p.add_argument("--max-steps", type=int, default=None, help="override optim.max_steps")
    p.add_argument("--resume", action="store_true", help="continue WORK/train from its checkpoint")
    p.add_argument("--depth-step", type=int, default=5, help="evaluate depth on every k-th frame (default 5)")
    p.add_argument("--snippet-step", type=int, default=2, help="evaluate every k-th snippet (default 2)")
    p.add_argument("--no-install", action="store_true", help="do not copy the model to lvo/models/demo.pt")
    p.add_argument("--eval-only", action="store_true", help="evaluate WORK/train/model.pt (no rendering/training)")
    a = p.parse_args()

    from lvo.data.synthetic import write_synthetic_dataset
    from lvo.errors import InputError
    from lvo.fileio import atomic_write_bytes, atomic_write_text
    from lvo.learn.config import load_train_config
    from lvo.learn.trainer import MODEL_NAME, train

    try:
        cfg = load_train_config(a.config)
        data = a.work / "data"
        all_names = [f"{i:02d}" for i in range(11)]
        train_dir = a.work / "train"
        timing = {}
        if not a.eval_only:
            if not dataset_complete(data, all_names, a.frames):
                t0 = time.perf_counter()
                write_synthetic_dataset(data, list(range(11)), a.frames, 128, 416, seed=a.seed, overwrite=True)
                timing["render_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            summary = train(cfg, train_dir, data, a.max_steps, resume=a.resume)
            timing["train_s"] = time.perf_counter() - t0
            timing["steps"] = summary["step"]
        model = train_dir / MODEL_NAME
        if not model.is_file():
            raise InputError("no trained model (run without --eval-only first)", model)
        t0 = time.perf_counter()
        res = evaluate(model, data, list(cfg.data.sequences), a.depth_step, a.snippet_step)
        timing["eval_s"] = time.perf_counter() - t0
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    size = model.stat().st_size
    ok_depth = all(res[n]["depth"]["abs_rel"] <= ABS_REL_TARGET for n in ("09", "10"))
    ok_pose = all(res[n]["snippet_ate"]["mean"] < res[n]["snippet_ate_mean_odometry"]["mean"] for n in ("09", "10"))
    report = {"config": str(a.config), "frames_per_sequence": a.frames, "world_seed": a.seed, "timing": timing,
              "model_bytes": size, "targets": {"abs_rel_le_0.15": ok_depth, "snippet_ate_below_mean_odometry": ok_pose,
                                               "size_le_10MB": size <= MAX_BYTES}, "results": res}
    previous = a.work / "eval.json"
    if a.eval_only and previous.is_file():
        old = json.loads(previous.read_text()).get("timing", {})
        report["timing"] = {**old, **timing}
    atomic_write_text(a.work / "eval.json", json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    if not (ok_depth and ok_pose and size <= MAX_BYTES):
        print("error: the model misses a target; lvo/models/demo.pt left unchanged", file=sys.stderr)
        return 1
    if not a.no_install:
        atomic_write_bytes(REPO / "lvo" / "models" / "demo.pt", model.read_bytes())
        print(f"installed {REPO / 'lvo' / 'models' / 'demo.pt'} ({size} bytes)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
