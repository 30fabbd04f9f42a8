"""Layout of the synthetic street world: road cross-section, buildings, parked cars, poles, trees.

World frame = the first camera's frame (x right, y down, z forward); the road is the plane
``y = GROUND_Y`` (the camera rides 1.65 m above it, on the path at ``y = 0``).  Objects are
placed relative to the path (arc length ``s``, lateral offset ``l``, positive to the right) and a
placement is rejected when its footprint comes closer than its clearance to *any* part of the
path (so turns never run into geometry).

Primitives (all arrays, one row per object):

* boxes: ``centre`` (M, 3), ``yaw`` (M,) (rotation about +y; local x = across, local z = along
  the path), ``half`` (M, 3) half extents, ``kind`` (0 building, 1 car body, 2 car cabin),
  ``style`` (buildings: 0 brick, 1 plaster, 2 panels), ``tint`` (M, 3), ``win`` (M, 5) window
  grid (bay width, floor height, window width, window height, sill height), ``offset`` (M, 2)
  texture offset.
* cylinders (vertical): ``xz`` (C, 2), ``radius`` (C,), ``top`` (C,) y of the top, ``kind``
  (0 pole, 1 trunk), ``tint`` (C, 3).
* spheres (tree crowns): ``centre`` (S, 3), ``radius`` (S,), ``tint`` (S, 3).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .synth_path import StreetPath, fwd, right

logger = logging.getLogger(__name__)

GROUND_Y = 1.65  # camera height above the road; the road is y = +1.65 in the world frame

# road cross-section (lateral offsets, m; + = right of the path)
CENTRE_LINE = -1.6
EDGE_LINE_R = 1.75
EDGE_LINE_L = -4.95
CURB_R = 5.3
CURB_L = -7.0
SIDEWALK_W = 3.0
LINE_W = 0.15
DASH_ON, DASH_PERIOD = 3.0, 6.0


@dataclass
class Boxes:
    centre: np.ndarray
    yaw: np.ndarray
    half: np.ndarray
    kind: np.ndarray
    style: np.ndarray
    tint: np.ndarray
    win: np.ndarray
    offset: np.ndarray

    def __len__(self):
        return len(self.yaw)

    def corners(self) -> np.ndarray:
        """World corners (M, 8, 3); corner k has local sign bits (x: k&1, y: k&2, z: k&4)."""
        bits = np.array([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], np.float64) * 2 - 1
        loc = bits[None] * self.half[:, None, :]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        wx = c * loc[..., 0] + s * loc[..., 2]
        wz = -s * loc[..., 0] + c * loc[..., 2]
        return np.stack([wx, loc[..., 1], wz], -1) + self.centre[:, None, :]


@dataclass
class Cylinders:
    xz: np.ndarray
    radius: np.ndarray
    top: np.ndarray
    kind: np.ndarray
    tint: np.ndarray

    def __len__(self):
        return len(self.radius)

    def corners(self) -> np.ndarray:
        lo = np.stack([self.xz[:, 0] - self.radius, self.top, self.xz[:, 1] - self.radius], -1)
        hi = np.stack([self.xz[:, 0] + self.radius, np.full_like(self.top, GROUND_Y), self.xz[:, 1] + self.radius], -1)
        return _aabb_corners(lo, hi)


@dataclass
class Spheres:
    centre: np.ndarray
    radius: np.ndarray
    tint: np.ndarray

    def __len__(self):
        return len(self.radius)

    def corners(self) -> np.ndarray:
        r = self.radius[:, None]
        return _aabb_corners(self.centre - r, self.centre + r)


def _aabb_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    bits = np.array([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], bool)
    return np.where(bits[None], hi[:, None, :], lo[:, None, :])


def rect_distance(
    points: np.ndarray, centre: np.ndarray, yaw: float, half_across: float, half_along: float
) -> np.ndarray:
    """Distances (n,) from ground points (n, 2) to a yawed rectangle's footprint."""
    d = points - centre
    u = d @ right(yaw)
    v = d @ fwd(yaw)
    return np.hypot(np.maximum(np.abs(u) - half_across, 0.0), np.maximum(np.abs(v) - half_along, 0.0))


class StreetWorld:
    """The path and the objects of one synthetic sequence, deterministic for ``rng``.

    Args:
        rng: generator for the layout.
        path: the street path the layout follows.
        weak: weak-texture mode (uniform colours, one building style).
    """

    CLEAR_BUILDING_R = 6.0
    CLEAR_BUILDING_L = 7.5
    CLEAR_CAR = 3.1
    CLEAR_SMALL = 3.0

    def __init__(self, rng: np.random.Generator, path: StreetPath, weak: bool):
        self.path = path
        self.samples = path.samples(0.5)
        self.weak = weak
        self._rng = rng
        self._boxes: list[dict] = []
        self._cyl: list[dict] = []
        self._sph: list[dict] = []
        self._footprints: list[tuple[np.ndarray, float, float, float]] = []  # buildings (c, yaw, ha, hl)
        self._circles: list[tuple[np.ndarray, float]] = []
        self._fp: tuple[np.ndarray, ...] | None = None  # _footprints as arrays (c, yaw, ha, hl), cached
        for side in (1.0, -1.0):
            self._place_buildings(side)
        for side in (1.0, -1.0):
            self._place_cars(side)
        for side in (1.0, -1.0):
            self._place_poles(side)
            self._place_trees(side)
        self.boxes = Boxes(
            *[
                np.array([b[k] for b in self._boxes], np.float64).reshape(len(self._boxes), *shape)
                for k, shape in (
                    ("centre", (3,)),
                    ("yaw", ()),
                    ("half", (3,)),
                    ("kind", ()),
                    ("style", ()),
                    ("tint", (3,)),
                    ("win", (5,)),
                    ("offset", (2,)),
                )
            ]
        )
        self.boxes.kind = self.boxes.kind.astype(np.int64)
        self.boxes.style = self.boxes.style.astype(np.int64)
        self.cylinders = Cylinders(
            *[
                np.array([c[k] for c in self._cyl], np.float64).reshape(len(self._cyl), *shape)
                for k, shape in (("xz", (2,)), ("radius", ()), ("top", ()), ("kind", ()), ("tint", (3,)))
            ]
        )
        self.cylinders.kind = self.cylinders.kind.astype(np.int64)
        self.spheres = Spheres(
            *[
                np.array([c[k] for c in self._sph], np.float64).reshape(len(self._sph), *shape)
                for k, shape in (("centre", (3,)), ("radius", ()), ("tint", (3,)))
            ]
        )

    # ------------------------------------------------------------------ helpers
    def _clearance(self, centre, yaw, half_across, half_along) -> float:
        return float(rect_distance(self.samples, centre, yaw, half_across, half_along).min())

    def _circle_clearance(self, centre, radius) -> float:
        d = np.hypot(self.samples[:, 0] - centre[0], self.samples[:, 1] - centre[1])
        return float(d.min() - radius)

    def _free_of_buildings(self, centre, radius) -> bool:
        if not self._footprints:
            return True
        if self._fp is None or len(self._fp[0]) != len(self._footprints):
            self._fp = tuple(np.array(v) for v in zip(*self._footprints))
        c, yaw, ha, hl = self._fp
        d = centre[None, :] - c
        u = np.abs(d[:, 0] * np.cos(yaw) - d[:, 1] * np.sin(yaw)) - ha
        v = np.abs(d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)) - hl
        dist = np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))
        return bool(dist.min() >= radius + 0.3)

    def _free_of_circles(self, centre, radius) -> bool:
        if not self._circles:
            return True
        c = np.array([cc for cc, _ in self._circles])
        r = np.array([rr for _, rr in self._circles])
        return bool(np.all(np.hypot(c[:, 0] - centre[0], c[:, 1] - centre[1]) >= r + radius + 0.3))

    def _station(self, s: float, lateral: float):
        pts, th = self.path.locate(np.array([s]))
        return pts[0] + lateral * right(th[0]), float(th[0])

    # ------------------------------------------------------------------ placements
    def _place_buildings(self, side: float):
        rng = self._rng
        end = self.path.total_length
        s = float(rng.uniform(-4.0, 4.0))
        palette = np.array(
            [
                [0.72, 0.45, 0.35],
                [0.80, 0.74, 0.62],
                [0.62, 0.62, 0.64],
                [0.85, 0.80, 0.70],
                [0.55, 0.38, 0.30],
                [0.70, 0.72, 0.78],
                [0.78, 0.66, 0.50],
            ]
        )
        clear = self.CLEAR_BUILDING_R if side > 0 else self.CLEAR_BUILDING_L
        while s < end:
            if rng.random() < 0.12:
                s += float(rng.uniform(10.0, 25.0))
                continue
            width = float(rng.uniform(8.0, 25.0))
            depth = float(rng.uniform(8.0, 16.0))
            height = float(rng.uniform(5.0, 20.0))
            setback = float(rng.uniform(6.5, 14.0) if side > 0 else rng.uniform(8.5, 15.0))
            sc = max(s + width / 2, 0.0)
            for _ in range(3):
                c2, th = self._station(sc, side * (setback + depth / 2))
                if self._clearance(c2, th, depth / 2, width / 2) >= clear:
                    break
                width *= 0.7
                setback += 2.0
            else:
                s += width + float(rng.uniform(1.5, 8.0))
                continue
            # draw the same numbers in every mode, so weak texture keeps the layout
            style = int(rng.integers(0, 3))
            tint = palette[rng.integers(0, len(palette))] * rng.uniform(0.9, 1.1, 3)
            brick_tint = palette[[0, 4, 6][rng.integers(0, 3)]] * rng.uniform(0.9, 1.1, 3)
            if style == 0:
                tint = brick_tint
            if self.weak:
                style, tint = 1, palette[1]
            bay = float(rng.uniform(2.4, 3.6))
            floor = float(rng.uniform(2.9, 3.5))
            win = [
                bay,
                floor,
                bay * float(rng.uniform(0.35, 0.6)),
                floor * float(rng.uniform(0.4, 0.55)),
                floor * float(rng.uniform(0.25, 0.35)),
            ]
            self._boxes.append(
                dict(
                    centre=[c2[0], GROUND_Y - height / 2, c2[1]],
                    yaw=th,
                    half=[depth / 2, height / 2, width / 2],
                    kind=0,
                    style=style,
                    tint=tint,
                    win=win,
                    offset=rng.uniform(0, 50, 2),
                )
            )
            self._footprints.append((c2, th, depth / 2, width / 2))
            s += width + float(rng.uniform(1.5, 8.0))

    def _place_cars(self, side: float):
        rng = self._rng
        end = self.path.total_length
        s = float(rng.uniform(2.0, 12.0))
        lateral = 4.25 if side > 0 else -5.95
        colours = np.array(
            [
                [0.75, 0.1, 0.1],
                [0.1, 0.2, 0.6],
                [0.85, 0.85, 0.85],
                [0.15, 0.15, 0.15],
                [0.5, 0.5, 0.55],
                [0.2, 0.45, 0.25],
                [0.9, 0.75, 0.2],
                [0.35, 0.25, 0.2],
            ]
        )
        while s < end:
            if rng.random() < 0.3:
                s += float(rng.uniform(10.0, 30.0))
                continue
            length = float(rng.uniform(3.8, 4.6))
            width = float(rng.uniform(1.7, 1.9))
            body_h = float(rng.uniform(0.8, 1.0))
            cab_h = float(rng.uniform(0.45, 0.6))
            c2, th = self._station(s + length / 2, lateral)
            yaw = th + float(rng.uniform(-0.04, 0.04))
            if self._clearance(c2, yaw, width / 2, length / 2) >= self.CLEAR_CAR and self._free_of_buildings(
                c2, length / 2
            ):
                tint = colours[rng.integers(0, len(colours))]
                if self.weak:
                    tint = np.full(3, 0.6)
                self._boxes.append(
                    dict(
                        centre=[c2[0], GROUND_Y - body_h / 2, c2[1]],
                        yaw=yaw,
                        half=[width / 2, body_h / 2, length / 2],
                        kind=1,
                        style=0,
                        tint=tint,
                        win=[0, 0, 0, 0, 0],
                        offset=rng.uniform(0, 50, 2),
                    )
                )
                cab_len = length * float(rng.uniform(0.5, 0.6))
                back = float(rng.uniform(-0.15, 0.05)) * length
                cc = c2 + back * fwd(yaw)
                self._boxes.append(
                    dict(
                        centre=[cc[0], GROUND_Y - body_h - cab_h / 2, cc[1]],
                        yaw=yaw,
                        half=[width / 2 - 0.08, cab_h / 2, cab_len / 2],
                        kind=2,
                        style=0,
                        tint=tint,
                        win=[0, 0, 0, 0, 0],
                        offset=rng.uniform(0, 50, 2),
                    )
                )
                self._circles.append((c2, length / 2))
            s += length + float(rng.uniform(0.8, 6.0))

    def _place_poles(self, side: float):
        rng = self._rng
        end = self.path.total_length
        s = float(rng.uniform(3.0, 20.0))
        lateral = CURB_R + 0.4 if side > 0 else CURB_L - 0.4
        while s < end:
            c2, _ = self._station(s, lateral)
            r = float(rng.uniform(0.09, 0.13))
            if (
                self._circle_clearance(c2, r) >= self.CLEAR_SMALL + 0.5
                and self._free_of_buildings(c2, r)
                and self._free_of_circles(c2, r)
            ):
                self._cyl.append(
                    dict(xz=c2, radius=r, top=GROUND_Y - float(rng.uniform(6.0, 8.0)), kind=0, tint=np.full(3, 1.0))
                )
                self._circles.append((c2, r))
            s += float(rng.uniform(18.0, 35.0))

    def _place_trees(self, side: float):
        rng = self._rng
        end = self.path.total_length
        s = float(rng.uniform(0.0, 10.0))
        while s < end:
            if rng.random() < 0.4:
                s += float(rng.uniform(8.0, 20.0))
                continue
            lateral = float(rng.uniform(6.4, 7.2)) if side > 0 else float(rng.uniform(-9.0, -8.0))
            c2, _ = self._station(s, lateral)
            crown = float(rng.uniform(1.4, 2.0))
            trunk = float(rng.uniform(0.14, 0.22))
            cy = GROUND_Y - float(rng.uniform(3.6, 4.6))
            if (
                self._circle_clearance(c2, crown) >= self.CLEAR_SMALL
                and self._free_of_buildings(c2, crown)
                and self._free_of_circles(c2, trunk + 0.5)
            ):
                g = float(rng.uniform(0.8, 1.2))
                if self.weak:
                    g = 1.0
                self._cyl.append(dict(xz=c2, radius=trunk, top=cy, kind=1, tint=np.full(3, g)))
                self._sph.append(dict(centre=[c2[0], cy, c2[1]], radius=crown, tint=np.full(3, g)))
                self._circles.append((c2, trunk + 0.5))
            s += float(rng.uniform(9.0, 22.0))
