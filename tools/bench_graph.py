"""Benchmark the keyframe graph: iSAM2 time per keyframe and batch LM time, window-5 factors.

A KITTI-like trajectory (about 1 m per keyframe, straight stretches and 90-degree turns, small
pitch/roll and height changes) is sampled for N = 100, 1,000 and 5,000 keyframes.  Every window
of 5 consecutive keyframes adds its 4 adjacent and 6 composed between factors; each window's
adjacent predictions carry their own noise (rot 0.2 deg, trans 2 cm per axis), as overlapping
pose-network windows would.  Per keyframe: ``add_node`` (initial guess from the previous
estimate and the newest prediction), ``add_window``, ``update`` (one iSAM2 step, QR).  At the
end, ``optimize_batch`` (LM, MULTIFRONTAL_QR, from the iSAM2 estimate), and for reference a
plain gtsam LM from dead-reckoning initial values over the same factors.

Prints one JSON object::

    {"isam2_ms_per_keyframe": {"100": x, "1000": x, "5000": x},
     "batch_lm_s": {"100": x, "1000": x, "5000": x},
     "details": {...}}

``isam2_ms_per_keyframe`` is the mean wall time of ``KeyframeGraph.update()`` (validation,
buffering and the iSAM2 step); ``details`` adds the full per-keyframe step (with add_node and
add_window), the mean over the last 10 % of keyframes (growth check), p95, ATE figures and the
LM-from-odometry time.  Timings are wall clock on a shared machine: compare within one run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import gtsam
from gtsam.symbol_shorthand import X
from tqdm import tqdm

from lvo.geometry import se3
from lvo.graph import GraphConfig, KeyframeGraph
from lvo.graph.noise import make_robust

ROT_NOISE = np.radians(0.2)
TRANS_NOISE = 0.02
WINDOW = 5


def kitti_like(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) T_w_i: camera z forward, y down; ~1 m steps, turns of 90 deg over 20 keyframes."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    turn_left = 0
    k = 0
    while len(poses) < n:
        straight = int(rng.integers(30, 120))
        for _ in range(straight):
            yaw = rng.normal(0, 0.002)
            poses.append(poses[-1] @ _step(yaw, rng))
        sign = 1 if turn_left % 2 == 0 else -1
        turn_left += int(rng.integers(0, 2))
        for _ in range(20):
            poses.append(poses[-1] @ _step(sign * np.pi / 2 / 20, rng))
        k += 1
    return np.array(poses[:n])


def _step(yaw: float, rng) -> np.ndarray:
    # camera frame: y down, so a yaw is a rotation about -y; pitch about x, roll about z
    w = np.array([rng.normal(0, 0.002), -yaw, rng.normal(0, 0.001)])
    t = np.array([rng.normal(0, 0.01), rng.normal(0, 0.005), 1.0 + rng.normal(0, 0.05)])
    return se3.make(se3.so3_exp(w), t)


def noisy(T: np.ndarray, rng) -> np.ndarray:
    return T @ se3.make(se3.so3_exp(rng.normal(0, ROT_NOISE, 3)), rng.normal(0, TRANS_NOISE, 3))


def ate(est: np.ndarray, gt: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def run(n: int, seed: int = 0) -> dict:
    gt = kitti_like(n, seed)
    rng = np.random.default_rng(seed + 1)
    cfg = GraphConfig(rot_sigma=ROT_NOISE, trans_sigma=TRANS_NOISE, sigma_growth="sqrt")
    g = KeyframeGraph(cfg)
    t_update, t_step = [], []
    windows = []
    for k in tqdm(range(n), desc=f"iSAM2 {n} keyframes", leave=False, file=sys.stderr):
        t0 = time.perf_counter()
        if k == 0:
            g.add_node(0, gt[0])
        else:
            lo = max(0, k - WINDOW + 1)
            ids = list(range(lo, k + 1))
            adj = np.array([noisy(se3.relative(gt[a], gt[a + 1]), rng) for a in ids[:-1]])
            windows.append((ids, adj))
            g.add_node(k, g.pose(k - 1) @ adj[-1])
            g.add_window(ids, adj)
        t1 = time.perf_counter()
        g.update()
        t2 = time.perf_counter()
        t_update.append(t2 - t1)
        t_step.append(t2 - t0)
    isam_est = g.poses()
    t0 = time.perf_counter()
    batch = g.optimize_batch()
    t_batch = time.perf_counter() - t0
    s = g.stats()
    assert s["failed_updates"] == 0 and s["rejected_total"] == 0 and not s["uncommitted_nodes"], s

    # reference: plain gtsam LM over the same between factors from dead reckoning
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gt[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    chain = [gt[0]]
    for ids, adj in windows:
        chain.append(chain[-1] @ adj[-1])
        for a in range(len(ids) - 1):
            T = np.eye(4)
            for b in range(a + 1, len(ids)):
                T = T @ adj[b - 1]
                sig = np.array([ROT_NOISE] * 3 + [TRANS_NOISE] * 3) * np.sqrt(b - a)
                noise = make_robust(gtsam.noiseModel.Diagonal.Sigmas(sig), cfg.kernel, cfg.kernel_param)
                graph.add(gtsam.BetweenFactorPose3(X(ids[a]), X(ids[b]), gtsam.Pose3(T), noise))
    init = gtsam.Values()
    for k, T in enumerate(chain):
        init.insert(X(k), gtsam.Pose3(T))
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    res = opt.optimize()
    t_lm_odo = time.perf_counter() - t0
    lm_odo = np.array([res.atPose3(X(k)).matrix() for k in range(n)])

    tail = max(1, n // 10)
    ms = 1e3 * np.array(t_update)
    step_ms = 1e3 * np.array(t_step)
    return {
        "isam2_ms": float(ms.mean()),
        "batch_s": float(t_batch),
        "details": {
            "factors": s["factors_committed"],
            "update_ms_mean": round(float(ms.mean()), 4),
            "update_ms_last10pct_mean": round(float(ms[-tail:].mean()), 4),
            "update_ms_p95": round(float(np.percentile(ms, 95)), 4),
            "step_ms_mean": round(float(step_ms.mean()), 4),
            "step_ms_last10pct_mean": round(float(step_ms[-tail:].mean()), 4),
            "lm_from_odometry_s": round(t_lm_odo, 4),
            "lm_from_odometry_iterations": int(opt.iterations()),
            "ate_chain_m": round(ate(np.array(chain), gt), 4),
            "ate_isam2_m": round(ate(isam_est, gt), 4),
            "ate_batch_m": round(ate(batch, gt), 4),
            "ate_lm_from_odometry_m": round(ate(lm_odo, gt), 4),
        },
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 5000])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = {"isam2_ms_per_keyframe": {}, "batch_lm_s": {}, "details": {}}
    for n in args.sizes:
        r = run(n, args.seed)
        out["isam2_ms_per_keyframe"][str(n)] = round(r["isam2_ms"], 4)
        out["batch_lm_s"][str(n)] = round(r["batch_s"], 4)
        out["details"][str(n)] = r["details"]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
