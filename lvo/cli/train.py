"""``lvo-train``: self-supervised depth and pose training.  Thin over :func:`lvo.learn.trainer.train`.

    lvo-train --config configs/NAME.yaml [--data ROOT] [--input PATH ...] [--sequences 00-08]
              [--set section.key=value ...] [--init CKPT] [--out DIR] [--max-steps N] [--resume | --overwrite]

Overrides, applied in this order over the config file and checked like it: ``--input PATH``
(repeatable; replaces ``data.inputs``: any layout the input layer reads, so ``data.kind`` becomes
``inputs``), ``--set section.key=value`` (repeatable; the value typed by its field, e.g.
``--set optim.lr=1e-4 --set data.flip=false --set data.sequences=[00,01]``; an unknown key is
refused naming the dotted key), ``--sequences`` (KITTI odometry names: ``00-08``, ``00,02,05``
or ``seq1``).  ``--init CKPT`` fine-tunes from a model or training checkpoint's weights: its
architecture must equal the config's ``model`` section; the optimizer is fresh and the run
starts at step 0 (``train.init`` in the config does the same; refused with ``--resume``).

Data-parallel: ``torchrun --nproc_per_node=2 -m lvo.cli.train --config ...`` (gloo on CPU,
nccl on GPU).  Bad input (config, data root, checkpoint, output folder, ``--max-steps`` < 1)
gives one line ``error: FILE[:LINE]: message`` on stderr and exit status 2; a NaN/inf loss exits
with status 3 naming the step, leaving the last good checkpoint.  Ctrl-C (SIGINT) finishes the
step in progress, writes a checkpoint and exits with status 130.

A fresh run into a non-empty ``--out`` is refused unless ``--overwrite``, which replaces only an
earlier run folder (holding nothing but lvo-train's own files), and only at the new run's first
checkpoint: until then the old folder stays as it was.  ``--resume``
continues from ``OUT/checkpoint.pt``, or from ``OUT/checkpoint.prev.pt`` when the newest one is
unloadable, and repairs a truncated last line of ``OUT/log.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# On a shared CPU, spinning OpenMP threads slow every process down badly (docs/experiments.md).
# Passive waiting must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from ..errors import cli_entry


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lvo-train",
        description="Train the depth and pose networks from unlabeled "
        "video (photometric loss with window composition).",
    )
    p.add_argument("--config", required=True, type=Path, help="training config (YAML), e.g. configs/synthetic_cpu.yaml")
    p.add_argument(
        "--data",
        type=Path,
        help="data root (overrides data.root): a KITTI odometry layout "
        "(sequences/, poses/) or a KITTI raw root for data.kind kitti_raw",
    )
    p.add_argument(
        "--input",
        action="append",
        metavar="PATH",
        help="an input of any layout (KITTI odometry "
        "sequence or raw drive, TUM RGB-D, EuRoC, bag, image folder, video); repeatable; replaces "
        "data.inputs",
    )
    p.add_argument(
        "--sequences",
        nargs="+",
        metavar="NAMES",
        help="KITTI odometry sequences (replaces data.sequences): 00-08, 00,02,05 or names",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config value, e.g. optim.lr=1e-4; repeatable",
    )
    p.add_argument(
        "--init",
        type=Path,
        metavar="CKPT",
        help="start from this model or training checkpoint's "
        "weights (architecture checked against the config; fresh optimizer, step 0)",
    )
    p.add_argument("--out", type=Path, help="output folder (default runs/<config name>)")
    p.add_argument("--max-steps", type=int, help="total optimizer steps, >= 1 (overrides optim.max_steps)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/checkpoint.pt (or OUT/checkpoint.prev.pt when the newest is unloadable)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="a fresh run may replace a non-empty OUT (replaced at the new run's first checkpoint)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ..learn.config import apply_overrides, load_train_config
    from ..learn.trainer import TrainingDiverged, dist_info, train

    cfg = load_train_config(args.config)
    if args.input:
        import dataclasses

        inputs: list = [str(Path(p).resolve()) for p in args.input]  # from the working folder, not data.root
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, kind="inputs", inputs=inputs))
        cfg = apply_overrides(cfg)
    cfg = apply_overrides(cfg, args.set, args.sequences)
    if args.init is not None and args.resume:
        from ..errors import InputError

        raise InputError(
            "--init starts a fresh run from a model's weights and --resume continues this run from "
            "its own checkpoint: give one",
            "--init",
        )
    out = args.out if args.out is not None else Path("runs") / cfg.name
    try:
        summary = train(
            cfg,
            out,
            args.data,
            args.max_steps,
            args.resume,
            progress=not args.no_progress,
            overwrite=args.overwrite,
            init=args.init,
        )
    except TrainingDiverged as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    if dist_info()[0] == 0:
        print(json.dumps(summary, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
