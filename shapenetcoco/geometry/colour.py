"""sRGB transfer functions (IEC 61966-2-1), shared by the writers, verify and the backgrounds.

Linear values are Rec.709 / sRGB primaries with no transfer function; encoded
values are nominally in [0, 1]. Both functions accept any shape; float inputs
keep their dtype, other inputs give float64; the maths is done in float64.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

__all__ = ["srgb_to_linear", "linear_to_srgb", "linear_to_srgb8", "SRGB8_TO_LINEAR", "LUMA"]

#: Rec.709 luminance weights for linear RGB, shape (3,).
LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


def _float_dtype(a: np.ndarray) -> np.dtype:
    return a.dtype if np.issubdtype(a.dtype, np.floating) else np.dtype(np.float64)


def srgb_to_linear(x: Any) -> Any:
    """Exact piecewise sRGB EOTF: encoded -> linear.

    Values below the breakpoint 0.04045 (negatives included) use the linear
    segment ``x / 12.92``.
    """
    a = np.asarray(x)
    dtype = _float_dtype(a)
    v = a.astype(np.float64)
    hi = ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 2.4
    out = np.where(v <= 0.04045, v / 12.92, hi)
    return out.astype(dtype)[()]


def linear_to_srgb(x: Any) -> Any:
    """Exact piecewise sRGB inverse EOTF: linear -> encoded.

    Values at or below 0.0031308 (negatives included) use the linear segment
    ``12.92 x``.
    """
    a = np.asarray(x)
    dtype = _float_dtype(a)
    v = a.astype(np.float64)
    hi = 1.055 * np.maximum(v, 0.0031308) ** (1.0 / 2.4) - 0.055
    out = np.where(v <= 0.0031308, v * 12.92, hi)
    return out.astype(dtype)[()]


#: 8-bit sRGB code value -> linear float32, shape (256,).
SRGB8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)


def _srgb8_exact(c: np.ndarray) -> np.ndarray:
    """The writers' 8-bit sRGB code of linear values ``c`` in [0, 1]: the definition that
    :func:`linear_to_srgb8` reproduces (NaN gives what the platform's cast gives)."""
    with np.errstate(invalid="ignore"):
        return np.round(np.clip(linear_to_srgb(c), 0.0, 1.0) * 255.0).astype(np.uint8)


_SHIFT = 12  # a bucket: 4096 consecutive float32 values, 1/2048 of their magnitude wide
_ONE_BITS = 0x3F800000  # the bit pattern of 1.0f


@functools.lru_cache(maxsize=1)
def _srgb8_tables() -> tuple[np.ndarray, np.ndarray]:
    """Per bucket of float32 bit patterns in [0, 1]: the code of its first value, and the first
    value whose code is one more (+inf where the bucket has none). Made from
    :func:`_srgb8_exact` itself, so they hold on any machine; a bucket holds at most one step
    (codes are 1/255 apart in a curve whose slope changes far more slowly than 1/2048)."""
    n = (_ONE_BITS >> _SHIFT) + 1
    first = np.arange(n, dtype=np.uint32) << _SHIFT
    last = np.minimum(first + ((1 << _SHIFT) - 1), _ONE_BITS).astype(np.uint32)
    lo, hi = _srgb8_exact(first.view(np.float32)), _srgb8_exact(last.view(np.float32))
    steps = np.flatnonzero(hi != lo)
    if (hi[steps].astype(np.int64) - lo[steps] != 1).any():  # never seen: then no fast path
        raise ArithmeticError("a bucket of the sRGB table holds more than one step")
    a, b = first[steps].astype(np.int64), last[steps].astype(np.int64)  # code(a) = lo, code(b) = lo + 1
    while (b - a > 1).any():
        mid = (a + b) // 2
        up = _srgb8_exact(mid.astype(np.uint32).view(np.float32)) != lo[steps]
        b, a = np.where(up, mid, b), np.where(up, a, mid)
    threshold = np.full(n, np.inf, dtype=np.float32)
    threshold[steps] = b.astype(np.uint32).view(np.float32)
    return lo, threshold


def linear_to_srgb8(x: Any) -> np.ndarray:
    """The 8-bit sRGB code of linear values (clipped to [0, 1]): ``round(255 *
    linear_to_srgb(clip(x, 0, 1)))`` as uint8, the same bytes as computing it, at half
    the cost for float32 input (two table look-ups per value: :func:`_srgb8_tables`; other
    dtypes, NaN and -0.0 take the computed path)."""
    a = np.asarray(x)
    if a.dtype != np.float32:
        return _srgb8_exact(np.clip(a, 0.0, 1.0))
    c = np.clip(a, np.float32(0.0), np.float32(1.0))
    lo, threshold = _srgb8_tables()
    idx = c.view(np.uint32) >> _SHIFT
    odd = idx >= lo.size  # NaN and -0.0: outside the table
    if odd.any():
        idx = np.where(odd, 0, idx)
    out = lo[idx]
    out += c >= threshold[idx]
    if odd.any():
        out[odd] = _srgb8_exact(c[odd])
    return out
