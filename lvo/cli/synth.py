"""``lvo-synth``: render the synthetic street world into a KITTI-odometry-style dataset.

    lvo-synth OUT --sequences 00-10 --frames 200 --height 128 --width 416 \\
              --texture normal|weak --lighting normal|strong --seed 0 [--overwrite]

All arguments (sizes bounded, see :data:`lvo.data.synthetic.MAX_SIDE`) and OUT are validated
before anything is rendered; bad input exits with status 2 and one line.  A non-empty OUT is
refused unless ``--overwrite``, which replaces only an earlier dataset (a folder holding just
``sequences/`` and ``poses/``).  The dataset is written into a hidden staging folder beside OUT
and moved into place when complete: OUT is never partial or mixed, and with ``--overwrite`` the
old dataset is replaced only once the new one is complete.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..data.synthetic import (
    DATASET_NAMES,
    LIGHTINGS,
    TEXTURES,
    parse_sequences,
    validate_options,
    write_synthetic_dataset,
)
from ..errors import cli_entry
from ..outdir import check_output_folder


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="lvo-synth",
        description="Render synthetic KITTI-like street sequences (colour, gray, exact depth, poses, calibration).",
    )
    ap.add_argument("out", help="output dataset root (sequences/<NN>/..., poses/<NN>.txt)")
    ap.add_argument("--sequences", default="00-10", help="a range 00-10, a list 09,10 or one number (default 00-10)")
    ap.add_argument("--frames", default="200", help="frames per sequence (default 200)")
    ap.add_argument("--height", default="128", help="image height (default 128)")
    ap.add_argument("--width", default="416", help="image width (default 416)")
    ap.add_argument("--texture", default="normal", help=f"{'|'.join(TEXTURES)} (default normal)")
    ap.add_argument("--lighting", default="normal", help=f"{'|'.join(LIGHTINGS)} (default normal)")
    ap.add_argument("--seed", default="0", help="world seed, a non-negative integer (default 0)")
    ap.add_argument(
        "--overwrite",
        action="store_true",
        help="replace OUT if it holds something (the old dataset is replaced only once the new one is complete)",
    )
    ap.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return ap


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    seqs = parse_sequences(args.sequences)
    frames, height, width, seed = validate_options(
        args.frames, args.height, args.width, args.texture, args.lighting, args.seed
    )
    out = Path(args.out)
    check_output_folder(out, args.overwrite, own_names=DATASET_NAMES)
    folders = write_synthetic_dataset(
        out,
        seqs,
        frames,
        height,
        width,
        args.texture,
        args.lighting,
        seed,
        progress=not args.no_progress,
        overwrite=args.overwrite,
    )
    print(f"wrote {len(folders)} sequence(s) x {frames} frames at {height}x{width} to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
