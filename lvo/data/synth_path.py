"""The camera path of the synthetic street world: straights and circular arcs on the ground.

The path lives in the ground plane of the world frame (the first camera's frame: x right,
y down, z forward), written as 2-D points ``(X, Z)``.  A heading ``theta`` points the
forward direction ``(sin theta, cos theta)``; the right-hand normal is ``(cos theta, -sin theta)``
(camera x).  Positive curvature turns right.  The path starts at the origin with heading 0, so
the first camera pose is the identity.

Lateral coordinates ``l`` are measured along the right-hand normal (positive = right of the
path, the camera's x), arc length ``s`` from the path start.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


def fwd(theta):
    """Forward unit vector(s) (..., 2) for heading(s) ``theta``."""
    return np.stack([np.sin(theta), np.cos(theta)], -1)


def right(theta):
    """Right-hand unit normal(s) (..., 2) for heading(s) ``theta``."""
    return np.stack([np.cos(theta), -np.sin(theta)], -1)


@dataclass
class Piece:
    """A straight (``kappa == 0``) or an arc of curvature ``kappa`` (1/m, > 0 turns right)."""

    p0: np.ndarray  # (2,) start point (X, Z)
    theta0: float  # heading at the start
    length: float  # arc length (m)
    kappa: float  # curvature
    s0: float  # arc length of the start along the whole path

    @property
    def centre(self) -> np.ndarray:
        return self.p0 + right(self.theta0) / self.kappa

    def point(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local arc length(s) (n,) in [0, length] -> points (n, 2) and headings (n,)."""
        s = np.asarray(s, dtype=np.float64)
        if self.kappa == 0.0:
            return self.p0 + s[..., None] * fwd(self.theta0), np.full(s.shape, self.theta0)
        th = self.theta0 + self.kappa * s
        return self.centre - right(th) / self.kappa, th

    @property
    def end(self) -> tuple[np.ndarray, float]:
        p, th = self.point(np.array([self.length]))
        return p[0], float(th[0])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo (2,), hi (2,)) of the piece."""
        pts, _ = self.point(np.linspace(0.0, self.length, 33))
        return pts.min(0), pts.max(0)

    def coords(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground points q (n, 2) -> (global arc length s, signed lateral l, distance) to this piece.

        Inside the piece's span the distance is ``|l|``; outside it is the distance to the
        nearer end point (and ``l`` carries that distance with the side's sign).
        """
        if self.kappa == 0.0:
            d0 = q[:, 0] - self.p0[0]
            d1 = q[:, 1] - self.p0[1]
            f = fwd(self.theta0)
            r = right(self.theta0)
            s = d0 * f[0] + d1 * f[1]
            lat = d0 * r[0] + d1 * r[1]
        else:
            c = self.centre
            v0 = q[:, 0] - c[0]
            v1 = q[:, 1] - c[1]
            rad = np.hypot(v0, v1)
            sg = np.sign(self.kappa)
            # the heading whose right normal points from the point on the arc away from ... :
            # q - c = right(theta) * (l - 1/kappa)  =>  right(theta) = -sign(kappa) (q - c) / r
            th = np.arctan2(sg * v1, -sg * v0)  # right(th) = (cos th, -sin th) = -sg v / r
            sweep = self.kappa * self.length
            dth = th - self.theta0
            mid = 0.5 * sweep
            dth = np.mod(dth - mid + np.pi, 2 * np.pi) - np.pi + mid
            s = dth / self.kappa
            lat = sg * (1.0 / abs(self.kappa) - rad)
        inside = (s >= 0.0) & (s <= self.length)
        dist = np.abs(lat)
        if not np.all(inside):
            sc = np.clip(s, 0.0, self.length)
            pe, _ = self.point(sc[~inside])
            de = np.hypot(q[~inside, 0] - pe[:, 0], q[~inside, 1] - pe[:, 1])
            dist = dist.copy()
            dist[~inside] = de
            lat = lat.copy()
            lat[~inside] = np.where(lat[~inside] >= 0, de, -de)
            s = sc
        return s + self.s0, lat, dist


class StreetPath:
    """A G1-continuous chain of straights and arcs from the origin, heading 0 (+z).

    Args:
        rng: the generator that draws piece lengths, radii and turn angles.
        length: the least total arc length to build (m).
        first_turn_big: make the first turn 90 to 115 degrees (else 25 to 75).
    """

    def __init__(self, rng: np.random.Generator, length: float, first_turn_big: bool):
        self.pieces: list[Piece] = []
        p = np.zeros(2)
        th = 0.0
        s = 0.0
        n_turn = 0
        self._add(Piece(p, th, float(rng.uniform(15.0, 45.0)), 0.0, s))
        while self.total_length < length:
            p, th = self.pieces[-1].end
            s = self.total_length
            big = first_turn_big if n_turn == 0 else rng.random() < 0.35
            ang = np.deg2rad(rng.uniform(90.0, 115.0) if big else rng.uniform(25.0, 75.0))
            radius = float(rng.uniform(14.0, 35.0))
            sign = 1.0 if rng.random() < 0.5 else -1.0
            placed = False
            for sg in (sign, -sign):
                arc = Piece(p, th, ang * radius, sg / radius, s)
                ep, eth = arc.end
                straight = Piece(ep, eth, float(rng.uniform(30.0, 110.0)), 0.0, s + arc.length)
                if self._clear(arc) and self._clear(straight):
                    self._add(arc)
                    self._add(straight)
                    placed = True
                    break
            if not placed:
                self._add(Piece(p, th, float(rng.uniform(30.0, 80.0)), 0.0, s))
            n_turn += 1
        lo, hi = zip(*(pc.bounds() for pc in self.pieces))
        self.lo = np.array(lo)
        self.hi = np.array(hi)

    def _add(self, piece: Piece):
        self.pieces.append(piece)

    @property
    def total_length(self) -> float:
        return sum(pc.length for pc in self.pieces)

    def _clear(self, piece: Piece, margin: float = 45.0, skip: float = 80.0) -> bool:
        """True if ``piece`` keeps ``margin`` from all the path older than ``skip`` metres before it."""
        pts, _ = piece.point(np.linspace(0.0, piece.length, max(2, int(piece.length / 2.0))))
        old = self.samples(2.0, upto=piece.s0 - skip)
        if len(old) == 0:
            return True
        d = np.hypot(pts[:, None, 0] - old[None, :, 0], pts[:, None, 1] - old[None, :, 1])
        return bool(d.min() > margin)

    def locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global arc length(s) (n,) -> points (n, 2) and headings (n,); clamps to the path."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        starts = np.array([pc.s0 for pc in self.pieces])
        idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self.pieces) - 1)
        pts = np.zeros((len(s), 2))
        th = np.zeros(len(s))
        for k in np.unique(idx):
            m = idx == k
            pc = self.pieces[k]
            pts[m], th[m] = pc.point(np.clip(s[m] - pc.s0, 0.0, pc.length))
        return pts, th

    def samples(self, step: float = 0.5, upto: float | None = None) -> np.ndarray:
        """Points (n, 2) along the path every ``step`` metres (up to arc length ``upto``)."""
        end = self.total_length if upto is None else min(upto, self.total_length)
        if end <= 0:
            return np.zeros((0, 2))
        pts, _ = self.locate(np.arange(0.0, end + 1e-9, step))
        return pts

    def coords(self, q: np.ndarray, reach: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground points q (n, 2) -> (s, l, distance) to the nearest piece.

        With ``reach``, a piece is only searched for points inside its bounding box grown by
        ``reach``: the result is exact wherever the nearest piece is within ``reach``, and
        elsewhere the distance returned is at least ``reach`` (``inf`` where no piece was searched).
        """
        q = np.asarray(q, dtype=np.float64)
        best_s = np.zeros(len(q))
        best_l = np.full(len(q), np.inf)
        best_d = np.full(len(q), np.inf)
        for k, pc in enumerate(self.pieces):
            sel: slice | np.ndarray
            if reach is None:
                sel = slice(None)
            else:
                lo, hi = self.lo[k] - reach, self.hi[k] + reach
                sel = np.nonzero((q[:, 0] >= lo[0]) & (q[:, 0] <= hi[0]) & (q[:, 1] >= lo[1]) & (q[:, 1] <= hi[1]))[0]
                if len(sel) == 0:
                    continue
            s, lat, d = pc.coords(q[sel])
            better = d < best_d[sel]
            best_s[sel] = np.where(better, s, best_s[sel])
            best_l[sel] = np.where(better, lat, best_l[sel])
            best_d[sel] = np.where(better, d, best_d[sel])
        return best_s, best_l, best_d
