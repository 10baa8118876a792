"""sRGB transfer functions (IEC 61966-2-1), shared by the writers, verify and the backgrounds.

Linear values are Rec.709 / sRGB primaries with no transfer function; encoded
values are nominally in [0, 1]. Both functions accept any shape; float inputs
keep their dtype, other inputs give float64; the maths is done in float64.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["srgb_to_linear", "linear_to_srgb", "SRGB8_TO_LINEAR", "LUMA"]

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
