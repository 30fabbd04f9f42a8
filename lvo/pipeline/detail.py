"""The fused trajectory's local detail from the pose network (a complementary filter on translations).

The graph's trajectory is right at large (the landmarks and depth priors hold the drift) but its
frame-to-frame translations carry the keyframes' pulls, while the network's are smooth over a
few frames and drift over many (measured in docs/experiments.md: the optimized rotations with the
network's translations beat the raw network over 5-frame snippets on synthetic 09).  So each
translation step ``T_i->i+1`` keeps the graph's moving average over ``2h+1`` steps and takes the
rest from the network's step, scaled to the graph's step length over the same window:

    f_i = s_i n_i + avg_h(o)_i - avg_h(s n)_i,      s_i = sum_h |o| / sum_h |n|

with ``o`` the graph's and ``n`` the network's translation steps (each in the frame of its first
pose).  Rotations are the graph's.  Where the network has no step the graph's is used.  At most
the graph's trajectory changes by its own high-frequency part: a straight average of the two
never moves the low frequencies.
"""

from __future__ import annotations

import logging

import numpy as np

from ..geometry import se3

logger = logging.getLogger(__name__)

__all__ = ["network_detail"]


def _moving_average(x: np.ndarray, half: int) -> np.ndarray:
    """Centred mean over ``2 half + 1`` rows (fewer at the ends), per column."""
    m = len(x)
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i = np.arange(m)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, m)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def network_detail(optimized: np.ndarray, network_steps: np.ndarray, half: int, valid=None) -> np.ndarray:
    """The graph's poses ``(N, 4, 4)`` with their translation detail from the network.

    ``network_steps``: the network's ``T_i->i+1`` ``(N-1, 4, 4)``; ``valid`` (N-1,) marks the steps
    it predicted (default: all).  ``half``: the moving average's half width in steps (0: unchanged).
    The first pose is kept."""
    P = np.asarray(optimized, dtype=np.float64)
    n = len(P)
    if half <= 0 or n < 3:
        return P.copy()
    rel = se3.relative(P[:-1], P[1:])
    o = rel[:, :3, 3]
    net = np.asarray(network_steps, dtype=np.float64)[:, :3, 3].copy()
    ok = np.ones(n - 1, bool) if valid is None else np.asarray(valid, bool).copy()
    ok &= np.all(np.isfinite(net), axis=1)
    if not ok.any():
        return P.copy()
    len_o = np.linalg.norm(o, axis=1)
    len_n = np.where(ok, np.linalg.norm(np.where(ok[:, None], net, 0.0), axis=1), len_o)
    scale = _moving_average(len_o[:, None], half)[:, 0] / np.maximum(_moving_average(len_n[:, None], half)[:, 0], 1e-12)
    steps = np.where(ok[:, None], net * scale[:, None], o)
    fused = steps + _moving_average(o, half) - _moving_average(steps, half)
    out_rel = rel.copy()
    out_rel[:, :3, 3] = fused
    return se3.chain(out_rel, start=P[0])
