"""Texture painting for the procedural models: tile coordinates, noise, colours, patterns.

A material is a painter ``painter(tile_px, pad_px) -> (tile_px, tile_px, 3)``
float image in [0, 1]; ``_painter`` binds a ``_pat_*`` pattern function to its
colours and its own noise seed.
"""

from __future__ import annotations

import colorsys
import math
from typing import Callable

import numpy as np


# --------------------------------------------------------------------------
# Texture painters: painter(tile_px, pad_px) -> (tile_px, tile_px, 3) float in [0, 1]
# --------------------------------------------------------------------------

def _tile_uv(ts: int, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Tile-local (u, v) of every pixel centre, (ts, ts) each, v up, matching the UV inset."""
    span = ts - 2 * pad
    u = (np.arange(ts) + 0.5 - pad) / span
    v = ((ts - pad) - (np.arange(ts) + 0.5)) / span
    return np.meshgrid(u, v)


class _Regions:
    """Masks and region-local coordinates of one tile: side (su, sv), caps (cu, cv)."""

    def __init__(self, ts: int, pad: int):
        u, v = _tile_uv(ts, pad)
        self.u, self.v = u, v
        self.side = v < 0.5
        self.cap0 = (v >= 0.5) & (u < 0.5)
        self.cap1 = (v >= 0.5) & (u >= 0.5)
        self.su, self.sv = u, v / 0.48
        self.cu = np.where(u < 0.5, u / 0.48, (u - 0.52) / 0.48)
        self.cv = (v - 0.52) / 0.48
        self.r = 2.0 * np.hypot(self.cu - 0.5, self.cv - 0.5)       # 0 centre .. 1 edge of cap
        self.theta = np.arctan2(self.cv - 0.5, self.cu - 0.5)


def _noise(rng: np.random.Generator, ts: int, cells=(6, 6)) -> np.ndarray:
    """(ts, ts) smooth value noise in [0, 1]; ``cells`` = (rows, cols) of the lattice."""
    cy, cx = cells
    grid = rng.random((cy + 1, cx + 1))
    y = np.linspace(0.0, cy, ts, endpoint=False) + 0.5 * cy / ts
    x = np.linspace(0.0, cx, ts, endpoint=False) + 0.5 * cx / ts
    iy, ix = np.minimum(y.astype(int), cy - 1), np.minimum(x.astype(int), cx - 1)
    fy, fx = y - iy, x - ix
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    g00 = grid[iy][:, ix]
    g01 = grid[iy][:, ix + 1]
    g10 = grid[iy + 1][:, ix]
    g11 = grid[iy + 1][:, ix + 1]
    top = g00 + (g01 - g00) * fx[None]
    bot = g10 + (g11 - g10) * fx[None]
    return top + (bot - top) * fy[:, None]


def _col(c) -> np.ndarray:
    return np.asarray(c, dtype=np.float64).reshape(1, 1, 3)


def _mix(a, b, t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)[..., None]
    return a * (1.0 - t) + b * t


def _hsv(h, s, v) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))


def _jitter(rng, rgb, amount=0.06) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)
    return tuple(float(x) for x in c)


def _painter(fn, seed: int, **kw) -> Callable:
    """Bind a pattern function's colours and noise seed: ``painter(tile_px, pad_px) -> image``.

    The pattern function is called as ``fn(regions, rng, tile_px, **kw)`` and
    returns a (tile_px, tile_px, 3) float image in [0, 1].
    """
    def paint(ts: int, pad: int) -> np.ndarray:
        return fn(_Regions(ts, pad), np.random.default_rng(seed), ts, **kw)
    return paint


def _grain(R, rng, ts, amp=0.06):
    return 1.0 + amp * (2.0 * _noise(rng, ts, (5, 5)) - 1.0) + 0.5 * amp * (rng.random((ts, ts)) - 0.5)


def _pat_paint(R, rng, ts, color, accent, stripe, seams):
    """Car paint: colour with soft noise, dark door seams along the sides, optional stripes."""
    base = _col(color) * _grain(R, rng, ts, 0.05)[..., None]
    img = base.copy()
    side_band = ((R.su > 0.12) & (R.su < 0.38)) | ((R.su > 0.62) & (R.su < 0.88))
    for s in seams:
        line = R.side & side_band & (np.abs(R.sv - s) < 0.006)
        img[line] = img[line] * 0.35
    acc = _col(accent)[0, 0]
    if stripe == "racing":
        m = R.side & ((np.abs(R.su - 0.5 - 0.035) < 0.02) | (np.abs(R.su - 0.5 + 0.035) < 0.02))
        img[m] = acc
    elif stripe == "side":
        m = R.side & ((np.abs(R.su - 0.3) < 0.012) | (np.abs(R.su - 0.7) < 0.012))
        img[m] = acc
    return img


def _pat_cabin(R, rng, ts, paint, glass, pillars, sunroof):
    """Cabin: paint roof and sill, dark glass window band with reflections, pillars."""
    img = _col(paint) * _grain(R, rng, ts, 0.04)[..., None]
    win = R.side & (R.sv > 0.16) & (R.sv < 0.86)
    streak = (np.mod(R.su * 9.0 + R.sv * 1.5, 1.0) < 0.12).astype(float)
    g = _col(glass) * (0.75 + 0.5 * R.sv)[..., None] + 0.18 * streak[..., None]
    for p in pillars:
        win &= np.abs(R.su - p) > 0.018
    img[win] = g[win]
    if sunroof:
        m = R.cap1 & (np.abs(R.cu - 0.5) < 0.22) & (np.abs(R.cv - 0.5) < 0.16)
        img[m] = g[m] * 0.7
    return img


def _pat_tire(R, rng, ts, rim, spokes, rim_r):
    """Tyre: rubber with tread blocks on the side, rim with spokes on both caps."""
    rubber = np.array([0.07, 0.07, 0.08])
    img = np.ones((ts, ts, 3)) * rubber * _grain(R, rng, ts, 0.15)[..., None]
    tread = (np.mod(R.su * 64.0, 1.0) < 0.35) & (R.sv > 0.08) & (R.sv < 0.92)
    groove = np.abs(np.mod(R.sv * 3.0, 1.0) - 0.5) < 0.05
    img[R.side & (tread | groove)] *= 0.45
    cap = R.cap0 | R.cap1
    rimc = _col(rim)[0, 0]
    shade = 0.85 + 0.3 * (R.cu - R.cv)
    in_rim = cap & (R.r < rim_r)
    img[in_rim] = (rimc * shade[..., None])[in_rim]
    spoke = np.cos(spokes * R.theta) > 0.2
    holes = cap & (R.r > 0.25) & (R.r < rim_r - 0.08) & ~spoke
    img[holes] = rimc * 0.18
    lip = cap & (np.abs(R.r - rim_r) < 0.03)
    img[lip] = rimc * 0.6
    nuts = cap & (np.abs(R.r - 0.16) < 0.035) & (np.cos(5 * R.theta) > 0.85)
    img[nuts] = rimc * 0.4
    wall = cap & (R.r > rim_r + 0.03) & (np.abs(R.r - 0.5 * (rim_r + 1.0)) < 0.012)
    img[wall] = rubber * 2.2
    return img


def _pat_light(R, rng, ts, color):
    """Lamp: bright colour with a grid of reflector cells."""
    cells = ((np.floor(R.u * 10) + np.floor(R.v * 6)) % 2).astype(float)
    img = _col(color) * (0.82 + 0.18 * cells)[..., None]
    border = (np.mod(R.u * 10, 1.0) < 0.08) | (np.mod(R.v * 6, 1.0) < 0.08)
    img[border] *= 0.7
    return img


def _pat_trim(R, rng, ts, color):
    """Black/grey trim: slats of a grille, slightly noisy."""
    img = _col(color) * _grain(R, rng, ts, 0.1)[..., None]
    slat = np.mod(R.v * 14.0, 1.0) < 0.3
    img[slat] *= 0.45
    return img


def _pat_wood(R, rng, ts, color, dark):
    """Wood grain: along the part on the side surface, across each cap."""
    warp = _noise(rng, ts, (3, 8))
    freq = rng.uniform(10.0, 22.0)
    grain = 0.5 + 0.5 * np.sin(2 * math.pi * (R.su * freq + 1.5 * warp))
    flat = 0.5 + 0.5 * np.sin(2 * math.pi * (R.cu * freq * 0.5 + 0.08 * np.sin(3 * R.cv) + 1.2 * warp))
    t = np.where(R.side, grain, flat) ** 3
    img = _mix(_col(color)[0, 0], _col(dark)[0, 0], 0.75 * t)
    return img * _grain(R, rng, ts, 0.05)[..., None]


def _pat_fabric(R, rng, ts, color, accent, kind):
    """Upholstery: woven texture, optionally plaid or quilted."""
    f = 48.0
    weave = 0.5 + 0.5 * np.sin(2 * math.pi * R.u * f) * np.sin(2 * math.pi * R.v * f)
    img = _col(color) * (0.82 + 0.3 * weave)[..., None] * _grain(R, rng, ts, 0.08)[..., None]
    acc = _col(accent)[0, 0]
    if kind == "plaid":
        m = (np.mod(R.u * 6, 1.0) < 0.15) | (np.mod(R.v * 6, 1.0) < 0.15)
        img[m] = 0.5 * img[m] + 0.5 * acc
    elif kind == "quilted":
        d = np.abs(np.mod(R.u * 5 + R.v * 5, 1.0) - 0.5) < 0.03
        d |= np.abs(np.mod(R.u * 5 - R.v * 5, 1.0) - 0.5) < 0.03
        img[d] *= 0.55
    return img


def _pat_metal(R, rng, ts, color, bands):
    """Brushed metal: streaks along u, soft highlight bands."""
    streak = _noise(rng, ts, (64, 3))
    img = _col(color) * (0.85 + 0.25 * streak)[..., None]
    hl = 0.5 + 0.5 * np.cos(2 * math.pi * R.u * bands)
    return img * (0.85 + 0.25 * hl)[..., None]


def _pat_plastic(R, rng, ts, color):
    """Moulded plastic: flat colour with a fine dot texture and speckle."""
    dots = (np.hypot(np.mod(R.u * 20, 1.0) - 0.5, np.mod(R.v * 20, 1.0) - 0.5) < 0.25).astype(float)
    return _col(color) * (0.8 + 0.25 * dots)[..., None] * _grain(R, rng, ts, 0.06)[..., None]


def _pat_checker(R, rng, ts, color, other, n):
    """Checkerboard of two colours."""
    c = ((np.floor(R.u * n) + np.floor(R.v * n)) % 2).astype(float)
    return _mix(_col(color)[0, 0], _col(other)[0, 0], c) * _grain(R, rng, ts, 0.04)[..., None]


def _pat_livery(R, rng, ts, base, accent, belly, style, nose):
    """Fuselage livery (side: u around from the belly, v nose -> tail): cheat line, windows."""
    img = _col(base) * _grain(R, rng, ts, 0.03)[..., None]
    su, sv = R.su, R.sv
    bel = R.side & ((su < 0.16) | (su > 0.84))
    img[bel] = _col(belly)[0, 0]
    acc = _col(accent)[0, 0]
    if style in ("line", "double"):
        m = R.side & ((np.abs(su - 0.235) < 0.018) | (np.abs(su - 0.765) < 0.018)) & (sv > 0.08)
        img[m] = acc
    if style == "double":
        m = R.side & ((np.abs(su - 0.19) < 0.008) | (np.abs(su - 0.81) < 0.008)) & (sv > 0.08)
        img[m] = acc * 0.6
    if style == "tail":
        m = R.side & (sv > 0.62 + 0.3 * np.abs(su - 0.5))
        img[m] = acc
    win = R.side & ((np.abs(su - 0.29) < 0.01) | (np.abs(su - 0.71) < 0.01))
    win &= (sv > 0.16) & (sv < 0.78) & (np.mod(sv * 70.0, 1.0) < 0.55)
    img[win] = np.array([0.08, 0.09, 0.12])
    cockpit = R.side & (sv > 0.04) & (sv < 0.085) & (np.abs(su - 0.5) > 0.04) & (np.abs(su - 0.5) < 0.2)
    img[cockpit] = np.array([0.05, 0.06, 0.08])
    img[R.side & (sv < 0.035)] = _col(nose)[0, 0]
    img[R.cap1] = _col(belly)[0, 0] * 0.7
    return img


def _pat_wing(R, rng, ts, base, accent):
    """Wing: panel lines on a grey/base skin, accent band at the tip (v along span)."""
    img = _col(base) * _grain(R, rng, ts, 0.04)[..., None]
    lines = (np.abs(np.mod(R.su * 8.0, 1.0) - 0.5) > 0.47) | (np.abs(np.mod(R.sv * 6.0, 1.0) - 0.5) > 0.48)
    img[R.side & lines] *= 0.72
    tip = R.side & (R.sv > 0.9)
    img[tip] = _col(accent)[0, 0]
    return img


def _pat_tail(R, rng, ts, base, accent, logo):
    """Tail livery: accent colour with a logo disc on both sides and a diagonal band."""
    img = _col(accent) * _grain(R, rng, ts, 0.04)[..., None]
    band = R.side & (np.abs(np.mod(R.sv - 0.8 * R.su, 0.5) - 0.25) < 0.04)
    img[band] = _col(base)[0, 0]
    for cu in (0.25, 0.75):
        disc = R.side & (np.hypot(R.su - cu, (R.sv - 0.55) * 0.48) < 0.07)
        img[disc] = _col(logo)[0, 0]
    return img


# --------------------------------------------------------------------------
# Colour helpers shared by the category builders
# --------------------------------------------------------------------------

def _random_bright(rng) -> tuple[float, float, float]:
    return _hsv(rng.random(), rng.uniform(0.55, 0.95), rng.uniform(0.45, 0.95))


def _seed(rng) -> int:
    return int(rng.integers(0, 2**63 - 1))
