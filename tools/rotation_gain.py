"""How much an estimated trajectory turns against its ground truth, and what that gain costs in t_err.

    python tools/rotation_gain.py GT.txt EST.txt [EST2.txt ...] [--frames 1 10] [--gains 1.01 1.02]

Both files in KITTI format with one pose per frame (``lvo-run``'s ``<seq>_optimized.txt`` and
``<seq>_raw.txt``; the ground truth cut to the estimate's length).  Prints JSON per estimate:

- ``yaw_slope``: per window of k frames, the least-squares slope of the estimate's relative
  heading change (rotation about the camera's y axis) against the truth's;
- ``yaw_ratio``: the median ratio of the two over windows that turn more than 0.5 deg per frame;
- ``rescaled``: the KITTI t_err / r_err (Sim(3) aligned) after every relative rotation of the
  estimate was multiplied by each ``--gains`` factor (its translations kept), beside ``1.0``.

A slope under 1 that a rescaled gain above 1 turns into a lower t_err says the heading drift is a
systematic under-rotation rather than noise (docs/experiments.md, 2026-12-21).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lvo.data.trajectory import Trajectory, read_kitti  # noqa: E402
from lvo.errors import InputError, cli_entry  # noqa: E402
from lvo.eval.kitti_metric import kitti_metric  # noqa: E402
from lvo.geometry import se3  # noqa: E402


def yaw_changes(poses: np.ndarray, k: int) -> np.ndarray:
    """Heading change (deg, about the camera's y axis) over each window of ``k`` frames."""
    return np.degrees(se3.so3_log(se3.relative(poses[:-k], poses[k:])[:, :3, :3])[:, 1])


def rescaled(poses: np.ndarray, gain: float) -> np.ndarray:
    """The trajectory rebuilt from its relative poses with every rotation multiplied by ``gain``."""
    rel = se3.relative(poses[:-1], poses[1:])
    rel[:, :3, :3] = se3.so3_exp(se3.so3_log(rel[:, :3, :3]) * gain)
    return se3.chain(rel)


def figures(gt: np.ndarray, est: np.ndarray, frames: list[int], gains: list[float]) -> dict:
    res: dict = {"yaw_slope": {}, "yaw_ratio": {}, "rescaled": {}}
    for k in frames:
        g, e = yaw_changes(gt, k), yaw_changes(est, k)
        big = np.abs(g) > 0.5 * k
        res["yaw_slope"][str(k)] = round(float(np.sum(e * g) / np.sum(g * g)), 4)
        res["yaw_ratio"][str(k)] = round(float(np.median(e[big] / g[big])), 4) if big.any() else None
    times = np.arange(len(gt), dtype=np.float64)
    ref = Trajectory(gt, times, name="ground_truth")
    for gain in [1.0, *gains]:
        m = kitti_metric(ref, Trajectory(rescaled(est, gain), times, name="estimate"), align="sim3")
        res["rescaled"][str(gain)] = {
            "t_err_percent": round(float(m["t_err_percent"]), 3),
            "r_err_deg_per_100m": round(float(m["r_err_deg_per_100m"]), 3),
        }
    return res


@cli_entry
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ground_truth")
    ap.add_argument("estimates", nargs="+")
    ap.add_argument("--frames", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--gains", type=float, nargs="*", default=[1.01, 1.02, 1.03])
    a = ap.parse_args()
    if min(a.frames) < 1 or any(g <= 0 for g in a.gains):
        raise InputError("--frames must be at least 1 and --gains positive", "arguments")
    gt = read_kitti(a.ground_truth).poses
    out = {}
    for path in a.estimates:
        est = read_kitti(path).poses
        n = min(len(gt), len(est))
        if n < 2 + max(a.frames):
            raise InputError(f"{n} poses: too few for windows of {max(a.frames)} frames", path)
        out[path] = figures(gt[:n], est[:n], a.frames, a.gains)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
