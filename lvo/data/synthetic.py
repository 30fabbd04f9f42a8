"""Procedural KITTI-like street world, rendered by vectorised ray casting with exact depth.

One synthetic sequence (:class:`SyntheticSequence`) is a camera driving 1.65 m above a road
along a path of straights and arcs (:mod:`lvo.data.synth_path`) past buildings, parked cars,
poles and trees (:mod:`lvo.data.synth_world`).  Everything is deterministic for
``(seed, sequence index)``.

Conventions:

* World frame = the first camera's frame (x right, y down, z forward); ``poses[0]`` is exactly
  the identity; the road is the plane ``y = +1.65``.  ``poses[i]`` is ``T_w_i`` (camera to world).
* Depth is z in the camera frame (KITTI convention), exact to float32 for every pixel that
  hits a surface; sky pixels have depth 0 (= no value, as in a KITTI depth PNG).
* Textures are functions of the surface point (metric surface coordinates), filtered by the
  pixel footprint (mip-mapping); shading is Lambertian (depends on the surface normal and a
  fixed sun, never on the view), so a surface looks the same from every view.
* ``lighting="strong"`` adds per-frame image-space effects (exposure changes with clipping,
  glare blobs) from a per-frame deterministic generator, after rendering; depth is unaffected.
* Intrinsics are the KITTI colour camera's (1242x375) resized to the chosen resolution.

On disk (:func:`write_synthetic_dataset`) a dataset has KITTI odometry's layout, read back by
:class:`lvo.data.kitti.KittiOdometrySequence`::

    OUT/sequences/<NN>/image_2/000000.png  colour      OUT/sequences/<NN>/calib.txt  P0..P3, Tr
    OUT/sequences/<NN>/image_0/000000.png  gray        OUT/sequences/<NN>/times.txt  10 Hz
    OUT/sequences/<NN>/depth/000000.png    16-bit, metres x 256, 0 = none
    OUT/poses/<NN>.txt                     T_w_i, 12 numbers a line
"""

from __future__ import annotations

import concurrent.futures
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, int_in_range
from ..fileio import atomic_write_png, atomic_write_text
from ..geometry.camera import Intrinsics
from ..outdir import StagedFolder, check_output_folder
from .frames import Frame, check_size, encode_depth_png
from .synth_path import StreetPath
from .synth_texture import Texture, make_textures
from .synth_world import (
    CENTRE_LINE,
    CURB_L,
    CURB_R,
    DASH_ON,
    DASH_PERIOD,
    EDGE_LINE_L,
    EDGE_LINE_R,
    GROUND_Y,
    LINE_W,
    SIDEWALK_W,
    StreetWorld,
)
from .trajectory import Trajectory, write_kitti

KITTI_INTRINSICS = Intrinsics(721.5377, 721.5377, 609.5593, 172.854, 1242, 375)
STEREO_BASELINE = 0.54  # m, for P1/P3 in calib.txt
FRAME_RATE = 10.0
TEXTURES = ("normal", "weak")
LIGHTINGS = ("normal", "strong")
CULL_DISTANCE = 100.0  # objects farther than this (m) are not drawn
GROUND_DISTANCE = 120.0  # the ground ends (sky) beyond this depth (m)
MAX_SEQUENCE = 99
# Bounds checked before anything is allocated.  The renderer holds about 300 bytes per pixel
# (measured at 512x1664), so a 4096x4096 frame needs about 5 GB; 4096 is 3.3x KITTI's width.
MAX_SIDE = 4096
MAX_FRAMES = 100_000
DATASET_NAMES = ("sequences", "poses")  # the top level of a dataset: what --overwrite may replace
_PATH_REACH = 14.0  # beyond this lateral distance the ground is verge whichever piece is nearest

_SUN = np.array([-0.35, -0.85, 0.40]) / np.linalg.norm([-0.35, -0.85, 0.40])
_AMBIENT, _DIFFUSE = 0.55, 0.5
_EDGES = np.array([(a, a | (1 << k)) for a in range(8) for k in range(3) if not a & (1 << k)])


def validate_options(frames, height, width, texture: str, lighting: str, seed=0) -> tuple[int, int, int, int]:
    """Check the options of a synthetic dataset; returns (frames, height, width, seed).

    Raises InputError naming the bad option.
    """
    h, w = check_size(height, width)
    h = int_in_range(h, 1, MAX_SIDE, "height", "--height")
    w = int_in_range(w, 1, MAX_SIDE, "width", "--width")
    n = int_in_range(frames, 1, MAX_FRAMES, "frames", "--frames")
    if texture not in TEXTURES:
        raise InputError(f"unknown texture {texture!r} (choose from {', '.join(TEXTURES)})", "--texture")
    if lighting not in LIGHTINGS:
        raise InputError(f"unknown lighting {lighting!r} (choose from {', '.join(LIGHTINGS)})", "--lighting")
    try:
        sd = int(seed)
        if sd != float(seed) or sd < 0:
            raise ValueError
    except (TypeError, ValueError):
        raise InputError(f"seed must be a non-negative integer, got {seed!r}", "--seed") from None
    return n, h, w, sd


def parse_sequences(spec: str) -> list[int]:
    """``"00-10"`` (inclusive range), ``"09,10"`` (list) or ``"9"`` -> sorted unique indices 0..99."""
    text = str(spec).strip()
    out: list[int] = []
    try:
        if not text:
            raise ValueError
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo_text, hi_text = part.split("-")
                lo, hi = int(lo_text), int(hi_text)
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise InputError(f"bad sequence spec {spec!r} (use e.g. 00-10, 09,10 or 5)", "--sequences") from None
    for q in out:
        if not 0 <= q <= MAX_SEQUENCE:
            raise InputError(f"sequence index {q} out of range 0..{MAX_SEQUENCE}", "--sequences")
    return sorted(set(out))


def sequence_name(index: int) -> str:
    return f"{int(index):02d}"


# --------------------------------------------------------------------------- motion
def _smooth(rng: np.random.Generator, n: int, periods: tuple[float, float], k: int = 3) -> np.ndarray:
    """A smooth signal (n,) in [-1, 1]: a sum of k sinusoids with random periods (frames) and phases."""
    i = np.arange(n, dtype=np.float64)
    per = rng.uniform(*periods, k)
    amp = rng.uniform(0.5, 1.0, k)
    ph = rng.uniform(0, 2 * np.pi, k)
    sig = (amp[:, None] * np.sin(2 * np.pi * i[None] / per[:, None] + ph[:, None])).sum(0)
    return sig / amp.sum()


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 2] = s
    R[..., 1, 1] = 1
    R[..., 2, 0] = -s
    R[..., 2, 2] = c
    return R


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0] = 1
    R[..., 1, 1] = c
    R[..., 1, 2] = -s
    R[..., 2, 1] = s
    R[..., 2, 2] = c
    return R


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1
    return R


def _box_cover(x, f, lo, hi):
    """Fraction of the pixel footprint [x - f/2, x + f/2] inside [lo, hi] (box filter)."""
    return np.clip((np.minimum(x + 0.5 * f, hi) - np.maximum(x - 0.5 * f, lo)) / f, 0.0, 1.0)


def _periodic_cover(x, f, period, lo, width):
    """Box-filtered coverage of the pulse train [k*period + lo, k*period + lo + width]."""

    def cum(y):
        k = np.floor(y / period)
        return k * width + np.clip(y - k * period - lo, 0.0, width)

    return (cum(x + 0.5 * f) - cum(x - 0.5 * f)) / f


def _lambert(n: np.ndarray, ambient: float = _AMBIENT, diffuse: float = _DIFFUSE) -> np.ndarray:
    """Normals (n, 3) (world) -> Lambertian shade factors (n,) float32 (fixed sun, no view term)."""
    return (np.float32(ambient) + np.float32(diffuse) * np.maximum(n @ _SUN.astype(n.dtype), 0)).astype(np.float32)


# --------------------------------------------------------------------------- renderer
class StreetRenderer:
    """Ray caster for a :class:`StreetWorld` at one resolution.

    Args:
        world: the layout.
        intrinsics: camera at the output resolution.
        textures: from :func:`lvo.data.synth_texture.make_textures`.
        weak: weak-texture mode (low-contrast markings and windows).
    """

    def __init__(self, world: StreetWorld, intrinsics: Intrinsics, textures: dict[str, Texture], weak: bool):
        self.world = world
        self.K = intrinsics.K
        self.H, self.W = intrinsics.height, intrinsics.width
        self.tex = textures
        self.weak = weak
        self.fpx = 0.5 * (intrinsics.fx + intrinsics.fy)
        v, u = np.mgrid[0 : self.H, 0 : self.W].astype(np.float64)
        self.rays = np.stack(
            [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1
        ).astype(np.float32)  # (H, W, 3), z = 1
        self.ray_len = np.linalg.norm(self.rays, axis=-1).reshape(-1)
        w = world
        self._corners = [w.boxes.corners(), w.cylinders.corners(), w.spheres.corners()]
        self._xz = [w.boxes.centre[:, [0, 2]], w.cylinders.xz, w.spheres.centre[:, [0, 2]]]
        self._size = [np.linalg.norm(w.boxes.half[:, [0, 2]], axis=1), w.cylinders.radius, w.spheres.radius]
        self.n_box, self.n_cyl = len(w.boxes), len(w.cylinders)
        f32 = np.float32
        bx = w.boxes
        self._box_c = bx.centre.astype(f32)
        self._box_cos, self._box_sin = np.cos(bx.yaw).astype(f32), np.sin(bx.yaw).astype(f32)
        self._box_half = bx.half.astype(f32)
        self._box_tint = bx.tint.astype(f32)
        self._box_win = bx.win.astype(f32)
        self._box_off = bx.offset.astype(f32)
        self._box_bottom = (GROUND_Y - (bx.centre[:, 1] + bx.half[:, 1])).astype(f32)

    # ------------------------------------------------------------------ visibility
    def _screen_rects(self, corners_world: np.ndarray, C: np.ndarray, R: np.ndarray, near: float = 0.05):
        """Image rectangles (r0, r1, c0, c1) (M, 4) covering the convex hulls of corner sets."""
        pc = (corners_world - C) @ R  # camera coordinates (M, 8, 3)
        a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]
        za, zb = a[..., 2] - near, b[..., 2] - near
        cross = za * zb < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, za / (za - zb), 0.0)
        pe = a + s[..., None] * (b - a)
        pts = np.concatenate([pc, pe], 1)
        ok = np.concatenate([pc[..., 2] >= near, cross], 1)
        z = np.where(ok, pts[..., 2], 1.0)
        u = self.K[0, 0] * pts[..., 0] / z + self.K[0, 2]
        v = self.K[1, 1] * pts[..., 1] / z + self.K[1, 2]
        big = 1e9
        umin = np.where(ok, u, big).min(1)
        umax = np.where(ok, u, -big).max(1)
        vmin = np.where(ok, v, big).min(1)
        vmax = np.where(ok, v, -big).max(1)
        c0 = np.clip(np.floor(umin), 0, self.W).astype(np.int64)
        c1 = np.clip(np.ceil(umax) + 1, 0, self.W).astype(np.int64)
        r0 = np.clip(np.floor(vmin), 0, self.H).astype(np.int64)
        r1 = np.clip(np.ceil(vmax) + 1, 0, self.H).astype(np.int64)
        vis = ok.any(1) & (c1 > c0) & (r1 > r0)
        return np.stack([r0, r1, c0, c1], 1), vis

    # ------------------------------------------------------------------ intersections
    @staticmethod
    def _hit_box(D, c, yaw, half):
        """Rays D (h, w, 3) from the origin vs an oriented box (centre c relative to the camera)."""
        cs, sn = np.cos(yaw), np.sin(yaw)
        o = (-(cs * c[0] - sn * c[2]), -c[1], -(sn * c[0] + cs * c[2]))
        dl = (cs * D[..., 0] - sn * D[..., 2], D[..., 1], sn * D[..., 0] + cs * D[..., 2])
        tn = None
        tf = None
        for k in range(3):
            inv = 1.0 / dl[k]
            t1 = (-half[k] - o[k]) * inv
            t2 = (half[k] - o[k]) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            tn = lo if tn is None else np.maximum(tn, lo)
            tf = hi if tf is None else np.minimum(tf, hi)
        return np.where((tn <= tf) & (tn > 0), tn, np.float32(np.inf))

    @staticmethod
    def _hit_cylinder(D, cx, cz, r, y_top, y_bot):
        dx, dz = D[..., 0], D[..., 2]
        a = dx * dx + dz * dz
        b = dx * cx + dz * cz
        c = cx * cx + cz * cz - r * r
        disc = b * b - a * c
        t = (b - np.sqrt(np.maximum(disc, 0))) / np.maximum(a, np.float32(1e-12))
        y = t * D[..., 1]
        return np.where((disc > 0) & (t > 0) & (y >= y_top) & (y <= y_bot), t, np.float32(np.inf))

    @staticmethod
    def _hit_sphere(D, c, r):
        a = (D * D).sum(-1)
        b = D[..., 0] * c[0] + D[..., 1] * c[1] + D[..., 2] * c[2]
        cc = c @ c - r * r
        disc = b * b - a * cc
        t = (b - np.sqrt(np.maximum(disc, 0))) / a
        return np.where((disc > 0) & (t > 0), t, np.float32(np.inf))

    # ------------------------------------------------------------------ main
    def render(self, T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera pose T_w_c (4, 4) -> (rgb float32 (H, W, 3) in [0, 1], depth float32 (H, W), 0 = sky)."""
        R = np.asarray(T_w_c[:3, :3], np.float64)
        C = np.asarray(T_w_c[:3, 3], np.float64)
        D = self.rays @ R.T.astype(np.float32)  # world-oriented ray directions (H, W, 3)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            dy = D[..., 1]
            tg = np.where(dy > 1e-6, (GROUND_Y - C[1]) / dy, np.inf).astype(np.float32)
            tg[tg > GROUND_DISTANCE] = np.inf
            depth = tg
            pid = np.where(np.isfinite(tg), 0, -1).astype(np.int32)
            self._draw_objects(D, C, R, depth, pid)
            rgb = self._shade(D, C, depth, pid)
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        return rgb, depth

    def _draw_objects(self, D, C, R, depth, pid):
        w = self.world
        f32 = np.float32
        base = [1, 1 + self.n_box, 1 + self.n_box + self.n_cyl]
        for kind in range(3):
            if len(self._xz[kind]) == 0:
                continue
            dist = np.hypot(self._xz[kind][:, 0] - C[0], self._xz[kind][:, 1] - C[2]) - self._size[kind]
            idx = np.nonzero(dist < CULL_DISTANCE)[0]
            if len(idx) == 0:
                continue
            rects, vis = self._screen_rects(self._corners[kind][idx], C, R)
            for j, (r0, r1, c0, c1) in zip(idx[vis], rects[vis]):
                Ds = D[r0:r1, c0:c1]
                # float32 throughout: camera-relative coordinates keep it exact to ~1e-5 m
                if kind == 0:
                    t = self._hit_box(Ds, (w.boxes.centre[j] - C).astype(f32), f32(w.boxes.yaw[j]), self._box_half[j])
                elif kind == 1:
                    cx, cz = (w.cylinders.xz[j] - C[[0, 2]]).astype(f32)
                    t = self._hit_cylinder(
                        Ds, cx, cz, f32(w.cylinders.radius[j]), f32(w.cylinders.top[j] - C[1]), f32(GROUND_Y - C[1])
                    )
                else:
                    t = self._hit_sphere(Ds, (w.spheres.centre[j] - C).astype(f32), f32(w.spheres.radius[j]))
                sub = depth[r0:r1, c0:c1]
                closer = t < sub
                np.copyto(sub, t, where=closer, casting="unsafe")
                np.copyto(pid[r0:r1, c0:c1], base[kind] + j, where=closer)

    def _shade(self, D, C, depth, pid):
        H, W = self.H, self.W
        Df = D.reshape(-1, 3)
        t = depth.reshape(-1)
        ids = pid.reshape(-1)
        out = np.empty((H * W, 3), np.float32)
        sky = np.nonzero(ids < 0)[0]
        out[sky] = self._shade_sky(Df[sky])
        g = np.nonzero(ids == 0)[0]
        if len(g):
            out[g] = self._shade_ground(Df[g], t[g], C, self.ray_len[g])
        nb, nc = self.n_box, self.n_cyl
        sel = np.nonzero((ids >= 1) & (ids < 1 + nb))[0]
        if len(sel):
            out[sel] = self._shade_boxes(Df[sel], t[sel], C, ids[sel] - 1, self.ray_len[sel])
        sel = np.nonzero((ids >= 1 + nb) & (ids < 1 + nb + nc))[0]
        if len(sel):
            out[sel] = self._shade_cylinders(Df[sel], t[sel], C, ids[sel] - 1 - nb, self.ray_len[sel])
        sel = np.nonzero(ids >= 1 + nb + nc)[0]
        if len(sel):
            out[sel] = self._shade_spheres(Df[sel], t[sel], C, ids[sel] - 1 - nb - nc, self.ray_len[sel])
        return np.clip(out, 0.0, 1.0).reshape(H, W, 3)

    def _lambert(self, n):
        # weak texture: flat, overcast light as well as low-contrast surfaces
        return _lambert(n, 0.8, 0.2) if self.weak else _lambert(n)

    def _footprint(self, t, ray_len, cos):
        return t * ray_len / self.fpx / np.maximum(np.abs(cos), 0.12)

    # ------------------------------------------------------------------ materials
    def _shade_sky(self, d):
        n = np.linalg.norm(d, axis=1)
        e = -d[:, 1] / n
        az = np.arctan2(d[:, 0], d[:, 2])
        k = np.clip(e / 0.35, 0.0, 1.0)[:, None]
        horizon = np.array([0.86, 0.89, 0.93], np.float32)
        zenith = np.array([0.42, 0.60, 0.88], np.float32)
        col = horizon + k * (zenith - horizon)
        cl = self.tex["clouds"].sample(az / (2 * np.pi), e * 1.5, np.full(len(e), 1.0 / 256))[:, :1]
        cl = cl * np.clip(e * 6.0, 0.0, 1.0)[:, None]
        return col + cl * (0.97 - col)

    def _shade_ground(self, d, t, C, ray_len):
        x = C[0] + t * d[:, 0]
        z = C[2] + t * d[:, 2]
        f = self._footprint(t, ray_len, d[:, 1] / ray_len)
        s, lat, _ = self.world.path.coords(np.stack([x, z], 1), reach=_PATH_REACH)
        tex = self.tex
        w_road = _box_cover(lat, f, CURB_L, CURB_R)
        w_walk = _box_cover(lat, f, CURB_R, CURB_R + SIDEWALK_W) + _box_cover(lat, f, CURB_L - SIDEWALK_W, CURB_L)
        w_verge = np.clip(1.0 - w_road - w_walk, 0.0, 1.0)
        col = np.zeros((len(t), 3), np.float32)
        for wgt, name in ((w_road, "asphalt"), (w_walk, "sidewalk"), (w_verge, "verge")):
            m = np.nonzero(wgt > 0)[0]
            if len(m):
                col[m] += wgt[m, None] * tex[name].sample(x[m], z[m], f[m])
        # lane markings (in path coordinates) and curbs
        mark = np.zeros(len(t))
        near = np.nonzero((lat > EDGE_LINE_L - 0.5) & (lat < EDGE_LINE_R + 0.5))[0]
        if len(near):
            ln, fn, sn = lat[near], f[near], s[near]
            m = _box_cover(ln, fn, EDGE_LINE_R - LINE_W / 2, EDGE_LINE_R + LINE_W / 2)
            m += _box_cover(ln, fn, EDGE_LINE_L - LINE_W / 2, EDGE_LINE_L + LINE_W / 2)
            dash = _periodic_cover(sn, fn, DASH_PERIOD, 0.0, DASH_ON)
            m += _box_cover(ln, fn, CENTRE_LINE - LINE_W / 2, CENTRE_LINE + LINE_W / 2) * dash
            mark[near] = np.clip(m, 0, 1)
        curb = _box_cover(lat, f, CURB_R, CURB_R + 0.2) + _box_cover(lat, f, CURB_L - 0.2, CURB_L)
        white = 0.42 if self.weak else 0.9
        m = (mark * 0.95)[:, None].astype(np.float32)
        col = col * (1 - m) + m * np.array([white, white, white * 0.97], np.float32)
        cb = (curb * 0.8)[:, None].astype(np.float32)
        col = col * (1 - cb) + cb * np.float32(0.7)
        return col * np.float32(self._lambert(np.array([[0.0, -1.0, 0.0]]))[0])

    def _shade_boxes(self, d, t, C, j, ray_len):
        bx = self.world.boxes
        f32 = np.float32
        p = d * t[:, None]
        q = p - (self._box_c - C.astype(f32))[j]
        cs, sn = self._box_cos[j], self._box_sin[j]
        half = self._box_half[j]
        lx = cs * q[:, 0] - sn * q[:, 2]
        ly = q[:, 1]
        lz = sn * q[:, 0] + cs * q[:, 2]
        rx, ry, rz = np.abs(lx) / half[:, 0], np.abs(ly) / half[:, 1], np.abs(lz) / half[:, 2]
        ax0 = (rx >= ry) & (rx >= rz)  # faces across the path (normal along local x)
        top = ~ax0 & (ry >= rz)  # roofs / car tops (bottoms are never seen)
        ax2 = ~ax0 & ~top
        nlx = np.where(ax0, np.sign(lx), f32(0))
        nlz = np.where(ax2, np.sign(lz), f32(0))
        nw = np.stack([cs * nlx + sn * nlz, np.where(top, np.sign(ly), f32(0)), -sn * nlx + cs * nlz], 1)
        cos = (nw * d).sum(1) / ray_len
        f = self._footprint(t, ray_len, cos)
        height = f32(GROUND_Y - C[1]) - p[:, 1]  # above the road
        along = np.where(ax0, lz + half[:, 2], lx + half[:, 0])
        face_w = np.where(ax0, 2 * half[:, 2], 2 * half[:, 0])
        off = self._box_off[j]
        kind = bx.kind[j]
        col = np.empty((len(t), 3), np.float32)
        tint = self._box_tint[j]
        tex = self.tex
        # buildings: walls with windows; roofs
        m = np.nonzero((kind == 0) & ~top)[0]
        if len(m):
            style = bx.style[j[m]]
            am, bm, fm = along[m], height[m], f[m]
            wall = np.empty((len(m), 3), np.float32)
            for k, name in enumerate(("brick", "plaster", "panel")):
                mk = np.nonzero(style == k)[0]
                if len(mk):
                    wall[mk] = tex[name].sample(am[mk] + off[m[mk], 0], bm[mk] + off[m[mk], 1], fm[mk])
            wall *= tint[m]
            bay, flh, ww, wh, sill = self._box_win[j[m]].T
            nbay = np.maximum(np.floor((face_w[m] - 1.0) / bay), 0)
            a = am - 0.5 * (face_w[m] - nbay * bay)
            rng_cov = _box_cover(a, fm, 0.0, nbay * bay) * _box_cover(bm, fm, 0.0, 2 * half[m, 1] - 0.7)
            fr = f32(0.09)
            ca, cb = _periodic_cover(a, fm, bay, 0.5 * (bay - ww), ww), _periodic_cover(bm, fm, flh, sill, wh)
            glass_c = ca * cb * rng_cov
            fa = _periodic_cover(a, fm, bay, 0.5 * (bay - ww) - fr, ww + 2 * fr)
            fb = _periodic_cover(bm, fm, flh, sill - fr, wh + 2 * fr)
            frame_c = fa * fb * rng_cov
            glass = tex["glass"].sample(am + off[m, 1], bm, fm)
            frame_col = f32(0.85)
            if self.weak:  # windows barely stand out
                glass = 0.8 * wall + 0.2 * glass
                frame_col = wall * f32(1.05)
            gc = glass_c[:, None]
            fc = np.clip(frame_c - glass_c, 0, 1)[:, None]
            col[m] = wall * (1 - gc - fc) + fc * frame_col + gc * glass
        m = np.nonzero((kind == 0) & top)[0]
        if len(m):
            col[m] = tex["roof"].sample(lx[m], lz[m], f[m])
        # car bodies: paint, dark bottom band (wheels, bumpers)
        m = np.nonzero(kind == 1)[0]
        if len(m):
            tm = top[m]
            a = np.where(tm, lx[m], along[m])
            b = np.where(tm, lz[m], height[m])
            paint = tex["paint"].sample(a + off[m, 0], b + off[m, 1], f[m]) * tint[m]
            band = (_box_cover(height[m], f[m], -1.0, 0.32) * ~tm)[:, None]
            dark = 0.7 * paint + 0.03 if self.weak else f32(0.07)
            col[m] = paint * (1 - band) + band * dark
        # car cabins: glass sides with pillars, painted roof
        m = np.nonzero(kind == 2)[0]
        if len(m):
            paint = tex["paint"].sample(lx[m] + off[m, 0], lz[m] + off[m, 1], f[m]) * tint[m]
            glass = tex["glass"].sample(along[m] + off[m, 0], height[m], f[m]) * f32(0.8)
            if self.weak:
                glass = 0.6 * paint + 0.4 * glass
            bottom = self._box_bottom[j[m]]  # cabin bottom height above the road
            gcov = (
                _box_cover(along[m], f[m], 0.12, face_w[m] - 0.12)
                * _box_cover(height[m], f[m], bottom + 0.06, bottom + 2 * half[m, 1] - 0.06)
                * ~top[m]
            )
            gcov = gcov[:, None]
            col[m] = paint * (1 - gcov) + gcov * glass
        return col * self._lambert(nw)[:, None]

    def _shade_cylinders(self, d, t, C, j, ray_len):
        cy = self.world.cylinders
        p = d * t[:, None]
        qx = p[:, 0] - (cy.xz[j, 0] - C[0])
        qz = p[:, 2] - (cy.xz[j, 1] - C[2])
        r = cy.radius[j]
        n = np.stack([qx / r, np.zeros_like(qx), qz / r], 1)
        f = self._footprint(t, ray_len, (n * d).sum(1) / ray_len)
        a = np.arctan2(qz, qx) * r + 7.0 * j
        b = GROUND_Y - (C[1] + p[:, 1])
        col = np.zeros((len(t), 3), np.float32)
        kind = cy.kind[j]
        for k, name in ((0, "metal"), (1, "bark")):
            m = np.nonzero(kind == k)[0]
            if len(m):
                col[m] = self.tex[name].sample(a[m], b[m], f[m]) * cy.tint[j[m]].astype(np.float32)
        return col * self._lambert(n)[:, None]

    def _shade_spheres(self, d, t, C, j, ray_len):
        sp = self.world.spheres
        p = d * t[:, None]
        q = p - (sp.centre[j] - C)
        n = q / sp.radius[j][:, None]
        f = self._footprint(t, ray_len, (n * d).sum(1) / ray_len)
        w = (n * n).astype(np.float32)
        tex = self.tex["leaves"]
        off = 11.0 * j
        col = (
            w[:, 2:3] * tex.sample(q[:, 0] + off, q[:, 1], f)
            + w[:, 0:1] * tex.sample(q[:, 2] + off, q[:, 1], f)
            + w[:, 1:2] * tex.sample(q[:, 0] + off, q[:, 2], f)
        )
        occl = (0.75 - 0.25 * n[:, 1]).astype(np.float32)[:, None]  # darker underneath
        return col * sp.tint[j].astype(np.float32) * occl * self._lambert(n)[:, None]


# --------------------------------------------------------------------------- lighting
def strong_lighting(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-frame hard lighting on an image (H, W, 3) float in [0, 1]: exposure, glare, clipping."""
    H, W = rgb.shape[:2]
    gain = float(np.exp(rng.normal(0.2, 0.3)))
    img = rgb * gain + float(rng.uniform(-0.05, 0.1))
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    for _ in range(int(rng.integers(1, 4))):
        cu, cv = rng.uniform(0, W), rng.uniform(-0.2 * H, 0.7 * H)
        sig = rng.uniform(0.05, 0.3) * W
        amp = rng.uniform(0.3, 1.0)
        blob = np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sig * sig)).astype(np.float32)
        img = img + amp * blob[..., None] * np.array([1.0, 0.95, 0.8], np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- sequences
class SyntheticSequence:
    """One synthetic street sequence, rendered on demand (no disk).

    Args:
        seq_index: sequence index (0..99); different indices give different paths and layouts.
        frames: number of frames N.
        height, width: output resolution.
        texture: "normal" or "weak" (low-contrast, repetitive surfaces).
        lighting: "normal" or "strong" (per-frame exposure changes, glare, clipping).
        seed: world seed.

    Attributes:
        poses: (N, 4, 4) T_w_i, ``poses[0]`` = identity.
        times: (N,) seconds at 10 Hz.
        intrinsics: :class:`Intrinsics` at (height, width).
        name: two-digit sequence name.
    """

    def __init__(
        self,
        seq_index: int,
        frames: int,
        height: int = 128,
        width: int = 416,
        texture: str = "normal",
        lighting: str = "normal",
        seed: int = 0,
    ):
        frames, height, width, seed = validate_options(frames, height, width, texture, lighting, seed)
        if not 0 <= int(seq_index) <= MAX_SEQUENCE:
            raise InputError(f"sequence index {seq_index} out of range 0..{MAX_SEQUENCE}", "--sequences")
        self.index = int(seq_index)
        self.name = sequence_name(self.index)
        self.frames = frames
        self.texture, self.lighting, self.seed = texture, lighting, seed
        self.intrinsics = KITTI_INTRINSICS.resized(width, height)
        self.times = np.arange(frames) / FRAME_RATE
        rng = np.random.default_rng([seed, self.index, 1])
        # speed (m per frame) varies smoothly within [0.55, 1.45]
        base = rng.uniform(0.85, 1.15)
        spd = base + (0.45 - abs(base - 1.0)) * _smooth(rng, max(frames - 1, 1), (60.0, 300.0))
        s = np.concatenate([[0.0], np.cumsum(spd[: frames - 1])])
        self.path = StreetPath(rng, s[-1] + CULL_DISTANCE + 30.0, first_turn_big=(self.index % 2 == 1))
        pts, th = self.path.locate(s)
        pitch = np.deg2rad(0.3) * _smooth(rng, frames, (20.0, 80.0))
        roll = np.deg2rad(0.3) * _smooth(rng, frames, (20.0, 80.0))
        pitch -= pitch[0]
        roll -= roll[0]
        R = _rot_y(th - th[0]) @ _rot_x(pitch) @ _rot_z(roll)
        poses = np.tile(np.eye(4), (frames, 1, 1))
        poses[:, :3, :3] = R
        poses[:, 0, 3] = pts[:, 0]
        poses[:, 2, 3] = pts[:, 1]
        poses[0] = np.eye(4)
        self.poses = poses
        self.arc_length = s
        self.world = StreetWorld(np.random.default_rng([seed, self.index, 2]), self.path, texture == "weak")
        self.renderer = StreetRenderer(
            self.world, self.intrinsics, make_textures(seed, texture == "weak"), texture == "weak"
        )

    def __len__(self) -> int:
        return self.frames

    @property
    def trajectory(self) -> Trajectory:
        return Trajectory(self.poses.copy(), self.times.copy(), self.name)

    def render_float(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i -> (rgb float32 (H, W, 3) in [0, 1], depth float32 (H, W), metres, 0 = sky)."""
        if not 0 <= i < self.frames:
            raise IndexError(i)
        rgb, depth = self.renderer.render(self.poses[i])
        if self.lighting == "strong":
            rgb = strong_lighting(rgb, np.random.default_rng([self.seed, self.index, int(i), 99]))
        return rgb, depth

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i -> (rgb uint8 (H, W, 3), depth float32 (H, W) z in metres, 0 = sky)."""
        rgb, depth = self.render_float(i)
        return (rgb * 255.0 + 0.5).astype(np.uint8), depth

    def frame(self, i: int) -> Frame:
        """Frame i as a :class:`lvo.data.frames.Frame` (with ground-truth depth)."""
        rgb, depth = self.render(i)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        return Frame(
            int(i),
            float(self.times[i]),
            rgb.astype(np.float32) / 255.0,
            gray,
            self.intrinsics,
            f"synthetic:{self.name}:{i:06d}",
            depth,
        )


def calib_text(intr: Intrinsics, baseline: float = STEREO_BASELINE) -> str:
    """KITTI odometry calib.txt: P0..P3 (3x4, 12 numbers each) and an identity Tr."""
    K = intr.K
    lines = []
    for k, tx in enumerate((0.0, -intr.fx * baseline, 0.0, -intr.fx * baseline)):
        P = np.hstack([K, np.array([[tx], [0.0], [0.0]])])
        lines.append(f"P{k}: " + " ".join(f"{v:.12e}" for v in P.ravel()))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].ravel()))
    return "\n".join(lines) + "\n"


def write_synthetic_dataset(
    out: str | Path,
    sequences: list[int],
    frames: int,
    height: int = 128,
    width: int = 416,
    texture: str = "normal",
    lighting: str = "normal",
    seed: int = 0,
    progress: bool = True,
    overwrite: bool = False,
) -> list[Path]:
    """Render sequences into ``out`` in KITTI odometry layout; returns the sequence folders.

    All options and the output folder are checked before anything is written: a non-empty
    ``out`` is refused unless ``overwrite``.  The dataset is written into a staging folder
    beside ``out`` and moved into place when complete (:class:`lvo.outdir.StagedFolder`), so
    ``out`` is never partial nor mixed with an older dataset; with ``overwrite`` the old one is
    replaced only once the new one is complete.
    """
    frames, height, width, seed = validate_options(frames, height, width, texture, lighting, seed)
    seqs = [int(q) for q in sequences]
    if not seqs:
        raise InputError("no sequences given", "--sequences")
    for q in seqs:
        if not 0 <= q <= MAX_SEQUENCE:
            raise InputError(f"sequence index {q} out of range 0..{MAX_SEQUENCE}", "--sequences")
    check_output_folder(out, overwrite, own_names=DATASET_NAMES)
    try:
        with StagedFolder(out, overwrite, own_names=DATASET_NAMES) as staging:
            rel = _write_dataset(staging, seqs, frames, height, width, texture, lighting, seed, progress)
    except OSError as exc:  # a full disk, a folder made read-only meanwhile: nothing partial is left
        raise InputError(
            f"could not write the dataset ({exc.strerror or exc}); the output folder is left as it was", out
        ) from None
    return [Path(out) / r for r in rel]


def _write_dataset(
    out: Path,
    seqs: list[int],
    frames: int,
    height: int,
    width: int,
    texture: str,
    lighting: str,
    seed: int,
    progress: bool,
) -> list[Path]:
    """Render into ``out`` (an empty folder); returns the sequence folders relative to ``out``."""
    from tqdm import tqdm

    bar = tqdm(total=len(seqs) * frames, desc="lvo-synth", unit="frame", disable=not progress)
    folders = []

    def save(folder: Path, i: int, rgb: np.ndarray, depth: np.ndarray):
        name = f"{i:06d}.png"
        atomic_write_png(folder / "image_2" / name, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        atomic_write_png(folder / "image_0" / name, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        atomic_write_png(folder / "depth" / name, encode_depth_png(depth))

    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        try:
            for q in seqs:
                seq = SyntheticSequence(q, frames, height, width, texture, lighting, seed)
                folder = out / "sequences" / seq.name
                for sub in ("image_2", "image_0", "depth"):
                    (folder / sub).mkdir(parents=True, exist_ok=True)
                pending = []
                for i in range(frames):
                    rgb, depth = seq.render(i)
                    pending.append(pool.submit(save, folder, i, rgb, depth))
                    if len(pending) > 8:
                        pending.pop(0).result()
                        bar.update(1)
                for p in pending:
                    p.result()
                    bar.update(1)
                atomic_write_text(folder / "calib.txt", calib_text(seq.intrinsics))
                atomic_write_text(folder / "times.txt", "".join(f"{t:.6e}\n" for t in seq.times))
                write_kitti(out / "poses" / f"{seq.name}.txt", seq.trajectory)
                folders.append(folder.relative_to(out))
        finally:
            bar.close()
    return folders
