"""Does a sequence's ground truth agree with its images?  Prints JSON.

    python tools/gt_consistency.py SEQUENCE [--gap 2] [--max-frames N] [--pairs] [--plot FILE.png]

SEQUENCE: anything ``lvo-run`` reads that carries a ground truth (a KITTI-layout sequence folder
with ``poses/<seq>.txt`` beside ``sequences/``, a TUM RGB-D folder, lvo's synthetic world).  For
every frame pair ``(i, i + gap)``, the ground truth's relative pose is held against the images'
own ORB matches (:func:`lvo.eval.gt_check.ground_truth_consistency`): the median Sampson distance
of the essential-matrix inliers under the images' refined pose (``image_px``) and under the ground
truth's (``gt_px``), their ratio, the ground truth's rotation error fitted with its translation
direction held (``rot_deg``) and that error over its standard error (``rot_z``).  The summary gives
the medians and the ``flagged`` pairs, whose ratio or ``rot_z`` stands out from the sequence's own;
``--pairs`` adds every pair's row, ``--plot`` draws both figures per pair with the flagged ones
marked.  A ground truth that fails here limits every ATE measured against it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lvo.data.source import open_input  # noqa: E402
from lvo.errors import InputError, cli_entry  # noqa: E402
from lvo.eval.gt_check import ground_truth_consistency  # noqa: E402


@cli_entry
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence")
    ap.add_argument("--gap", type=int, default=2, help="frames between the two views of a pair")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--pairs", action="store_true", help="print every pair's row too")
    ap.add_argument("--plot", type=Path, default=None, help="a PNG of both figures per pair")
    a = ap.parse_args()
    if a.gap < 1 or (a.max_frames is not None and a.max_frames < 2):
        raise InputError("--gap must be at least 1 and --max-frames at least 2", "arguments")
    seq = open_input(Path(a.sequence))
    if getattr(seq, "ground_truth", None) is None:
        raise InputError("no ground truth found for this sequence", a.sequence)
    res = ground_truth_consistency(seq, gap=a.gap, max_frames=a.max_frames)
    if a.plot is not None:
        from lvo.eval.plots import ground_truth_consistency_figure, save_figure

        title = f"{Path(a.sequence).name}: ground truth against the images"
        save_figure(a.plot, ground_truth_consistency_figure(res, title))
    if not a.pairs:
        res.pop("pairs")
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
