"""Photo decoding: open, validate and convert a photo, then read a region in linear light.

The pixel budget and size limits (``base.MAX_PIXELS``, ``base.MIN_SIDE``,
``base.JPEG_DRAFT_PIXELS``) are read at call time, so setting them on
:mod:`shapenetcoco.sources.backgrounds.base` (as the tests do) takes effect.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from ...geometry.colour import SRGB8_TO_LINEAR, srgb_to_linear
from . import base
from .base import BackgroundError


def _open_photo(path: Path, out_w: int, out_h: int, crop_for_size):
    """Open, validate and decode a photo; returns ``(image, crop, scale)``.

    ``crop_for_size(W, H)`` gives the crop in full-resolution displayed
    pixels.  ``image`` is a PIL image in mode ``"RGB"`` or ``"F"`` (grey,
    sRGB-encoded in [0, 1]), displayed orientation, possibly decoded at a
    reduced JPEG draft scale ``scale = (sx, sy)`` (decoded / full resolution).
    """
    from PIL import Image, ImageOps

    MAX_PIXELS, MIN_SIDE, JPEG_DRAFT_PIXELS = base.MAX_PIXELS, base.MIN_SIDE, base.JPEG_DRAFT_PIXELS  # noqa: N806

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # DecompressionBombWarning: our own budget applies
            im = Image.open(path)
    except FileNotFoundError:
        raise BackgroundError(f"background image {path} does not exist") from None
    except Exception as exc:  # UnidentifiedImageError, OSError, SyntaxError, ...
        raise BackgroundError(f"background image {path} is not a readable image: {exc}") from None
    try:
        w0, h0 = im.size
        if w0 * h0 > MAX_PIXELS:
            raise BackgroundError(
                f"background image {path} is {w0}x{h0} = {w0 * h0 / 1e6:.1f} megapixels, "
                f"over the budget of {MAX_PIXELS / 1e6:g} megapixels"
            )
        if min(w0, h0) < MIN_SIDE:
            raise BackgroundError(f"background image {path} is {w0}x{h0}, smaller than {MIN_SIDE} px on a side")
        try:
            orientation = int(im.getexif().get(0x0112, 1) or 1)
        except Exception:
            orientation = 1
        full_w, full_h = (h0, w0) if orientation in (5, 6, 7, 8) else (w0, h0)
        crop = crop_for_size(full_w, full_h)
        x0, y0, x1, y1 = crop
        eps = 1e-6 * max(full_w, full_h)
        if not (x1 > x0 and y1 > y0 and x0 >= -eps and y0 >= -eps and x1 <= full_w + eps and y1 <= full_h + eps):
            raise BackgroundError(f"crop {list(crop)} is outside background image {path} of size {full_w}x{full_h}")
        crop = [max(0.0, x0), max(0.0, y0), min(float(full_w), x1), min(float(full_h), y1)]
        # Huge JPEGs: decode at 1/2, 1/4 or 1/8 scale (libjpeg DCT scaling, which
        # averages in encoded space) keeping at least 2x the output resolution.
        ratio = min((crop[2] - crop[0]) / out_w, (crop[3] - crop[1]) / out_h)
        if im.format == "JPEG" and w0 * h0 > JPEG_DRAFT_PIXELS and ratio >= 4.0:
            im.draft(im.mode, (int(math.ceil(2 * w0 / ratio)), int(math.ceil(2 * h0 / ratio))))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # EXIF / palette / ICC warnings on junk files
            im.load()
            im = ImageOps.exif_transpose(im)
            scale = (im.size[0] / full_w, im.size[1] / full_h)
            im = _to_rgb_or_grey(im)
    except BackgroundError:
        _close_quietly(im)
        raise
    except Exception as exc:  # truncated data, broken EXIF, unsupported mode, MemoryError, ...
        _close_quietly(im)
        raise BackgroundError(f"background image {path} cannot be decoded: {type(exc).__name__}: {exc}") from None
    return im, crop, scale


def _close_quietly(im) -> None:
    try:
        im.close()
    except Exception:
        pass


def _to_rgb_or_grey(im):
    """Convert any PIL mode to ``"RGB"`` (8-bit sRGB) or ``"F"`` (grey, [0, 1]).

    Transparency (alpha channels, palette / grey ``tRNS``) is composited over
    white.  16/32-bit integer grey is scaled by 1/65535; CMYK uses Pillow's
    conversion.
    """
    from PIL import Image

    mode = im.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        a = np.asarray(im, dtype=np.float32) / 65535.0
        return Image.fromarray(np.clip(a, 0.0, 1.0).astype(np.float32))
    if mode == "F":
        a = np.nan_to_num(np.asarray(im, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0)
        return Image.fromarray(np.clip(a, 0.0, 1.0).astype(np.float32))
    has_alpha = mode in ("RGBA", "RGBa", "LA", "La", "PA") or "transparency" in im.info
    if has_alpha:
        rgba = im.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    if mode == "RGB":
        return im
    if mode == "1":
        im = im.convert("L")
    return im.convert("RGB")


def _linear_block_reduce(im, box: tuple[int, int, int, int], k: int) -> np.ndarray:
    """Linear-light region of an ``"RGB"`` / ``"F"`` PIL image, k x k box-averaged.

    ``box``: integer ``(x0, y0, x1, y1)`` region.  Returns ``(ceil(h/k),
    ceil(w/k), c)`` float32 linear values (c = 3 for RGB, 1 for grey);
    output pixel ``i`` averages region pixels ``[i k, (i+1) k)`` (edge pixels
    replicated to fill the last block).  Works in row strips to bound memory.
    """
    bx0, by0, bx1, by1 = box
    w, h = bx1 - bx0, by1 - by0
    c = 3 if im.mode == "RGB" else 1
    out = np.empty(((h + k - 1) // k, (w + k - 1) // k, c), dtype=np.float32)
    step = k * max(1, (1 << 21) // max(1, w * k))  # rows per strip, a multiple of k
    for r0 in range(0, h, step):
        r1 = min(h, r0 + step)
        a = np.asarray(im.crop((bx0, by0 + r0, bx1, by0 + r1)))
        if c == 3:
            lin = SRGB8_TO_LINEAR[a.astype(np.uint8, copy=False)]
        else:
            lin = srgb_to_linear(a.astype(np.float32, copy=False))[:, :, None]
        if k > 1:
            ph, pw = (-lin.shape[0]) % k, (-lin.shape[1]) % k
            if ph or pw:
                lin = np.pad(lin, ((0, ph), (0, pw), (0, 0)), mode="edge")
            lin = lin.reshape(lin.shape[0] // k, k, lin.shape[1] // k, k, c).mean(axis=(1, 3), dtype=np.float32)
        out[r0 // k : r0 // k + lin.shape[0]] = lin
    return out
