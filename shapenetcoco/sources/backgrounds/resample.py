"""Ringing-free resampling of float images (pure numpy): the filter shared by
the panorama projection (:mod:`.projection`) and the photo sources.

The filter is Catmull-Rom (the cubic with ``a = -1/2``: sharp, interpolating,
C1) followed by a **clamp**: every output value is clamped, per channel, to
the minimum and maximum of the source pixels in its *neighbourhood*:

* magnifying (or 1:1): the 2x2 source pixels around the sample point
  (columns ``floor(x), floor(x) + 1``, rows ``floor(y), floor(y) + 1``,
  after wrapping / edge clamping);
* minifying by ``s > 1`` source pixels per output pixel (:func:`resize_box`
  only): the source pixels whose areas overlap the output pixel's area
  (``floor(x - h) .. ceil(x + h)`` with ``h = s / 2 - 1/2``), the filter
  being the Catmull-Rom cubic stretched by ``s`` (so it anti-aliases).

So no output value lies outside the range of the source values it was
interpolated from: no dark or coloured fringes at hard edges and no halo
around an HDR highlight, whatever its value.  Smooth regions are untouched
(the cubic stays within its neighbours there).  Nothing is clipped before
filtering.

Coordinates: *centre* coordinates, pixel ``i`` is centred at ``i`` (so the
pixel-edge coordinate ``e`` is the centre coordinate ``e - 1/2``).
Images are ``(h, w, c)`` float32.
"""

from __future__ import annotations

import numpy as np

__all__ = ["catmull_rom", "sample_clamped", "resize_box"]


def catmull_rom(t: np.ndarray) -> np.ndarray:
    """Catmull-Rom kernel ``k(t)`` (support ``|t| < 2``, ``k(0) = 1``, ``k(+-1) = 0``).

    ``t``: any shape, float.  Returns the same shape and dtype.
    """
    a = np.abs(t)
    a2, a3 = a * a, a * a * a
    near = 1.5 * a3 - 2.5 * a2 + 1.0
    far = -0.5 * a3 + 2.5 * a2 - 4.0 * a + 2.0
    return np.where(a < 1.0, near, np.where(a < 2.0, far, 0.0)).astype(t.dtype, copy=False)


def _weights4(t: np.ndarray) -> np.ndarray:
    """Catmull-Rom weights of taps ``-1, 0, 1, 2`` for fractional offsets ``t`` in [0, 1): ``(n, 4)`` float32."""
    t = t.astype(np.float32)
    t2, t3 = t * t, t * t * t
    return np.stack([
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ], axis=1)


def sample_clamped(img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap_x: bool = False) -> np.ndarray:
    """Catmull-Rom samples of ``img`` clamped to their 2x2 neighbourhood.

    Parameters
    ----------
    img : (H, W, C) float32
    x, y : (N,) float
        Sample points in centre coordinates (column ``x``, row ``y``).
    wrap_x : bool
        Columns wrap around (equirectangular panoramas); otherwise they are
        clamped to the edge like rows always are.

    Returns
    -------
    (N, C) float32.  Each value lies in ``[min, max]`` (per channel) of the
    four pixels at columns ``floor(x), floor(x) + 1`` and rows ``floor(y),
    floor(y) + 1`` (wrapped / clamped).
    """
    h, w, c = img.shape
    planes = _planes(img)
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    out = np.empty((x.size, c), dtype=np.float32)
    # in blocks whose temporaries stay in the CPU's cache (each value is computed alone: the
    # result does not depend on the block size)
    for start in range(0, x.size, _BLOCK):
        stop = start + _BLOCK
        out[start:stop] = _sample_block(planes, w, h, x[start:stop], y[start:stop], wrap_x).T
    return out


_BLOCK = 16384  # samples per block of sample_clamped (benchmarks/README.md, "Throughput")
_PLANES: list = []  # (image, its planes) of the last images sampled: a panorama serves many views


def _planes(img: np.ndarray) -> np.ndarray:
    """``(C, H * W)`` float32 channel planes of ``(H, W, C)`` ``img`` (kept for the last few
    images: the arithmetic on whole planes runs several times faster than on rows of C values,
    and gives the same values)."""
    for image, planes in _PLANES:
        if image is img:
            return planes
    h, w, c = img.shape
    planes = np.ascontiguousarray(np.asarray(img, dtype=np.float32).reshape(h * w, c).T)
    if not img.flags.writeable:  # a cached, read-only panorama: worth keeping
        _PLANES.insert(0, (img, planes))
        del _PLANES[8:]
    return planes


def _wrap(c: np.ndarray, w: int) -> np.ndarray:
    """``np.mod(c, w)``: for columns within one turn of the image (the panoramas' ``[-2, w + 1]``)
    by an add or a subtract instead of a division."""
    if c.size and (c.min() < -w or c.max() >= 2 * w):
        return np.mod(c, w)
    return np.where(c < 0, c + w, np.where(c >= w, c - w, c))


def _sample_block(planes: np.ndarray, w: int, h: int, x: np.ndarray, y: np.ndarray, wrap_x: bool) -> np.ndarray:
    """:func:`sample_clamped` of one block of points from ``(C, H * W)`` planes: ``(C, n)``."""
    x0, y0 = np.floor(x), np.floor(y)
    wx, wy = _weights4(x - x0).T.copy(), _weights4(y - y0).T.copy()
    xi, yi = x0.astype(np.int64), y0.astype(np.int64)
    if wrap_x:
        cols = [_wrap(xi + t, w) for t in range(-1, 3)]
    else:
        cols = [np.clip(xi + t, 0, w - 1) for t in range(-1, 3)]
    rows = [np.clip(yi + t, 0, h - 1) * w for t in range(-1, 3)]
    out = np.zeros((planes.shape[0], x.size), dtype=np.float32)
    acc = np.empty_like(out)
    lo = hi = None
    for j in range(4):
        acc[:] = 0.0
        for i in range(4):
            v = np.take(planes, rows[j] + cols[i], axis=1)
            acc += v * wx[i]
            if 1 <= i <= 2 and 1 <= j <= 2:
                lo = v.copy() if lo is None else np.minimum(lo, v, out=lo)
                hi = v.copy() if hi is None else np.maximum(hi, v, out=hi)
        out += wy[j] * acc
    return np.clip(out, lo, hi, out=out)


def _axis_plan(n_out: int, start: float, length: float, n_src: int):
    """Taps, weights and clamp window along one axis of :func:`resize_box`.

    Output pixel ``j`` covers source edge coordinates ``start + [j, j + 1) *
    s`` with ``s = length / n_out``.  Returns ``(idx (n_out, T) int64,
    weights (n_out, T) float32 summing to 1, win_lo (n_out,), win_hi
    (n_out,))`` with indices clamped to ``[0, n_src - 1]``.
    """
    s = length / n_out
    scale = max(s, 1.0)
    centres = start + (np.arange(n_out) + 0.5) * s - 0.5
    radius = 2.0 * scale
    first = np.floor(centres - radius).astype(np.int64) + 1
    n_taps = int(np.ceil(2.0 * radius)) + 1
    idx = first[:, None] + np.arange(n_taps)
    wts = catmull_rom((idx - centres[:, None]) / scale)
    wts /= wts.sum(axis=1, keepdims=True)
    if s <= 1.0:  # the two source pixels bracketing the sample point
        win_lo = np.floor(centres).astype(np.int64)
        win_hi = win_lo + 1
    else:  # the source pixels whose areas overlap the output pixel's (touching is not overlapping)
        half = s / 2.0 - 0.5
        win_lo = np.floor(centres - half + 1e-9).astype(np.int64)
        win_hi = np.ceil(centres + half - 1e-9).astype(np.int64)
    win_lo, win_hi = np.clip(win_lo, 0, n_src - 1), np.clip(win_hi, 0, n_src - 1)
    return np.clip(idx, 0, n_src - 1), wts.astype(np.float32), win_lo, win_hi


def _window_reduce(a: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int, op) -> np.ndarray:
    """``op`` (np.minimum / np.maximum) of ``a`` over index windows ``[lo[j], hi[j]]`` along ``axis``."""
    out = np.take(a, lo, axis=axis)
    for k in range(1, int((hi - lo).max(initial=0)) + 1):
        op(out, np.take(a, np.minimum(lo + k, hi), axis=axis), out=out)
    return out


def resize_box(region: np.ndarray, box, width: int, height: int) -> np.ndarray:
    """Resample the ``box`` of ``region`` to ``width x height``, ringing-free.

    Parameters
    ----------
    region : (h, w, c) float
        Source pixels (any values: nothing is clipped).
    box : (x0, y0, x1, y1)
        Rectangle in region pixel-edge coordinates (the full region is
        ``(0, 0, w, h)``); may extend past the region (edge pixels repeat).
    width, height : int
        Output size in pixels.

    Returns
    -------
    (height, width, c) float32: separable Catmull-Rom (stretched by the
    scale factor when minifying, so it also anti-aliases), each value
    clamped to the min/max of its source neighbourhood (module docstring).
    """
    region = np.asarray(region, dtype=np.float32)
    h, w, _ = region.shape
    x0, y0, x1, y1 = (float(b) for b in box)
    ix, wx, xlo, xhi = _axis_plan(int(width), x0, x1 - x0, w)
    iy, wy, ylo, yhi = _axis_plan(int(height), y0, y1 - y0, h)
    rows = np.unique(np.concatenate([iy.ravel(), ylo, yhi]))  # only the rows that are used
    remap = np.zeros(h, dtype=np.int64)
    remap[rows] = np.arange(rows.size)
    src = region[rows]
    iy, ylo, yhi = remap[iy], remap[ylo], remap[yhi]
    tmp = np.zeros((src.shape[0], int(width), src.shape[2]), dtype=np.float32)
    for t in range(ix.shape[1]):
        tmp += src[:, ix[:, t]] * wx[None, :, t, None]
    out = np.zeros((int(height), int(width), src.shape[2]), dtype=np.float32)
    for t in range(iy.shape[1]):
        out += tmp[iy[:, t]] * wy[:, t, None, None]
    lo = _window_reduce(_window_reduce(src, xlo, xhi, 1, np.minimum), ylo, yhi, 0, np.minimum)
    hi = _window_reduce(_window_reduce(src, xlo, xhi, 1, np.maximum), ylo, yhi, 0, np.maximum)
    return np.clip(out, lo, hi, out=out)
