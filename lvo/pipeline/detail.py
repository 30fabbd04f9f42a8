"""The fused trajectory's local detail from the pose network (a complementary filter on translations).

The graph's trajectory is right at large (the landmarks and depth priors hold the drift) but its
frame-to-frame translations carry the keyframes' pulls, while the network's are smooth over a
few frames and drift over many (measured in docs/experiments.md: the optimized rotations with the
network's translations beat the raw network over 5-frame snippets on synthetic 09).  So each
translation step ``T_i->i+1`` keeps the graph's moving average over ``2h+1`` steps and takes the
rest, the high-frequency part, from both, each by how little noise it measurably has:

    f_i = avg_h(o)_i + w (s_i n_i - avg_h(s n)_i) + (1 - w) (o_i - avg_h(o)_i),
    s_i = sum_h |o| / sum_h |n|

with ``o`` the graph's and ``n`` the network's translation steps (each in the frame of its first
pose), the network's scaled to the graph's step length over the window, and ``w`` per axis from
the two sources' step-to-step noise (:func:`detail_weights`): a network smoother than the graph
gives the detail, a jittery one leaves the graph's.  Rotations are the graph's; where the network
has no step the graph's is used.  The low frequencies are the graph's in any case.
"""

from __future__ import annotations

import logging

import numpy as np

from ..geometry import se3
from .weighting import difference_noise

logger = logging.getLogger(__name__)

__all__ = ["network_detail"]


def _moving_average(x: np.ndarray, half: int) -> np.ndarray:
    """Centred mean over ``2 half + 1`` rows (fewer at the ends), per column."""
    m = len(x)
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i = np.arange(m)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, m)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def detail_weights(graph_steps: np.ndarray, net_steps: np.ndarray) -> np.ndarray:
    """Per axis, the share of the network in the high-frequency part: ``s_g^2 / (s_g^2 + s_n^2)``
    with each source's step-to-step noise measured from the two alone (the true motion is common
    and smooth: in the step differences, ``var(D) - cov(Dg, Dn)`` is twice a source's noise
    variance; robust variances).  A network rougher than the graph gets little say; where the
    steps are too few to tell, none."""
    if len(graph_steps) < 8:
        return np.zeros(3)
    var_g, var_n = difference_noise(np.diff(graph_steps, axis=0), np.diff(net_steps, axis=0))
    total = var_g + var_n
    return np.where(total > 0, var_g / np.where(total > 0, total, 1.0), 0.0)


def network_detail(
    optimized: np.ndarray, network_steps: np.ndarray, half: int, valid=None
) -> tuple[np.ndarray, np.ndarray]:
    """The graph's poses ``(N, 4, 4)`` with their translation detail from the network, and the
    network's share ``w`` (3,) of the detail.

    ``network_steps``: the network's ``T_i->i+1`` ``(N-1, 4, 4)``; ``valid`` (N-1,) marks the steps
    it predicted (default: all).  ``half``: the moving average's half width in steps (0: unchanged).
    The first pose is kept."""
    P = np.asarray(optimized, dtype=np.float64)
    n = len(P)
    if half <= 0 or n < 3:
        return P.copy(), np.zeros(3)
    rel = se3.relative(P[:-1], P[1:])
    o = rel[:, :3, 3]
    net = np.asarray(network_steps, dtype=np.float64)[:, :3, 3].copy()
    ok = np.ones(n - 1, bool) if valid is None else np.asarray(valid, bool).copy()
    ok &= np.all(np.isfinite(net), axis=1)
    if not ok.any():
        return P.copy(), np.zeros(3)
    len_o = np.linalg.norm(o, axis=1)
    len_n = np.where(ok, np.linalg.norm(np.where(ok[:, None], net, 0.0), axis=1), len_o)
    scale = _moving_average(len_o[:, None], half)[:, 0] / np.maximum(_moving_average(len_n[:, None], half)[:, 0], 1e-12)
    steps = np.where(ok[:, None], net * scale[:, None], o)
    w = detail_weights(o[ok], steps[ok])
    avg = _moving_average(o, half)
    fused = avg + w * (steps - _moving_average(steps, half)) + (1.0 - w) * (o - avg)
    out_rel = rel.copy()
    out_rel[:, :3, 3] = fused
    return se3.chain(out_rel, start=P[0]), w
