"""The final trajectory's rotation gain, calibrated against two-view rotations.

A monocular map seeded from a learned depth makes PnP, and the graph after it, turn a few per cent
short: the depth's error depends on the range, and in a turn PnP trades the misplaced points'
parallax for rotation (``docs/experiments.md``, 2026-12-21).  The essential matrix of two frames
depends on no depth, so its rotation, noisy pair by pair, is a reference without that bias.

During the run :class:`PairRotations` keeps the two-view rotation of every frame pair ``gap`` apart
(OpenCV's essential-matrix RANSAC and decomposition on the frames' own ORB features; its own random
generator, so the run's other estimates are untouched).  A map without depth seeding is triangulated
and has no gain to measure: :meth:`PairRotations.stop` ends the measuring once the start-up check has
chosen one.  At the end :func:`rotation_gain` measures
the trajectory's gain along each principal axis of its pair rotations: the robust (Huber)
least-squares slope, through the origin, of the two-view rotation on the trajectory's.  An axis is
corrected only where both say it is measured:

- its rotation is well above the two-view noise (the spread of the trajectory's pair rotations
  along it over three times the robust spread of the slope's residuals), so the slope is a gain and
  not the shrinkage of noise towards zero;
- the gain differs from 1 by more than twice its standard error, the larger of the fit's and the
  block jackknife's over 8 consecutive stretches of the run: a global correction needs global
  evidence, and one sharp turn the trajectory took wrong reads as a gain only in the stretch that
  holds it.

:func:`apply_rotation_gain` then multiplies every frame step's rotation vector by that gain (the
step's translation kept in its own frame).  On the 4,541-frame synthetic drive (RANSAC seeds 0-3)
the yaw gain reads 1.019-1.035 (standard error 0.006) and t_err falls from 3.8-4.8 % to 2.7-3.2 %;
on runs whose map was triangulated (no depth seeding) the gain is not significant, and on
sequences of a few hundred frames it is not measured precisely enough to be applied
(``docs/experiments.md``, 2026-12-24).  Every pair is used (not every other one): the reference's
own gain against the truth is then 1.006 (bootstrap spread 0.006) on that drive.  (Seeds 1-3 were
measured when the pairs drew from one generator in frame order; each pair now has its own, so
seeded runs' pairs, and their figures, differ from those; seed 0 uses OpenCV's fixed order as
before.)
"""

from __future__ import annotations

import threading

import numpy as np

from ..frontend.features import FrontendConfig, FrontFrame
from ..frontend.geometry import recover_pose
from ..geometry import se3
from .domain import essential_inliers

#: the Huber threshold of the slope fit, in robust standard deviations (95 % efficiency)
HUBER_K = 1.345
#: consecutive stretches of the run the jackknife leaves out one at a time
JACKKNIFE_BLOCKS = 8


class PairRotations:
    """Two-view rotations of the frame pairs ``(t - gap, t)``, by ``t - gap`` (rotation vectors of
    ``T_(t-gap)->t``, the trajectory's convention).

    A pair can be measured by either of a run's threads (:class:`~lvo.pipeline.prefetch.Prefetch`
    measures it ahead while the pipeline keeps up, the pipeline itself otherwise): :meth:`add` a
    frame's features, :meth:`measure` the pair ending there, :meth:`forget` what no later pair needs.
    Each pair draws its RANSAC order from its own generator (seeded by the run's ``ransac_seed`` and
    the pair), so the rotations are the same whichever thread measured them, in whatever order.
    """

    def __init__(self, frontend: FrontendConfig, gap: int = 2, min_matches: int = 30):
        self.frontend = frontend
        self.gap = int(gap)
        self.min_matches = int(min_matches)
        self.rotations: dict[int, np.ndarray] = {}
        self._recent: dict[int, FrontFrame] = {}
        self._measured: set[int] = set()  # the last frames of the pairs measured (or found unmeasurable)
        self._lock = threading.Lock()  # the prefetch worker adds and measures while the pipeline forgets
        self.enabled = True  # False once :meth:`stop` was called: nothing more is added or measured

    def stop(self) -> None:
        """Measure no more pairs (a run whose map has no gain to measure); the features kept are dropped."""
        with self._lock:
            self.enabled = False
            self._recent.clear()

    def add(self, t: int, ff: FrontFrame) -> None:
        """Frame ``t``'s features, kept until :meth:`forget` (a frame added twice keeps the first)."""
        with self._lock:
            if self.enabled:
                self._recent.setdefault(t, ff)

    def measure(self, t: int) -> None:
        """The rotation of the pair ending at frame ``t``, if both its frames were added and it was not
        measured yet (one thread measures a given pair: the prefetch worker before the frame is
        pushed, or the pipeline once it is)."""
        with self._lock:  # the bookkeeping only: the two-view geometry runs outside it
            if not self.enabled or t < self.gap or t in self._measured:
                return
            a, b = self._recent.get(t - self.gap), self._recent.get(t)
            if a is None or b is None:
                return
            self._measured.add(t)
        R = self._rotation(a, b, t)
        if R is not None:
            self.rotations[t - self.gap] = R

    def forget(self, t: int) -> None:
        """Frames up to ``t`` are through: drop the features no pair after ``t`` needs."""
        with self._lock:
            for k in [k for k in self._recent if k <= t - self.gap]:
                del self._recent[k]
            self._measured = {k for k in self._measured if k > t}

    def observe(self, t: int, ff: FrontFrame) -> None:
        """Frame ``t``, as the pipeline pushes it: its features added, the pair ending there measured
        (unless it was already) and what no later pair needs forgotten."""
        self.add(t, ff)
        self.measure(t)
        self.forget(t)

    def _rotation(self, a: FrontFrame, b: FrontFrame, t: int) -> np.ndarray | None:
        rng = self.frontend.ransac_rng(t)
        res = essential_inliers(a, b, self.frontend, self.min_matches, rng)
        if res is None or res[1].sum() < self.min_matches:
            return None
        E, mask, uva, uvb = res
        T = recover_pose(E, uva, uvb, a.intrinsics.K, mask)
        return None if T is None else se3.so3_log(T[:3, :3])


def _huber_slope(x: np.ndarray, y: np.ndarray, iterations: int = 30) -> tuple[float, float, float]:
    """Slope through the origin of y on x by iteratively reweighted least squares with Huber weights:
    (slope, its standard error, the robust spread of the residuals)."""
    w = np.ones(len(x))
    g, r, s = 1.0, y - x, 0.0
    for _ in range(iterations):
        sxx = float((w * x * x).sum())
        if sxx <= 0:
            return 1.0, float("inf"), 0.0
        g = float((w * x * y).sum()) / sxx
        r = y - g * x
        s = 1.4826 * float(np.median(np.abs(r))) + 1e-12
        u = np.abs(r) / (HUBER_K * s)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
    se = float(np.sqrt((w * r * r).sum() / max(1, len(x) - 1) / (w * x * x).sum()))
    return g, se, s


def _jackknife_se(x: np.ndarray, y: np.ndarray, blocks: int) -> float:
    """Block-jackknife standard error of the slope: the fit repeated without each of ``blocks``
    consecutive stretches of the pairs."""
    edges = np.linspace(0, len(x), blocks + 1).astype(int)
    keep = np.ones(len(x), bool)
    g = []
    for b in range(blocks):
        keep[:] = True
        keep[edges[b] : edges[b + 1]] = False
        g.append(_huber_slope(x[keep], y[keep])[0])
    g_arr = np.asarray(g)
    return float(np.sqrt((blocks - 1) / blocks * np.sum((g_arr - g_arr.mean()) ** 2)))


def rotation_gain(poses: np.ndarray, rotations: dict[int, np.ndarray], gap: int, min_pairs: int = 30) -> tuple:
    """The correction of ``poses`` (N, 4, 4) that the two-view ``rotations`` measure.

    Returns ``(M, info)``: M (3, 3) maps a step's rotation vector to the corrected one (the identity
    where nothing is measured), ``info`` a dict with ``pairs``, ``applied`` and per principal axis
    its direction, ``gain``, ``se``, ``signal`` and ``noise`` (rad) and whether it was applied.
    """
    n = len(poses)
    ks = sorted(k for k in rotations if 0 <= k and k + gap < n)
    info: dict = {"pairs": len(ks), "gap": gap, "applied": False, "axes": []}
    if len(ks) < min_pairs:
        return np.eye(3), info
    r_ref = np.array([rotations[k] for k in ks])
    idx = np.asarray(ks)
    r_est = se3.so3_log(se3.relative(poses[idx], poses[idx + gap])[:, :3, :3])
    _, V = np.linalg.eigh(r_est.T @ r_est)
    gains = np.ones(3)
    for a in range(3):
        x, y = r_est @ V[:, a], r_ref @ V[:, a]
        g, se, noise = _huber_slope(x, y)
        signal = float(np.std(x))
        # the correction is global, so its evidence must be too: the block jackknife's standard error
        # (leaving out one stretch of the run at a time) counts one sharp turn the trajectory took
        # wrong, which reads as a gain only in the stretch that holds it, for what it is
        se_jack = _jackknife_se(x, y, JACKKNIFE_BLOCKS)
        applied = bool(signal > 3.0 * noise and abs(g - 1.0) > 2.0 * max(se, se_jack))
        if applied:
            gains[a] = g
        info["axes"].append(
            {
                "axis": np.round(V[:, a], 4).tolist(),
                "gain": round(g, 5),
                "se": round(se, 5),
                "se_jackknife": round(se_jack, 5),
                "signal": round(signal, 6),
                "noise": round(noise, 6),
                "applied": applied,
            }
        )
    info["applied"] = bool(np.any(gains != 1.0))
    return (V @ np.diag(gains) @ V.T if info["applied"] else np.eye(3)), info


def apply_rotation_gain(poses: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``poses`` re-chained from the first with every step's rotation vector multiplied by M."""
    if np.array_equal(M, np.eye(3)):
        return poses
    steps = se3.relative(poses[:-1], poses[1:])
    steps[:, :3, :3] = se3.so3_exp(se3.so3_log(steps[:, :3, :3]) @ M.T)
    return se3.chain(steps, start=poses[0])
