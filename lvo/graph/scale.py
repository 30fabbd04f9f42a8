"""The scale between the pose network's translations and the map.

Both networks are monocular, so each predicts up to an unknown scale.  The map's unit is the
depth network's (the depth-aided initializer seeds the landmarks with predicted depth and the
depth priors keep them there); a pose network trained jointly with it through the photometric
loss predicts translations in the same unit, and by default they enter the graph as predicted.

For networks trained apart, the pipeline measures the ratio between the geometry's relative
motions (PnP of tracked landmarks, in map units) and the network's: :func:`scale_ratio` is the
robust median of ``|t_geometry| / |t_network|`` over pairs, :class:`ScaleTracker` keeps it over a
sliding window.  With ``network_scale_frames: N`` (run config) the ratio over the first N
tracked frames is frozen and multiplies every network translation (the ``translation_scale``
argument of ``KeyframeGraph.add_window``); either way the measured ratio is reported.
Rotations are scale-free and are never touched.

Pairs whose motion is tiny (below ``min_norm`` in either estimate) carry no scale information
and are skipped; outliers are removed with a median-absolute-deviation test.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["scale_ratio", "scale_translation", "ScaleTracker"]


def _translations(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim >= 2 and a.shape[-2:] == (4, 4):
        a = a[..., :3, 3]
    if a.shape[-1] != 3:
        raise ValueError(f"expected translations (m, 3) or poses (m, 4, 4), got shape {np.shape(x)}")
    return a.reshape(-1, 3)


def scale_ratio(network, geometry, min_norm: float = 1e-3, mad_k: float = 3.0) -> float | None:
    """Robust scale ``s`` such that ``s * t_network ~ t_geometry``.

    ``network``, ``geometry``: the same m relative motions, as translations ``(m, 3)`` or relative
    poses ``(m, 4, 4)``.  Per pair ``r_k = |t_geometry,k| / |t_network,k|`` (pairs with a norm
    below ``min_norm`` or non-finite values are skipped); the ratios more than ``mad_k`` scaled
    MADs from their median are dropped and the median of the rest is returned.  ``None`` when no
    pair is usable.
    """
    tn, tg = _translations(network), _translations(geometry)
    if len(tn) != len(tg):
        raise ValueError(f"network ({len(tn)}) and geometry ({len(tg)}) need the same number of pairs")
    nn, ng = np.linalg.norm(tn, axis=1), np.linalg.norm(tg, axis=1)
    ok = np.isfinite(nn) & np.isfinite(ng) & (nn > min_norm) & (ng > min_norm)
    if not np.any(ok):
        return None
    r = ng[ok] / nn[ok]
    med = np.median(r)
    mad = 1.4826 * np.median(np.abs(r - med))
    if mad > 0:
        r = r[np.abs(r - med) <= mad_k * mad]
    return float(np.median(r))


def scale_translation(T, s: float) -> np.ndarray:
    """Relative pose(s) ``(..., 4, 4)`` with the translation multiplied by ``s`` (rotation unchanged)."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] *= float(s)
    return out


class ScaleTracker:
    """Sliding-window estimate of the network-to-map translation scale.

    ``observe(network, geometry)`` adds one relative motion seen by both (translations (3,) or
    poses (4, 4)); ``scale`` is :func:`scale_ratio` over the last ``window`` usable pairs, or
    ``default`` until ``min_pairs`` are in.  ``apply(T)`` scales network relative poses.
    """

    def __init__(self, window: int = 20, min_pairs: int = 3, min_norm: float = 1e-3, default: float = 1.0):
        self.window, self.min_pairs = int(window), int(min_pairs)
        self.min_norm, self.default = float(min_norm), float(default)
        self._net: deque = deque(maxlen=self.window)
        self._geo: deque = deque(maxlen=self.window)

    def observe(self, network, geometry) -> bool:
        """Add one pair; False (and nothing stored) when it carries no scale information."""
        tn, tg = _translations(network)[0], _translations(geometry)[0]
        if not (np.all(np.isfinite(tn)) and np.all(np.isfinite(tg))):
            return False
        if np.linalg.norm(tn) <= self.min_norm or np.linalg.norm(tg) <= self.min_norm:
            return False
        self._net.append(tn)
        self._geo.append(tg)
        return True

    def __len__(self) -> int:
        return len(self._net)

    @property
    def scale(self) -> float:
        if len(self._net) < self.min_pairs:
            return self.default
        s = scale_ratio(np.array(self._net), np.array(self._geo), self.min_norm)
        return self.default if s is None else s

    def apply(self, T) -> np.ndarray:
        return scale_translation(T, self.scale)
