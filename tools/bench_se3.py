"""Benchmark lvo.geometry.se3 against its former hand-written numpy implementation.

For each function whose implementation moved to a library (scipy ``Rotation``, gtsam ``Pose3``/
``Rot3``), the time per call of the former numpy code (kept here, and only here, as the
baseline) and of the current one, on a single input and on a batch (default 4,541 poses, the
length of KITTI 00, as evaluation sees them; 64, a training batch of windows).  ``interpolate``
fills ``--batch`` query times from every third pose, as the pipeline fills non-keyframes at
the end of a run.  Also the largest difference between old and new outputs on the same inputs
(``max_abs_diff``), and under ``alternatives`` the library forms that were measured and not
chosen, so the choice in ``se3.py`` can be re-checked.  The unchanged numpy hot-path helpers
(``invert``, ``relative``) are timed for scale.

Prints one JSON object::

    {"single_us": {"so3_exp": {"old": x, "new": x, "ratio": new/old}, ...},
     "batch_us": {"4541": {...}, "64": {...}},
     "max_abs_diff": {...}, "alternatives": {...}, "unchanged_us": {...}}

Wall-clock times (best of ``--repeat`` runs) on a shared machine: compare within one run.
"""
from __future__ import annotations

import argparse
import json
import timeit
from typing import Callable

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

try:  # scipy >= 1.16; only for the alternatives' timings
    from scipy.spatial.transform import RigidTransform
except ImportError:  # pragma: no cover
    RigidTransform = None

from lvo.geometry import se3


class Old:
    """The numpy implementation se3.py had before it used scipy and gtsam (the baseline)."""

    @staticmethod
    def so3_exp(w):
        w = np.asarray(w, dtype=np.float64)
        theta = np.linalg.norm(w, axis=-1)[..., None, None]
        W = se3.skew(w)
        small = theta < 1e-6
        t = np.where(small, 1.0, theta)
        a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
        b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
        return np.eye(3) + a * W + b * (W @ W)

    @staticmethod
    def so3_log(R):
        R = np.asarray(R, dtype=np.float64)
        cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
        theta = np.arccos(cos)
        vee = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
        small = theta < 1e-6
        scale = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, np.sin(theta))))
        w = scale[..., None] * vee
        near_pi = theta > np.pi - 1e-3
        if np.any(near_pi):
            Rs, th = R[near_pi], theta[near_pi]
            B = (Rs + np.swapaxes(Rs, -1, -2)) / 2.0 - np.cos(th)[:, None, None] * np.eye(3)
            B = B / (1.0 - np.cos(th))[:, None, None]
            diag = np.clip(np.diagonal(B, axis1=-2, axis2=-1), 0.0, None)
            k = np.argmax(diag, axis=-1)
            rows = np.arange(len(k))
            axis = B[rows, k] / np.sqrt(np.maximum(diag[rows, k], 1e-10))[:, None]
            sign = np.where(np.sum(axis * vee[near_pi], -1) < 0, -1.0, 1.0)
            axis = axis * sign[:, None]
            w[near_pi] = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * th[:, None]
        return w

    @staticmethod
    def vec_to_mat(vec):
        vec = np.asarray(vec, dtype=np.float64)
        return se3.make(Old.so3_exp(vec[..., 3:]), vec[..., :3])

    @staticmethod
    def mat_to_vec(T):
        T = np.asarray(T, dtype=np.float64)
        return np.concatenate([T[..., :3, 3], Old.so3_log(T[..., :3, :3])], -1)

    @staticmethod
    def _left_jacobian(w):
        theta = np.linalg.norm(w, axis=-1)[..., None, None]
        W = se3.skew(w)
        small = theta < 1e-6
        t = np.where(small, 1.0, theta)
        b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
        c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
        return np.eye(3) + b * W + c * (W @ W)

    @staticmethod
    def exp(xi):
        xi = np.asarray(xi, dtype=np.float64)
        v, w = xi[..., :3], xi[..., 3:]
        return se3.make(Old.so3_exp(w), (Old._left_jacobian(w) @ v[..., None])[..., 0])

    @staticmethod
    def log(T):
        T = np.asarray(T, dtype=np.float64)
        w = Old.so3_log(T[..., :3, :3])
        v = np.linalg.solve(Old._left_jacobian(w), T[..., :3, 3:4])[..., 0]
        return np.concatenate([v, w], -1)

    @staticmethod
    def rotation_angle(T_or_R):
        R = np.asarray(T_or_R)[..., :3, :3]
        return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))

    @staticmethod
    def orthonormalize(R):
        U, _, Vt = np.linalg.svd(R)
        D = np.ones(U.shape[:-1])
        D[..., -1] = np.sign(np.linalg.det(U @ Vt))
        return (U * D[..., None, :]) @ Vt

    @staticmethod
    def interpolate(known_t, known_T, query_t):
        out = np.empty((len(query_t), 4, 4))
        idx = np.searchsorted(known_t, query_t, side="right") - 1
        for q, (t, i) in enumerate(zip(query_t, idx)):
            if i < 0:
                out[q] = known_T[0]
            elif i >= len(known_t) - 1:
                out[q] = known_T[-1]
            elif t == known_t[i]:
                out[q] = known_T[i]
            else:
                a = (t - known_t[i]) / (known_t[i + 1] - known_t[i])
                out[q] = known_T[i] @ Old.exp(a * Old.log(se3.relative(known_T[i], known_T[i + 1])))
        return out


def _us(f: Callable[[], object], budget_s: float, repeat: int) -> float:
    """Best-of-``repeat`` time per call in microseconds, each run about ``budget_s`` long."""
    t0 = timeit.default_timer()
    f()
    once = max(timeit.default_timer() - t0, 1e-7)
    number = max(1, int(budget_s / once))
    return min(timeit.repeat(f, number=number, repeat=repeat)) / number * 1e6


def _inputs(n: int | None, rng: np.random.Generator) -> dict[str, np.ndarray]:
    shape = () if n is None else (n,)
    # KITTI-like relative motions: up to a few degrees, about a metre
    vec = np.concatenate([rng.normal(0, 0.6, shape + (3,)), rng.normal(0, 0.05, shape + (3,))], -1)
    T = Old.vec_to_mat(vec)
    noisy = T[..., :3, :3] + rng.normal(0, 1e-4, shape + (3, 3))
    return {"vec": vec, "w": vec[..., 3:], "R": T[..., :3, :3], "T": T, "xi": vec, "noisy": noisy}


CASES = {
    "so3_exp": "w",
    "so3_log": "R",
    "rotation_angle": "T",
    "vec_to_mat": "vec",
    "mat_to_vec": "T",
    "exp": "xi",
    "log": "T",
    "orthonormalize": "noisy",
}


def _alternatives(x: dict[str, np.ndarray]) -> dict[str, Callable[[], object]]:
    """Library forms measured and not chosen (single input)."""
    R, T, noisy = x["R"], x["T"], x["noisy"]
    out: dict[str, Callable[[], object]] = {
        "rotation_angle_scipy_magnitude": lambda: Rotation.from_matrix(T[..., :3, :3]).magnitude(),
        "rotation_angle_gtsam_logmap_norm": lambda: np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R))),
        "so3_log_gtsam": lambda: gtsam.Rot3.Logmap(gtsam.Rot3(R)),
        "so3_exp_gtsam": lambda: gtsam.Rot3.Expmap(x["w"]).matrix(),
        "orthonormalize_scipy_from_matrix": lambda: Rotation.from_matrix(noisy).as_matrix(),
    }
    return out | _rigid(x)


def _rigid(x: dict[str, np.ndarray]) -> dict[str, Callable[[], object]]:
    if RigidTransform is None:
        return {}
    return {
        "log_scipy_rigidtransform": lambda: RigidTransform.from_matrix(x["T"]).as_exp_coords(),
        "exp_scipy_rigidtransform": lambda: RigidTransform.from_exp_coords(x["xi"]).as_matrix(),
    }


def _batch_alternatives(x: dict[str, np.ndarray]) -> dict[str, Callable[[], object]]:
    T = x["T"]
    return {"rotation_angle_scipy_magnitude": lambda: Rotation.from_matrix(T[..., :3, :3]).magnitude()} | _rigid(x)


def _interp_inputs(n: int, rng: np.random.Generator):
    x = _inputs(n - 1, rng)
    poses = se3.chain(x["T"])
    times = np.arange(n) * 0.1
    known = np.arange(0, n, 3)
    return times[known], poses[known], times


def _pair(old: float, new: float) -> dict[str, float]:
    return {"old": round(old, 2), "new": round(new, 2), "ratio": round(new / old, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[4541, 64])
    ap.add_argument("--budget", type=float, default=0.05, help="seconds per timing run")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    time = lambda f: _us(f, args.budget, args.repeat)  # noqa: E731

    out: dict = {"single_us": {}, "batch_us": {}, "max_abs_diff": {}, "alternatives": {"single_us": {}},
                 "unchanged_us": {}}
    single = _inputs(None, rng)
    for name, key in CASES.items():
        old_f, new_f, arg = getattr(Old, name), getattr(se3, name), single[key]
        out["single_us"][name] = _pair(time(lambda: old_f(arg)), time(lambda: new_f(arg)))
    kt, kT, qt = _interp_inputs(301, rng)
    out["single_us"]["interpolate_per_query"] = _pair(time(lambda: Old.interpolate(kt, kT, qt)) / len(qt),
                                                      time(lambda: se3.interpolate(kt, kT, qt)) / len(qt))
    for name, f in _alternatives(single).items():
        out["alternatives"]["single_us"][name] = round(time(f), 2)
    out["unchanged_us"]["invert_single"] = round(time(lambda: se3.invert(single["T"])), 2)
    out["unchanged_us"]["relative_single"] = round(time(lambda: se3.relative(single["T"], single["T"])), 2)

    for n in args.batch:
        x = _inputs(n, rng)
        res = {}
        for name, key in CASES.items():
            old_f, new_f, arg = getattr(Old, name), getattr(se3, name), x[key]
            res[name] = _pair(time(lambda: old_f(arg)), time(lambda: new_f(arg)))
            diff = float(np.max(np.abs(np.asarray(old_f(arg)) - np.asarray(new_f(arg)))))
            out["max_abs_diff"][name] = max(out["max_abs_diff"].get(name, 0.0), diff)
        kt, kT, qt = _interp_inputs(n, rng)
        res["interpolate"] = _pair(time(lambda: Old.interpolate(kt, kT, qt)), time(lambda: se3.interpolate(kt, kT, qt)))
        diff = float(np.max(np.abs(Old.interpolate(kt, kT, qt) - se3.interpolate(kt, kT, qt))))
        out["max_abs_diff"]["interpolate"] = max(out["max_abs_diff"].get("interpolate", 0.0), diff)
        out["batch_us"][str(n)] = res
        out["alternatives"][f"batch_{n}_us"] = {k: round(time(f), 2) for k, f in _batch_alternatives(x).items()}
    out["max_abs_diff"] = {k: float(f"{v:.3g}") for k, v in out["max_abs_diff"].items()}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
