"""Shared pieces of the background sources: constants, the error type, the
:class:`BackgroundSource` interface and the crop / resampling helpers.

Crops are ``[x0, y0, x1, y1]`` in source pixels (floats, pixel-edge
coordinates: the full image is ``[0, 0, W, H]``); images are ``(height,
width, c)`` float32.
"""

from __future__ import annotations

import abc
import math
import re
from pathlib import Path, PurePosixPath
from typing import Any, Mapping, Sequence

import numpy as np

# ----------------------------------------------------------------------------
# constants
# ----------------------------------------------------------------------------

#: Photo file extensions accepted by :class:`PhotoFolder` (compared lower-case).
PHOTO_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp"})

#: Pixel budget: photos with more pixels (width * height, checked from the
#: header before decoding) are refused with :class:`BackgroundError`.
MAX_PIXELS = 80_000_000

#: JPEGs with more pixels than this are decoded at a reduced DCT scale when
#: the crop is at least 4x the output (saves time and memory; the scaling
#: averages in sRGB-encoded space, unlike the rest of the pipeline).
JPEG_DRAFT_PIXELS = 24_000_000

#: Photos with a side shorter than this many pixels are refused.
MIN_SIDE = 32

#: Photo crops: side of the crop as a fraction of the largest crop with the
#: output's aspect ratio, drawn uniformly in this range.
PHOTO_SCALE_RANGE = (0.6, 1.0)

#: Panorama crops: horizontal field of view in degrees, uniform in this range.
PANORAMA_FOV_RANGE_DEG = (60.0, 100.0)
#: Panorama crops: pitch of the crop centre above the horizon, degrees.
PANORAMA_PITCH_RANGE_DEG = (-10.0, 15.0)
#: Panorama exposure: target median linear luminance of the crop.
PANORAMA_MEDIAN_RANGE = (0.18, 0.25)
#: Panorama exposure multiplier is clamped to this range (guards black crops).
PANORAMA_EXPOSURE_RANGE = (1.0 / 256.0, 256.0)
#: Panorama highlights are clipped to this linear value *before* resampling
#: (so the sun does not ring or bleed), then the result is clamped to [0, 1].
PANORAMA_HIGHLIGHT_CLIP = 4.0

#: Colour photos shipped in ``skimage/data`` used by :class:`SkimagePhotos`.
SKIMAGE_PHOTO_NAMES = (
    "astronaut.png",
    "chelsea.png",
    "coffee.png",
    "hubble_deep_field.jpg",
    "motorcycle_left.png",
    "motorcycle_right.png",
    "rocket.jpg",
)

# Lanczos (a=3) support, in output pixels, used for the crop margin.
_FILTER_SUPPORT = 3.0


class BackgroundError(ValueError):
    """A background source or image cannot be used (message names the file)."""


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


def _check_size(width: int, height: int) -> tuple[int, int]:
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError):
        raise BackgroundError(f"output size must be integers, got {width!r} x {height!r}") from None
    if w != width or h != height or w < 1 or h < 1:
        raise BackgroundError(f"output size must be positive integers, got {width!r} x {height!r}")
    return w, h


def _safe_relpath(spec: Mapping[str, Any], root: Path) -> Path:
    rel = spec.get("path")
    if not isinstance(rel, str) or not rel:
        raise BackgroundError(f"background spec has no 'path': {dict(spec)!r}")
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or re.match(r"^[A-Za-z]:", rel):
        raise BackgroundError(f"background spec path {rel!r} must be relative to the source root {root}")
    return root.joinpath(*p.parts)


def _check_kind(spec: Mapping[str, Any], kind: str) -> None:
    if not isinstance(spec, Mapping):
        raise BackgroundError(f"background spec must be a dict, got {type(spec).__name__}")
    if spec.get("kind") != kind:
        raise BackgroundError(f"background spec of kind {spec.get('kind')!r} given to a {kind!r} source")


def _aspect_crop(img_w: float, img_h: float, out_w: int, out_h: int, scale: float, u: float, v: float):
    """Crop ``[x0, y0, x1, y1]`` (source pixels) with the output's aspect ratio.

    The largest crop of aspect ``out_w / out_h`` inside ``img_w x img_h`` is
    scaled by ``scale`` and placed at fractional position ``(u, v)`` in [0, 1]
    of the remaining slack.
    """
    aspect = out_w / out_h
    if img_w / img_h > aspect:
        ch_max, cw_max = img_h, img_h * aspect
    else:
        cw_max, ch_max = img_w, img_w / aspect
    cw, ch = cw_max * scale, ch_max * scale
    x0 = u * (img_w - cw)
    y0 = v * (img_h - ch)
    return [float(x0), float(y0), float(x0 + cw), float(y0 + ch)]


def _resize_channels(region: np.ndarray, box: Sequence[float], width: int, height: int) -> np.ndarray:
    """Resample a float region with Lanczos.

    ``region``: ``(h, w, c)`` float32; ``box``: ``(x0, y0, x1, y1)`` in region
    pixel-edge coordinates.  Returns ``(height, width, c)`` float32.
    """
    from PIL import Image

    region = np.ascontiguousarray(region, dtype=np.float32)
    out = np.empty((height, width, region.shape[2]), dtype=np.float32)
    box = tuple(float(b) for b in box)
    for c in range(region.shape[2]):
        im = Image.fromarray(np.ascontiguousarray(region[:, :, c]))  # float32 2-D -> mode "F"
        out[:, :, c] = np.asarray(im.resize((width, height), Image.Resampling.LANCZOS, box=box), dtype=np.float32)
    return out


def _margin(crop_w: float, crop_h: float, width: int, height: int) -> int:
    """Source-pixel margin covering the resampling filter's support."""
    s = max(1.0, crop_w / width, crop_h / height)
    return int(math.ceil(_FILTER_SUPPORT * s)) + 2


# ----------------------------------------------------------------------------
# base class
# ----------------------------------------------------------------------------


class BackgroundSource(abc.ABC):
    """Common interface of all background sources.

    Attributes
    ----------
    kind : str
        ``"photos"``, ``"panoramas"``, ``"skimage"`` or ``"white"``; also the
        ``"kind"`` of every spec the source produces.
    root : pathlib.Path or None
        Folder that spec paths are relative to (``None`` for :class:`White`).
    """

    kind: str = ""
    root: Path | None = None

    @abc.abstractmethod
    def describe(self) -> dict:
        """JSON-able description for ``dataset.json``: at least ``kind``,
        ``root`` (absolute path string or ``None``) and ``n_images``.
        :func:`open_source` accepts it back to reopen the source for loading."""
        ...

    def __len__(self) -> int:
        return int(self.describe()["n_images"])

    @abc.abstractmethod
    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None) -> dict:
        """Draw a background spec (a JSON-able dict).

        The random draws (their number and order) depend only on the source,
        never on the files' contents or on ``width``/``height``, so the spec
        sequence is a deterministic function of ``rng``'s state.  The spec
        holds ``kind``, ``path`` (relative to :attr:`root`) and the random
        parameters; when the output size ``width x height`` (pixels) is given,
        it is also resolved to a concrete ``crop`` ``[x0, y0, x1, y1]`` in
        source pixels (and ``exposure`` for panoramas), which :meth:`load`
        then uses verbatim.  Without the size, :meth:`load` resolves the same
        parameters for the size it is given.
        """
        ...

    @abc.abstractmethod
    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """Image for ``spec``: ``(height, width, 3)`` float32 linear RGB in [0, 1].

        Raises :class:`BackgroundError` (naming the file) when the image
        cannot be used.
        """
        ...

    def choose_loaded(
        self, rng: np.random.Generator, width: int, height: int, max_tries: int = 20
    ) -> tuple[dict, np.ndarray, list[str]]:
        """Choose and load, skipping unusable images.

        Draws specs with :meth:`choose` (resolved for ``width x height``)
        until one loads; every failure adds a warning string.  Deterministic
        given ``rng``'s state.  Returns ``(spec, image, warnings)`` with
        ``image`` of shape ``(height, width, 3)`` float32 linear RGB in
        [0, 1].  Raises :class:`BackgroundError` if ``max_tries`` attempts
        all fail.
        """
        width, height = _check_size(width, height)
        problems: list[str] = []
        for _ in range(max(1, int(max_tries))):
            spec = self.choose(rng, width, height)
            try:
                return spec, self.load(spec, width, height), problems
            except BackgroundError as exc:
                problems.append(f"skipped background {spec.get('path', spec.get('kind'))!r}: {exc}")
        raise BackgroundError(
            f"no usable background from {self.kind} source {self.root} after {len(problems)} tries; "
            f"last error: {problems[-1]}"
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r})" if self.root else f"{type(self).__name__}()"
