"""Tileable, mip-mapped surface textures of the synthetic street world.

A :class:`Texture` is an RGB float32 tile (n, n, 3) whose texels are ``texel`` metres on the
surface, with a box-filtered mip pyramid.  :meth:`Texture.sample` looks the texture up at
metric surface coordinates ``(a, b)`` with a per-sample footprint (metres per pixel), blending
the two nearest mip levels (trilinear), so distant surfaces are filtered rather than aliased.
Lookups go through ``cv2.remap`` with wrap-around borders.

Textures are generated from band-limited noise (FFT-filtered white noise, so they tile
exactly), bricks, slabs and panels; nothing finer than about 0.1 m.
"""

from __future__ import annotations

import functools
import logging

import cv2
import numpy as np

logger = logging.getLogger(__name__)

_CHUNK = 1024  # cv2.remap wants maps narrower than SHRT_MAX


class Texture:
    """A tileable mip-mapped RGB texture.

    Args:
        image: (n, n, 3) float32 RGB tile, n a power of two.
        texel: size of one texel on the surface (m).
    """

    def __init__(self, image: np.ndarray, texel: float):
        self.texel = float(texel)
        img: np.ndarray = np.ascontiguousarray(image, dtype=np.float32)
        self.levels = [img]
        while img.shape[0] > 4:
            h, w = img.shape[:2]
            img = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            self.levels.append(img)
        self.mean = self.levels[-1].reshape(-1, 3).mean(0)

    def _lookup(self, k: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # cv2.remap wraps coordinates of any size (BORDER_WRAP); float32 keeps ~1e-3 texel here
        tex = self.levels[k]
        inv = np.float32(1.0 / (self.texel * (2**k)))
        m = len(a)
        mp = m + (-m) % _CHUNK
        x = np.zeros(mp, np.float32)
        y = np.zeros(mp, np.float32)
        np.multiply(a, inv, out=x[:m], casting="unsafe")
        np.multiply(b, inv, out=y[:m], casting="unsafe")
        x[:m] -= np.float32(0.5)
        y[:m] -= np.float32(0.5)
        out = cv2.remap(tex, x.reshape(-1, _CHUNK), y.reshape(-1, _CHUNK), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return out.reshape(-1, 3)[:m]

    def sample(self, a: np.ndarray, b: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Surface coordinates a, b (m) (n,) and footprint (m per pixel) (n,) -> RGB (n, 3)."""
        a = np.asarray(a, dtype=np.float32)
        b = np.asarray(b, dtype=np.float32)
        out = np.empty((len(a), 3), np.float32)
        if len(a) == 0:
            return out
        top = len(self.levels) - 1
        lam = np.clip(
            np.log2(np.maximum(np.asarray(footprint, np.float32), 1e-6) * np.float32(1.0 / self.texel)), 0.0, top
        )
        k0 = np.minimum(lam.astype(np.int64), top)
        w = lam - k0.astype(np.float32)  # weight of level k0 + 1
        present = np.bincount(k0, minlength=top + 2)
        out[:] = 0.0
        # each level is looked up once, for the pixels blending it as their lower or upper level
        for k in range(top + 1):
            n_lo, n_hi = present[k], (present[k - 1] if k > 0 else 0)
            if n_lo + n_hi == 0:
                continue
            sel: slice | np.ndarray
            if n_lo == len(a):
                sel = slice(None)
                wk = 1.0 - w
            else:
                sel = np.nonzero((k0 == k) | (k0 == k - 1))[0]
                ks = k0[sel]
                wk = np.where(ks == k, 1.0 - w[sel], w[sel])
            out[sel] += wk[:, None] * self._lookup(k, a[sel], b[sel])
        return out


# --------------------------------------------------------------------------- generators
def band_noise(
    rng: np.random.Generator, n: int, texel: float, lo: float, hi: float, beta: float = 1.0, aspect: float = 1.0
) -> np.ndarray:
    """Tileable noise (n, n), zero mean, unit std, wavelengths between ``lo`` and ``hi`` metres.

    Power falls as (frequency)^-beta; ``aspect`` > 1 stretches features along the first axis
    (rows, the texture's b coordinate).
    """
    white = rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n, d=texel)[:, None] * aspect  # cycles per metre
    fx = np.fft.rfftfreq(n, d=texel)[None, :]
    f = np.hypot(fx, fy)
    amp = np.where((f >= 1.0 / hi) & (f <= 1.0 / lo), np.maximum(f, 1e-9) ** (-beta / 2.0), 0.0)
    # soft band edges
    amp *= np.clip((1.0 / lo - f) / (0.25 / lo), 0.0, 1.0)
    out = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(n, n))
    out -= out.mean()
    sd = out.std()
    return out / sd if sd > 0 else out


def _blur_wrap(img: np.ndarray, sigma_px: float) -> np.ndarray:
    pad = int(np.ceil(4 * sigma_px))
    big = np.pad(img.astype(np.float32), pad, mode="wrap")
    return cv2.GaussianBlur(big, (0, 0), sigma_px)[pad:-pad, pad:-pad]


def _grid_lines(n: int, period_a: int, period_b: int, width: float, stagger: bool = False) -> np.ndarray:
    """Mortar/seam mask (n, n) in [0, 1]: 1 on the lines of a (staggered) grid of cells."""
    b, a = np.mgrid[0:n, 0:n].astype(np.float64)
    row = np.floor(b / period_b)
    shift = (row % 2) * (period_a / 2.0) if stagger else 0.0
    da = np.mod(a + shift, period_a)
    db = np.mod(b, period_b)
    dist = np.minimum(np.minimum(da, period_a - da), np.minimum(db, period_b - db))
    return np.clip(1.0 - dist / width, 0.0, 1.0)


def _cell_ids(n: int, period_a: int, period_b: int, stagger: bool = False) -> np.ndarray:
    b, a = np.mgrid[0:n, 0:n].astype(np.float64)
    row = np.floor(b / period_b)
    shift = (row % 2) * (period_a / 2.0) if stagger else 0.0
    col = np.floor(np.mod(a + shift, n) / period_a)
    return (row * (n // period_a + 1) + col).astype(np.int64)


def _rgb(gray: np.ndarray, colour) -> np.ndarray:
    return gray[..., None] * np.asarray(colour, np.float64)[None, None, :]


def _contrast(img: np.ndarray, c: float) -> np.ndarray:
    m = img.reshape(-1, 3).mean(0)
    return (m + c * (img - m)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def make_textures(seed: int, weak: bool) -> dict[str, Texture]:
    """All textures of the world for ``seed``; ``weak`` = low-contrast, short repeats.

    Tinted materials (walls, car paint) have a mean near 1 and are multiplied by a per-object
    colour when shaded; the others carry their own colour.
    """
    rng = np.random.default_rng([int(seed), 0x7E47])
    c = 0.25 if weak else 1.0
    big = 128 if weak else 512
    tex: dict[str, Texture] = {}

    # asphalt: dark grey, grain + patches
    n, t = big, 0.05
    g = 0.30 + 0.035 * band_noise(rng, n, t, 0.12, 0.6) + 0.05 * band_noise(rng, n, t, 0.6, 6.0, 1.5)
    if not weak:
        g += 0.04 * np.clip(band_noise(rng, n, t, 2.0, 12.0, 2.0), 0, None)  # repaired patches
    tex["asphalt"] = Texture(_contrast(_rgb(g, (1.0, 1.0, 1.05)), c), t)

    # sidewalk: 1 m slabs with seams and per-slab tone
    n, t = big, 1.0 / 16
    seam = _grid_lines(n, 16, 16, 1.4)
    ids = _cell_ids(n, 16, 16)
    tone = rng.uniform(-0.06, 0.06, ids.max() + 1)[ids]
    g = 0.62 + tone + 0.04 * band_noise(rng, n, t, 0.12, 1.0) - 0.22 * seam
    tex["sidewalk"] = Texture(_contrast(_rgb(_blur_wrap(g, 0.6), (1.0, 0.97, 0.92)), c), t)

    # verge: grass and soil
    n, t = big, 0.05
    mix = np.clip(0.5 + 0.6 * band_noise(rng, n, t, 1.0, 8.0, 1.5), 0, 1)[..., None]
    grain = 0.06 * band_noise(rng, n, t, 0.12, 0.8)[..., None]
    grass = np.array([0.28, 0.40, 0.18]) + grain
    soil = np.array([0.42, 0.36, 0.28]) + grain
    tex["verge"] = Texture(_contrast(mix * grass + (1 - mix) * soil, c), t)

    # walls (tinted): bricks, plaster, concrete panels
    n, t = big, 1.0 / 16
    mortar = _grid_lines(n, 8, 4, 0.9, stagger=True)
    ids = _cell_ids(n, 8, 4, stagger=True)
    tone = rng.uniform(-0.10, 0.10, ids.max() + 1)[ids]
    g = 1.0 + tone + 0.05 * band_noise(rng, n, t, 0.12, 1.0) + 0.35 * mortar
    tex["brick"] = Texture(_contrast(_rgb(_blur_wrap(g, 0.5), (1, 1, 1)), c), t)
    n, t = big, 0.05
    g = 1.0 + 0.06 * band_noise(rng, n, t, 0.12, 0.5) + 0.08 * band_noise(rng, n, t, 0.5, 6.0, 1.5)
    tex["plaster"] = Texture(_contrast(_rgb(g, (1, 1, 1)), c), t)
    n, t = big, 1.0 / 16
    seam = _grid_lines(n, 32, 32, 1.2)
    ids = _cell_ids(n, 32, 32)
    tone = rng.uniform(-0.07, 0.07, ids.max() + 1)[ids]
    g = 1.0 + tone + 0.05 * band_noise(rng, n, t, 0.12, 2.0) - 0.3 * seam
    tex["panel"] = Texture(_contrast(_rgb(_blur_wrap(g, 0.5), (1, 1, 1)), c), t)

    # glass: dark, with large smooth "reflections" fixed on the surface
    n, t = 256 if not weak else 64, 0.05
    g = 0.22 + 0.06 * band_noise(rng, n, t, 0.3, 4.0, 2.0)
    tex["glass"] = Texture(_contrast(_rgb(g, (0.85, 0.95, 1.15)), c), t)

    # roofs, car paint (tinted), bark, leaves, metal
    n, t = 128, 0.05
    tex["roof"] = Texture(_contrast(_rgb(0.35 + 0.05 * band_noise(rng, n, t, 0.12, 2.0), (1, 0.95, 0.9)), c), t)
    tex["paint"] = Texture(_contrast(_rgb(1.0 + 0.05 * band_noise(rng, n, t, 0.2, 2.0), (1, 1, 1)), c), t)
    tex["metal"] = Texture(
        _contrast(_rgb(0.5 + 0.06 * band_noise(rng, n, t, 0.12, 1.5, aspect=4.0), (1, 1, 1.03)), c), t
    )
    n, t = 128, 0.04
    tex["bark"] = Texture(
        _contrast(_rgb(0.30 + 0.08 * band_noise(rng, n, t, 0.1, 0.8, aspect=5.0), (1.0, 0.8, 0.6)), c), t
    )
    n, t = 256, 0.05
    blot = np.clip(0.5 + 0.5 * band_noise(rng, n, t, 0.15, 1.5, 1.0), 0, 1)[..., None]
    leaves = blot * np.array([0.30, 0.50, 0.20]) + (1 - blot) * np.array([0.10, 0.20, 0.08])
    tex["leaves"] = Texture(_contrast(leaves, c), t)

    # clouds: sampled by viewing direction (sky at infinity)
    n = 256
    cl = np.clip(band_noise(rng, n, 1.0 / n, 0.02, 0.5, 2.0) * 0.5, 0, 1)
    tex["clouds"] = Texture(cl[..., None].repeat(3, 2).astype(np.float32) * (0.5 if weak else 1.0), 1.0 / n)
    return tex
