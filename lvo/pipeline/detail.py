"""The fused trajectory's local detail: the graph's and the pose network's translations, band by band.

The graph's trajectory is right at large (the landmarks and depth priors hold the drift) but its
frame-to-frame translations carry the keyframes' pulls, while the network's are smooth over a
few frames and drift over many (docs/experiments.md).  Each translation step ``T_i->i+1`` (in the
frame of its first pose) is split into octave bands, the differences of centred moving averages
over 1, 2, 4, ... up to ``h`` steps, and the smooth rest over ``2h+1`` steps:

- the smooth rest is the graph's;
- in each band, per axis, the two sources' parts ``g`` and ``n`` (the network's scaled to the
  graph's step length) are combined as the least-squares estimate of the true motion's part,
  ``a g + b n`` (:func:`band_weights`): their covariance measures the motion's power in the band,
  each one's variance beyond it its noise.  A source with less noise gets more say, and a band that
  is mostly noise in both is shrunk towards the smooth motion (a Wiener filter measured from the two
  sources alone, no constant fitted to a sample);
- a band too wide for the sequence to measure (fewer than :data:`MIN_BAND_SAMPLES` independent
  samples, about ``steps / half`` over the steps the network predicted) is the graph's.

Rotations are the graph's; where the network has no step the graph's is used.
"""

from __future__ import annotations

import logging

import numpy as np

from ..geometry import se3

logger = logging.getLogger(__name__)

__all__ = ["MIN_BAND_SAMPLES", "band_weights", "bands", "network_detail"]


def _moving_average(x: np.ndarray, half: int) -> np.ndarray:
    """Centred mean over ``2 half + 1`` rows (fewer at the ends), per column."""
    m = len(x)
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i = np.arange(m)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, m)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def band_halves(half: int) -> list[int]:
    """The half widths of the detail bands: 1, 2, 4, ... below ``half``, then ``half`` (octaves)."""
    out, h = [], 1
    while h < half:
        out.append(h)
        h *= 2
    return [*out, int(half)] if half > 0 else []


def bands(x: np.ndarray, halves: list[int]) -> tuple[list[np.ndarray], np.ndarray]:
    """``x`` split into band-pass parts (the differences of moving averages of ``halves``) and
    the smooth remainder (the average over the widest): they sum to ``x``."""
    out, prev = [], x
    for h in halves:
        avg = _moving_average(x, h)
        out.append(prev - avg)
        prev = avg
    return out, prev


#: independent samples a band needs for its weights to be measured (below: the graph's kept)
MIN_BAND_SAMPLES = 8


def band_weights(graph: np.ndarray, net: np.ndarray, half: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per axis, the weights ``(a, b)`` of the graph's and the network's part of one band in the
    least-squares estimate of the true motion's part: with ``g = d + e_g``, ``n = d + e_n`` and
    independent noises, the two parts' covariance is the true part's power ``S``, and each one's
    variance less ``S`` its noise ``N`` (measured from the two alone); then
    ``a = (S/N_g) / (1 + S/N_g + S/N_n)`` and ``b`` likewise.  A band that is mostly noise in both is
    shrunk towards the smooth motion.  ``half``: the band's half width in steps; its parts are
    correlated over about that many steps, so ``len / half`` of them are independent, and with fewer
    than :data:`MIN_BAND_SAMPLES` the moments cannot tell motion from noise: the graph's part is kept
    (on a short sequence the wide bands' shrinking took real motion out of the trajectory)."""
    if len(graph) < MIN_BAND_SAMPLES * max(1, int(half)):
        return np.ones(graph.shape[1]), np.zeros(graph.shape[1])
    # plain moments: a band's motion is heavy-tailed (a turn), and a median-based spread reads it as
    # noise (less accurate over snippets on synthetic 09/10 with either model)
    vg, vn = np.var(graph, axis=0), np.var(net, axis=0)
    S = np.maximum(np.mean((graph - graph.mean(0)) * (net - net.mean(0)), axis=0), 0.0)
    tiny = 1e-12 * np.maximum(vg + vn, 1e-300)
    Ng = np.maximum(vg - S, tiny)
    Nn = np.maximum(vn - S, tiny)
    den = 1.0 + S / Ng + S / Nn
    return S / Ng / den, S / Nn / den


def network_detail(optimized: np.ndarray, network_steps: np.ndarray, half: int, valid=None) -> tuple[np.ndarray, dict]:
    """The graph's poses ``(N, 4, 4)`` with their translation detail fused with the network's, and
    the weights: ``{"halves": [...], "graph": (bands, 3), "network": (bands, 3)}``.

    ``network_steps``: the network's ``T_i->i+1`` ``(N-1, 4, 4)``; ``valid`` (N-1,) marks the steps
    it predicted (default: all).  ``half``: the moving average's half width in steps (0: unchanged).
    The first pose is kept."""
    P = np.asarray(optimized, dtype=np.float64)
    n = len(P)
    none: dict = {"halves": [], "graph": [], "network": []}
    if half <= 0 or n < 3:
        return P.copy(), none
    rel = se3.relative(P[:-1], P[1:])
    o = rel[:, :3, 3]
    net = np.asarray(network_steps, dtype=np.float64)[:, :3, 3].copy()
    ok = np.ones(n - 1, bool) if valid is None else np.asarray(valid, bool).copy()
    ok &= np.all(np.isfinite(net), axis=1)
    if not ok.any():
        return P.copy(), none
    len_o = np.linalg.norm(o, axis=1)
    len_n = np.where(ok, np.linalg.norm(np.where(ok[:, None], net, 0.0), axis=1), len_o)
    scale = _moving_average(len_o[:, None], half)[:, 0] / np.maximum(_moving_average(len_n[:, None], half)[:, 0], 1e-12)
    steps = np.where(ok[:, None], net * scale[:, None], o)
    halves = band_halves(half)
    parts_o, fused = bands(o, halves)
    parts_n, _ = bands(steps, halves)
    wg, wn = [], []
    for h, g, q in zip(halves, parts_o, parts_n):
        a, b = band_weights(g[ok], q[ok], h)
        fused = fused + a * g + b * q
        wg.append(a)
        wn.append(b)
    out_rel = rel.copy()
    out_rel[:, :3, 3] = fused
    return se3.chain(out_rel, start=P[0]), {"halves": halves, "graph": np.array(wg), "network": np.array(wn)}
