"""Shared pieces of the background sources: constants, the error type, the
:class:`BackgroundSource` interface and the crop helpers (the resampling
filter is :mod:`.resample`).

Crops are ``[x0, y0, x1, y1]`` in source pixels (floats, pixel-edge
coordinates: the full image is ``[0, 0, W, H]``); images are ``(height,
width, c)`` float32.
"""

from __future__ import annotations

import abc
import math
import re
import threading
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from ...errors import UserError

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

#: Panorama views: pitch of the optical axis above the horizon, degrees, uniform.
PANORAMA_PITCH_RANGE_DEG = (-10.0, 15.0)
#: Panorama views: roll about the optical axis, degrees, uniform.
PANORAMA_ROLL_RANGE_DEG = (-5.0, 5.0)
#: Panorama views: horizontal field of view (degrees) of the default camera,
#: used when :meth:`~BackgroundSource.choose` gets no intrinsics.
PANORAMA_DEFAULT_FOV_DEG = 55.0

# Panorama exposure (one rule, see ``panoramas``): exposure =
# min(TARGET_MEDIAN / median, HIGHLIGHT_LEVEL / percentile(HIGHLIGHT_PERCENTILE))
# of the luminance over the elevation band, clamped to EXPOSURE_RANGE; then the
# highlight shoulder above SHOULDER_KNEE.

#: Panorama exposure: elevation band (degrees, low, high) that the statistics
#: cover, weighted by solid angle: what views with pitch in
#: :data:`PANORAMA_PITCH_RANGE_DEG` and ~45 degree vertical fields of view see.
PANORAMA_EXPOSURE_BAND_DEG = (-35.0, 40.0)
#: Panorama exposure: the band's median linear luminance (Rec.709) is exposed
#: to this value unless the highlight bound is lower.
PANORAMA_TARGET_MEDIAN = 0.18
#: Panorama exposure: this percentile of the band's luminance ...
PANORAMA_HIGHLIGHT_PERCENTILE = 98.0
#: ... is exposed to at most this linear value (the shoulder then maps 4.0 to 0.958, sRGB 250).
PANORAMA_HIGHLIGHT_LEVEL = 4.0
#: Panorama exposure multiplier is clamped to this range (guards black panoramas).
PANORAMA_EXPOSURE_RANGE = (1.0 / 256.0, 256.0)
#: Panorama highlight shoulder: below this linear value (of a pixel's largest
#: channel) the exposed radiance is kept; above, it is compressed smoothly into [knee, 1).
PANORAMA_SHOULDER_KNEE = 0.6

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

# Support radius of the resampling filter (Catmull-Rom: 2), in output pixels,
# used for the crop margin.
_FILTER_SUPPORT = 2.0


class BackgroundError(UserError, ValueError):
    """A background source or image cannot be used (message names the file)."""


class PhotoNote(str):
    """A warning about one background image (a ``str``, as a view's ``Camera.json`` records
    it) that knows the image: ``photo``, its path relative to the source's root, so a run can
    say it once per image (:meth:`BackgroundSource.unreported`)."""

    photo: str

    def __new__(cls, text: str, photo: str) -> "PhotoNote":
        note = super().__new__(cls, text)
        note.photo = photo
        return note

    def __reduce__(self):
        return PhotoNote, (str(self), self.photo)


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


class DeferredBackground:
    """A view's background, made when it is needed: ``at(rows, cols)`` gives the ``(n, 3)``
    float32 linear values of those pixels (integer arrays of one length), ``full()`` the whole
    ``(height, width, 3)`` image. The composite asks only for the pixels the object does not
    cover (``pipeline.composite.composite``), so a panorama is projected there alone."""

    def __init__(self, width: int, height: int, at: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.width, self.height, self._at = int(width), int(height), at

    @classmethod
    def of(cls, image: np.ndarray) -> "DeferredBackground":
        """An image already made (a photo, decoded and resized whole)."""
        image = np.asarray(image, dtype=np.float32)
        return cls(image.shape[1], image.shape[0], lambda rows, cols: image[rows, cols])

    def at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return self._at(np.asarray(rows), np.asarray(cols))

    def full(self) -> np.ndarray:
        v, u = np.mgrid[0:self.height, 0:self.width]
        return self.at(v.ravel(), u.ravel()).reshape(self.height, self.width, -1)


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
    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None,
               intrinsics: Any = None) -> dict:
        """Draw a background spec (a JSON-able dict).

        The random draws (their number and order) depend only on the source,
        never on the files' contents, on ``width``/``height`` or on
        ``intrinsics``, so the spec sequence is a deterministic function of
        ``rng``'s state.  The spec holds ``kind``, ``path`` (relative to
        :attr:`root`) and the random parameters; when the output size
        ``width x height`` (pixels) is given, it is also resolved to what
        :meth:`load` then uses verbatim (a photo's ``crop`` ``[x0, y0, x1,
        y1]`` in source pixels, a panorama's ``camera``).  Without the size,
        :meth:`load` resolves the same parameters for the size it is given.

        ``intrinsics``: the render camera, an object with ``fx fy cx cy``
        (pixels, e.g. :class:`shapenetcoco.geometry.cameras.Intrinsics`) or None.
        Panoramas are projected through it; other sources ignore it.
        """
        ...

    @abc.abstractmethod
    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """Image for ``spec``: ``(height, width, 3)`` float32 linear RGB in [0, 1].

        Raises :class:`BackgroundError` (naming the file) when the image
        cannot be used.
        """
        ...

    def deferred(self, spec: Mapping[str, Any], width: int, height: int) -> DeferredBackground:
        """The background of ``spec`` for the composite (:class:`DeferredBackground`); a source
        that can make chosen pixels alone (panoramas) defers the work, others load now."""
        return DeferredBackground.of(self.load(spec, width, height))

    def load_warnings(self, spec: Mapping[str, Any], width: int, height: int) -> list[str]:
        """Warnings about a spec that loads (e.g. a photo upscaled to the output); none by default."""
        return []

    def unreported(self, warnings: Sequence[str]) -> list[str]:
        """The lines of ``warnings`` (a view's, from :meth:`choose_loaded`) to print: a
        :class:`PhotoNote` only if no earlier call of this source object saw one about its
        image (thread-safe: one source serves a run's builds), every other line as it is. The
        view's record keeps them all; a printed note says it is said once."""
        state = self.__dict__
        lock = state.setdefault("_said_lock", threading.Lock())
        lines = []
        with lock:
            said = state.setdefault("_said", set())
            for line in warnings:
                photo = getattr(line, "photo", None)
                if photo is None:
                    lines.append(line)
                elif photo not in said:
                    said.add(photo)
                    lines.append(f"{line} (said once per image in a run; each view's Camera.json records its own)")
        return lines

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_said_lock", None)
        return state

    def choose_loaded(
        self, rng: np.random.Generator, width: int, height: int, max_tries: int = 20, *, intrinsics: Any = None,
        defer: bool = False,
    ) -> tuple[dict, np.ndarray | DeferredBackground, list[str]]:
        """Choose and load, skipping unusable images.

        Draws specs with :meth:`choose` (resolved for ``width x height`` and
        ``intrinsics``, passed through) until one loads; every failure adds a
        warning string, and so does what :meth:`load_warnings` reports about
        the one that loads (each a :class:`PhotoNote` naming its image).  Deterministic given
        ``rng``'s state.  Returns
        ``(spec, image, warnings)`` with ``image`` of shape ``(height, width,
        3)`` float32 linear RGB in [0, 1], equal to ``load(spec, width,
        height)`` (with ``defer``: a :class:`DeferredBackground` of it, the spec checked
        as ``load`` checks it).  Raises :class:`BackgroundError` if ``max_tries`` attempts
        all fail.
        """
        width, height = _check_size(width, height)
        problems: list[str] = []
        for _ in range(max(1, int(max_tries))):
            spec = self.choose(rng, width, height, intrinsics=intrinsics)
            photo = str(spec.get("path", spec.get("kind")))
            try:
                image = self.deferred(spec, width, height) if defer else self.load(spec, width, height)
            except BackgroundError as exc:
                problems.append(PhotoNote(f"skipped background {photo!r}: {exc}", photo))
                continue
            return spec, image, problems + [PhotoNote(w, photo) for w in self.load_warnings(spec, width, height)]
        raise BackgroundError(
            f"no usable background from {self.kind} source {self.root} after {len(problems)} tries; "
            f"last error: {problems[-1]}"
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r})" if self.root else f"{type(self).__name__}()"
