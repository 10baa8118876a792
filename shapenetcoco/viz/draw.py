"""Drawing helpers on PIL images: fonts, colour maps, scale bars, text blocks, histograms.

Images are ``(H, W, 3) uint8`` arrays or PIL RGB images; boxes are
``(x0, y0, x1, y1)`` pixel rectangles with x1/y1 exclusive.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BACKGROUND = (255, 255, 255)
INK = (20, 20, 20)
MUTED = (95, 95, 95)
PANEL_EDGE = (200, 200, 200)

# matplotlib's viridis at t = 0, 0.1, ..., 1 (interpolated linearly in between)
_VIRIDIS = np.array([
    (68, 1, 84), (72, 40, 120), (62, 73, 137), (49, 104, 142), (38, 130, 142), (31, 158, 137),
    (53, 183, 121), (110, 206, 88), (181, 222, 43), (216, 226, 25), (253, 231, 37)], dtype=np.float64)


@lru_cache(maxsize=None)
def font(size: int = 14) -> ImageFont.ImageFont:
    """Pillow's bundled scalable font (Pillow >= 10.1) at ``size`` px; the bitmap default otherwise."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, ImportError):  # old Pillow or no FreeType
        return ImageFont.load_default()


def text_size(text: str, size: int = 14) -> tuple[int, int]:
    """(width, height) of one line of text, height from the font's ascent + descent."""
    f = font(size)
    x0, _, x1, _ = f.getbbox(text)
    return int(np.ceil(x1 - min(0, x0))), line_height(size)


def line_height(size: int = 14) -> int:
    f = font(size)
    try:
        ascent, descent = f.getmetrics()
        return int(ascent + descent)
    except AttributeError:
        return size + 3


def draw_lines(draw: ImageDraw.ImageDraw, xy: tuple[int, int], lines: list, size: int = 14,
               *, fill=INK, spacing: int = 2) -> tuple[int, int, int, int]:
    """Draw text lines top-down from ``xy``; an item may be ``(text, size, colour)``. Returns the box."""
    x, y = xy
    width = 0
    for item in lines:
        text, s, colour = (item, size, fill) if isinstance(item, str) else (tuple(item) + (fill,))[:3]
        draw.text((x, y), text, font=font(s), fill=colour)
        width = max(width, text_size(text, s)[0])
        y += line_height(s) + spacing
    return (x, xy[1], x + width, y - spacing)


def block_size(lines: list, size: int = 14, spacing: int = 2) -> tuple[int, int]:
    """(width, height) ``draw_lines`` needs for ``lines``."""
    w = h = 0
    for item in lines:
        text, s = (item, size) if isinstance(item, str) else (item[0], item[1])
        w = max(w, text_size(text, s)[0])
        h += line_height(s) + spacing
    return w, max(0, h - spacing)


def viridis(t: np.ndarray) -> np.ndarray:
    """(...,) values in [0, 1] -> (..., 3) uint8 colours of viridis."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64)), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(t.astype(np.int64), len(_VIRIDIS) - 2)
    f = (t - i)[..., None]
    return np.round(_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


def depth_range(depths: list[np.ndarray], masks: list[np.ndarray]) -> tuple[float, float]:
    """(near, far) over the masked pixels of several depth maps; (0, 1) when nothing is masked."""
    values = [d[m] for d, m in zip(depths, masks) if m.any()]
    if not values:
        return 0.0, 1.0
    v = np.concatenate(values)
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-9:
        hi = lo + 1e-3
    return lo, hi


def colour_depth(depth: np.ndarray, mask: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8: viridis from near (dark purple) to far (yellow), white background."""
    out = viridis((depth - near) / (far - near))
    out[~mask] = BACKGROUND
    return out


def hits_colours(max_hits: int) -> np.ndarray:
    """(max_hits + 1, 3) uint8: white for 0 hits, viridis steps for 1..max_hits."""
    max_hits = max(1, int(max_hits))
    t = np.arange(max_hits) / max(1, max_hits - 1) if max_hits > 1 else np.array([0.5])
    return np.concatenate([np.array([BACKGROUND], dtype=np.uint8), viridis(t)])


def colour_hits(hits: np.ndarray, max_hits: int) -> np.ndarray:
    """(H, W) hit counts -> (H, W, 3) uint8 with ``hits_colours`` (counts above max are clipped)."""
    lut = hits_colours(max_hits)
    return lut[np.clip(np.rint(hits).astype(np.int64), 0, len(lut) - 1)]


def resize(image: np.ndarray, size: tuple[int, int], photo: bool) -> np.ndarray:
    """(H, W, C) uint8 to ``size`` = (w, h): LANCZOS for photos, NEAREST for maps (no invented values)."""
    h, w = image.shape[:2]
    if (w, h) == tuple(size):
        return image
    img = Image.fromarray(image)
    method = Image.Resampling.LANCZOS if photo else Image.Resampling.NEAREST
    return np.asarray(img.resize(tuple(size), method))


def resize_map(values: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float map to ``size`` = (w, h) with Pillow's NEAREST (the same pixels as ``resize``)."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    h, w = values.shape
    if (w, h) == tuple(size):
        return values
    return np.asarray(Image.fromarray(values, mode="F").resize(tuple(size), Image.Resampling.NEAREST))


def vertical_scale_bar(canvas: Image.Image, box: tuple[int, int, int, int], lo: float, hi: float,
                       size: int = 12, *, fmt: str = "{:.2f}") -> None:
    """A viridis bar in the left part of ``box`` (bottom = lo, top = hi) with lo / hi labels beside it."""
    x0, y0, x1, y1 = box
    bar_w = 10
    h = max(2, y1 - y0)
    t = np.linspace(1.0, 0.0, h)
    bar = np.repeat(viridis(t)[:, None, :], bar_w, axis=1)
    canvas.paste(Image.fromarray(bar), (x0, y0))
    draw = ImageDraw.Draw(canvas)
    draw.rectangle((x0, y0, x0 + bar_w - 1, y0 + h - 1), outline=MUTED)
    lh = line_height(size)
    draw.text((x0 + bar_w + 3, y0 - 2), fmt.format(hi), font=font(size), fill=INK)
    draw.text((x0 + bar_w + 3, y0 + h - lh + 2), fmt.format(lo), font=font(size), fill=INK)


def scale_bar_width(size: int = 12, sample: str = "00.00") -> int:
    return 10 + 3 + text_size(sample, size)[0] + 2


def histogram(values: np.ndarray, size: tuple[int, int], title: str, xlabel: str,
              *, bins: int = 20, percent: bool = True, font_size: int = 13) -> Image.Image:
    """A bar histogram of ``values`` (fractions when ``percent``) as a ``size`` = (w, h) RGB image."""
    w, h = size
    img = Image.new("RGB", size, BACKGROUND)
    draw = ImageDraw.Draw(img)
    values = np.asarray(values, dtype=np.float64)
    lh = line_height(font_size)
    draw.text((0, 0), title, font=font(font_size), fill=INK)
    left, right, top, bottom = 44, w - 12, lh + 10, h - 2 * lh - 6
    if len(values) == 0 or bottom - top < 10:
        draw.text((left, top), "no values", font=font(font_size), fill=MUTED)
        return img
    hi = float(values.max())
    step = 0.05 if percent else max(hi / 10, 1e-9)
    top_edge = max(step, np.ceil(hi / step - 1e-9) * step) if percent else (hi if hi > 0 else 1.0)
    counts, edges = np.histogram(values, bins=bins, range=(0.0, top_edge))
    cmax = max(1, int(counts.max()))
    draw.line((left, bottom, right, bottom), fill=INK)
    draw.line((left, top, left, bottom), fill=INK)
    bw = (right - left) / bins
    for i, c in enumerate(counts):
        if c:
            bh = (bottom - top) * c / cmax
            draw.rectangle((left + i * bw + 1, bottom - bh, left + (i + 1) * bw - 1, bottom - 1),
                           fill=(49, 104, 142))
    # y ticks: 0 and max count
    for c in (0, cmax):
        y = bottom - (bottom - top) * c / cmax
        draw.line((left - 4, y, left, y), fill=INK)
        label = str(c)
        tw = text_size(label, font_size)[0]
        draw.text((left - 6 - tw, y - lh / 2), label, font=font(font_size), fill=INK)
    # x ticks: 5 evenly spaced labels
    for k in range(6):
        v = top_edge * k / 5
        x = left + (right - left) * k / 5
        draw.line((x, bottom, x, bottom + 4), fill=INK)
        label = f"{100 * v:.0f}%" if percent else f"{v:.3g}"
        tw = text_size(label, font_size)[0]
        draw.text((min(max(0, x - tw / 2), w - tw), bottom + 5), label, font=font(font_size), fill=INK)
    xw = text_size(xlabel, font_size)[0]
    draw.text(((left + right - xw) / 2, bottom + 5 + lh), xlabel, font=font(font_size), fill=MUTED)
    return img
