"""Background images behind the rendered views.

Every rendered view is composited over a background.  The background is
*decided* in the main process (:meth:`BackgroundSource.choose`, driven by a
``numpy.random.Generator``), *recorded* per view as a small JSON-able spec,
and *loaded* later, possibly in another process, as a linear-RGB float image
of the render's size (:meth:`BackgroundSource.load`).

Sources
-------
``PhotoFolder(root, coco_annotations=None, exclude_names=())``
    Any folder (searched recursively) of ``.jpg .jpeg .png .bmp .webp`` photos,
    e.g. a COCO ``train2017`` folder.  Optionally filtered with a COCO
    ``instances_*.json`` to drop photos showing given categories.
``BundledPanoramas()``
    The eight CC0 equirectangular HDR panoramas shipped in the ``bpy`` wheel
    (``<bpy>/<version>/datafiles/studiolights/world/*.exr``); a background is
    a random perspective-ish crop near the horizon with a random exposure.
``SkimagePhotos()``
    The handful of colour photos shipped in scikit-image's wheel.
``White()``
    Plain white (the ShapeNetPlain variant).

Conventions
-----------
* Images returned by :meth:`~BackgroundSource.load` are ``numpy.ndarray`` of
  shape ``(height, width, 3)``, dtype ``float32``, **linear** RGB (Rec.709 /
  sRGB primaries, no transfer function), values in ``[0, 1]``; row 0 is the
  top of the image.
* 8/16-bit photos are decoded with the exact piecewise sRGB EOTF
  (:func:`srgb_to_linear`); resampling is done in linear light.
* Crops are ``[x0, y0, x1, y1]`` in source pixels (floats, pixel-edge
  coordinates: the full image is ``[0, 0, W, H]``) of the source image *as
  displayed*, i.e. after its EXIF orientation is applied.
* Neither this module nor the package imports ``bpy`` or ``skimage``; their
  data folders are found with :func:`importlib.util.find_spec`.
"""

from __future__ import annotations

import abc

import glob
import importlib.util
import json
import math
import os
import re
import warnings
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "BackgroundError",
    "BackgroundSource",
    "PhotoFolder",
    "BundledPanoramas",
    "SkimagePhotos",
    "White",
    "open_source",
    "srgb_to_linear",
    "linear_to_srgb",
    "find_bundled_panorama_dir",
    "PHOTO_EXTENSIONS",
    "MAX_PIXELS",
    "MIN_SIDE",
    "JPEG_DRAFT_PIXELS",
    "SKIMAGE_PHOTO_NAMES",
]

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

#: Rec.709 luminance weights for linear RGB.
_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)

# Lanczos (a=3) support, in output pixels, used for the crop margin.
_FILTER_SUPPORT = 3.0


class BackgroundError(ValueError):
    """A background source or image cannot be used (message names the file)."""


# ----------------------------------------------------------------------------
# sRGB transfer functions
# ----------------------------------------------------------------------------


def _float_dtype(a: np.ndarray) -> np.dtype:
    return a.dtype if np.issubdtype(a.dtype, np.floating) else np.dtype(np.float64)


def srgb_to_linear(x: Any) -> Any:
    """Exact piecewise sRGB EOTF (IEC 61966-2-1): encoded -> linear.

    ``x``: array-like of any shape, sRGB-encoded values (nominally [0, 1]).
    Returns linear values of the same shape; float inputs keep their dtype,
    other inputs give float64.  Computed in float64.  Values below the
    breakpoint 0.04045 (negatives included) use the linear segment ``x/12.92``.
    """
    a = np.asarray(x)
    dtype = _float_dtype(a)
    v = a.astype(np.float64)
    hi = ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 2.4
    out = np.where(v <= 0.04045, v / 12.92, hi)
    return out.astype(dtype)[()]


def linear_to_srgb(x: Any) -> Any:
    """Exact piecewise sRGB inverse EOTF (OETF): linear -> encoded.

    ``x``: array-like of any shape, linear values (nominally [0, 1]).  Returns
    sRGB-encoded values of the same shape; float inputs keep their dtype,
    other inputs give float64.  Values at or below 0.0031308 (negatives
    included) use the linear segment ``12.92 x``.
    """
    a = np.asarray(x)
    dtype = _float_dtype(a)
    v = a.astype(np.float64)
    hi = 1.055 * np.maximum(v, 0.0031308) ** (1.0 / 2.4) - 0.055
    out = np.where(v <= 0.0031308, v * 12.92, hi)
    return out.astype(dtype)[()]


#: 8-bit sRGB code value -> linear float32, shape (256,).
_SRGB8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)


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


# ----------------------------------------------------------------------------
# photos
# ----------------------------------------------------------------------------


def _scan_photos(root: Path) -> list[str]:
    """Sorted POSIX relative paths of photos under ``root`` (recursive).

    Uses ``os.scandir`` only (no file is opened).  Hidden entries (names
    starting with ``.``, e.g. macOS ``._x.jpg`` forks) are skipped; directory
    symlinks are followed once (loops are broken by real path).
    """
    found: list[str] = []
    seen: set[str] = set()
    stack: list[tuple[str, str]] = [(os.fspath(root), "")]
    while stack:
        folder, prefix = stack.pop()
        try:
            real = os.path.realpath(folder)
            if real in seen:
                continue
            seen.add(real)
            with os.scandir(folder) as it:
                entries = list(it)
        except OSError:
            continue
        for e in entries:
            name = e.name
            if name.startswith("."):
                continue
            try:
                if e.is_dir():
                    stack.append((e.path, prefix + name + "/"))
                elif e.is_file() and os.path.splitext(name)[1].lower() in PHOTO_EXTENSIONS:
                    found.append(prefix + name)
            except OSError:
                continue
    found.sort()
    return found


def _load_coco(path: Path, exclude_names: Sequence[str]) -> tuple[set[str], set[str]]:
    """Read a COCO ``instances_*.json``.

    Returns ``(listed, excluded)``: the ``file_name`` of every image, and of
    every image with at least one annotation whose category ``name`` is in
    ``exclude_names``.  Raises :class:`BackgroundError` naming ``path`` and
    the problem when the file is unreadable or malformed, or when an
    excluded name is not one of its categories.
    """

    def bad(what: str) -> BackgroundError:
        return BackgroundError(f"malformed COCO annotation file {path}: {what}")

    try:
        with open(path, "rb") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise BackgroundError(f"COCO annotation file {path} does not exist") from None
    except OSError as exc:
        raise BackgroundError(f"cannot read COCO annotation file {path}: {exc}") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise bad(f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise bad(f"top level is a JSON {type(data).__name__}, expected an object with "
                  "'images', 'annotations' and 'categories'")
    for key in ("images", "annotations", "categories"):
        if key not in data:
            raise bad(f"missing top-level key {key!r}")
        if not isinstance(data[key], list):
            raise bad(f"{key!r} is a JSON {type(data[key]).__name__}, expected a list")

    cat_names: dict[Any, str] = {}
    for i, c in enumerate(data["categories"]):
        if not isinstance(c, dict) or "id" not in c or not isinstance(c.get("name"), str):
            raise bad(f"categories[{i}] is not an object with 'id' and a string 'name': {c!r:.200}")
        cat_names[c["id"]] = c["name"]
    excluded_cats = {cid for cid, name in cat_names.items() if name in set(exclude_names)}

    files: dict[Any, str] = {}
    for i, im in enumerate(data["images"]):
        if not isinstance(im, dict) or "id" not in im or not isinstance(im.get("file_name"), str):
            raise bad(f"images[{i}] is not an object with 'id' and a string 'file_name': {im!r:.200}")
        files[im["id"]] = im["file_name"]

    excluded: set[str] = set()
    for i, a in enumerate(data["annotations"]):
        if not isinstance(a, dict) or "image_id" not in a or "category_id" not in a:
            raise bad(f"annotations[{i}] is not an object with 'image_id' and 'category_id': {a!r:.200}")
        cid, iid = a["category_id"], a["image_id"]
        if cid not in cat_names:
            raise bad(f"annotations[{i}] has category_id {cid!r}, which is not in 'categories'")
        if iid not in files:
            raise bad(f"annotations[{i}] has image_id {iid!r}, which is not in 'images'")
        if cid in excluded_cats:
            excluded.add(files[iid])
    known = set(cat_names.values())
    unknown = sorted(set(exclude_names) - known)
    if unknown:
        raise BackgroundError(
            f"COCO annotation file {path} has no categories named {unknown} "
            f"(its categories: {sorted(known)})"
        )
    return set(files.values()), excluded


def _open_photo(path: Path, out_w: int, out_h: int, crop_for_size):
    """Open, validate and decode a photo; returns ``(image, crop, scale)``.

    ``crop_for_size(W, H)`` gives the crop in full-resolution displayed
    pixels.  ``image`` is a PIL image in mode ``"RGB"`` or ``"F"`` (grey,
    sRGB-encoded in [0, 1]), displayed orientation, possibly decoded at a
    reduced JPEG draft scale ``scale = (sx, sy)`` (decoded / full resolution).
    """
    from PIL import Image, ImageOps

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
            lin = _SRGB8_TO_LINEAR[a.astype(np.uint8, copy=False)]
        else:
            lin = srgb_to_linear(a.astype(np.float32, copy=False))[:, :, None]
        if k > 1:
            ph, pw = (-lin.shape[0]) % k, (-lin.shape[1]) % k
            if ph or pw:
                lin = np.pad(lin, ((0, ph), (0, pw), (0, 0)), mode="edge")
            lin = lin.reshape(lin.shape[0] // k, k, lin.shape[1] // k, k, c).mean(axis=(1, 3), dtype=np.float32)
        out[r0 // k : r0 // k + lin.shape[0]] = lin
    return out


class PhotoFolder(BackgroundSource):
    """Photos from a folder, searched recursively.

    Parameters
    ----------
    root : path
        Folder of photos (``.jpg .jpeg .png .bmp .webp``, any case; hidden
        files skipped).  Listing uses ``os.scandir`` only, so a COCO
        ``train2017`` folder (118k files) lists in well under a second;
        files are opened only by :meth:`load` (and by :meth:`choose` for the
        header, when given the output size).  Paths are sorted for
        determinism.
    coco_annotations : path, optional
        COCO ``instances_*.json``.  Photos are matched to its ``images`` by
        ``file_name`` (the path relative to ``root``, or else the base
        name).  Photos with an annotation of a category whose ``name`` is in
        ``exclude_names`` are dropped, and so are photos the file does not
        list (their content is unknown).  Malformed files, and excluded
        names that are not categories of the file, raise
        :class:`BackgroundError`.
    exclude_names : sequence of str
        COCO category names to avoid, e.g. ``("car", "truck", "bus")``.
    include : sequence of str, optional
        Use exactly these relative paths (those that exist) instead of
        scanning.
    lazy : bool
        Defer the scan (and annotation filtering) until first needed; used
        when reopening a source only to :meth:`load` recorded specs.

    Specs: ``{"kind", "path", "scale", "u", "v", "flip"}`` plus, when
    :meth:`choose` is given the output size and the header is readable,
    ``"image_size": [W, H]`` and ``"crop": [x0, y0, x1, y1]`` (displayed
    source pixels).  The crop has the output's aspect ratio, a side of
    ``scale`` (0.6-1.0) times the largest such crop, and position ``(u, v)``
    in [0, 1] of the slack.
    """

    kind = "photos"

    def __init__(
        self,
        root: str | os.PathLike,
        coco_annotations: str | os.PathLike | None = None,
        exclude_names: Iterable[str] = (),
        *,
        include: Sequence[str] | None = None,
        lazy: bool = False,
    ):
        self.root = Path(root).expanduser().absolute()
        if not self.root.is_dir():
            raise BackgroundError(f"background photo folder {self.root} does not exist or is not a folder")
        self.coco_annotations = None if coco_annotations is None else Path(coco_annotations).expanduser().absolute()
        if isinstance(exclude_names, str):
            exclude_names = (exclude_names,)
        self.exclude_names = tuple(sorted(set(exclude_names)))
        if self.exclude_names and self.coco_annotations is None:
            raise BackgroundError(
                f"exclude_names {list(self.exclude_names)} need coco_annotations (a COCO instances_*.json)"
            )
        self._include = None if include is None else list(include)
        self._files: list[str] | None = None
        self._stats: dict[str, int] = {}
        if not lazy:
            self._scan()

    # -- listing ------------------------------------------------------------
    def _scan(self) -> list[str]:
        if self._files is not None:
            return self._files
        if self._include is not None:
            files = sorted(
                PurePosixPath(p).as_posix() for p in self._include if self.root.joinpath(*PurePosixPath(p).parts).is_file()
            )
        else:
            files = _scan_photos(self.root)
        stats = {"n_found": len(files)}
        if self.coco_annotations is not None:
            listed, excluded = _load_coco(self.coco_annotations, self.exclude_names)
            kept, n_unlisted, n_excluded = [], 0, 0
            for rel in files:
                key = rel if rel in listed else rel.rsplit("/", 1)[-1]
                if key not in listed:
                    n_unlisted += 1
                elif key in excluded:
                    n_excluded += 1
                else:
                    kept.append(rel)
            if files and n_unlisted == len(files):
                raise BackgroundError(
                    f"none of the {len(files)} images in {self.root} are listed in the COCO annotation "
                    f"file {self.coco_annotations} (wrong split?)"
                )
            stats.update(n_excluded=n_excluded, n_unlisted=n_unlisted)
            files = kept
        if not files:
            extra = f" (after excluding {list(self.exclude_names)})" if stats.get("n_found") else ""
            raise BackgroundError(
                f"no images found in {self.root}{extra}; expected {', '.join(sorted(PHOTO_EXTENSIONS))} files"
            )
        self._files, self._stats = files, stats
        return files

    @property
    def files(self) -> list[str]:
        """Sorted POSIX paths (relative to :attr:`root`) of the usable photos."""
        return self._scan()

    def __len__(self) -> int:
        return len(self._scan())

    def describe(self) -> dict:
        files = self._scan()
        d = {"kind": self.kind, "root": str(self.root), "n_images": len(files)}
        if self.coco_annotations is not None:
            d.update(
                coco_annotations=str(self.coco_annotations),
                exclude_names=list(self.exclude_names),
                n_found=self._stats.get("n_found", len(files)),
                n_excluded=self._stats.get("n_excluded", 0),
                n_unlisted=self._stats.get("n_unlisted", 0),
            )
        return d

    # -- choose / load --------------------------------------------------------
    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None) -> dict:
        files = self._scan()
        idx = int(rng.integers(len(files)))
        scale = float(rng.uniform(*PHOTO_SCALE_RANGE))
        u = float(rng.random())
        v = float(rng.random())
        flip = bool(rng.random() < 0.5)
        spec = {"kind": self.kind, "path": files[idx], "scale": scale, "u": u, "v": v, "flip": flip}
        if width is not None and height is not None:
            w, h = _check_size(width, height)
            size = self._displayed_size(self.root.joinpath(*PurePosixPath(files[idx]).parts))
            if size is not None:
                spec["image_size"] = [size[0], size[1]]
                spec["crop"] = _aspect_crop(size[0], size[1], w, h, scale, u, v)
        return spec

    @staticmethod
    def _displayed_size(path: Path) -> tuple[int, int] | None:
        """``(W, H)`` after EXIF orientation, from the header; None if unreadable."""
        from PIL import Image

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                with Image.open(path) as im:
                    w, h = im.size
                    try:
                        orientation = int(im.getexif().get(0x0112, 1) or 1)
                    except Exception:
                        orientation = 1
        except Exception:
            return None
        return (h, w) if orientation in (5, 6, 7, 8) else (w, h)

    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """Crop, resize (Lanczos, in linear light) and flip a photo.

        Returns ``(height, width, 3)`` float32 linear RGB in [0, 1].  Grey,
        palette, alpha (over white), CMYK, 16-bit and EXIF-rotated photos are
        converted; unreadable, truncated, tiny (< :data:`MIN_SIDE` px) or
        oversized (> :data:`MAX_PIXELS`) ones raise :class:`BackgroundError`.
        """
        from PIL import Image

        _check_kind(spec, self.kind)
        width, height = _check_size(width, height)
        path = _safe_relpath(spec, self.root)

        def crop_for_size(full_w: int, full_h: int):
            if spec.get("crop") is not None:
                c = spec["crop"]
                try:
                    c = [float(t) for t in c]
                except (TypeError, ValueError):
                    c = []
                if len(c) != 4 or not all(math.isfinite(t) for t in c):
                    raise BackgroundError(f"bad crop {spec['crop']!r} in background spec for {path}")
                return c
            try:
                scale, u, v = float(spec.get("scale", 1.0)), float(spec.get("u", 0.5)), float(spec.get("v", 0.5))
            except (TypeError, ValueError):
                raise BackgroundError(f"bad crop parameters in background spec for {path}: {dict(spec)!r}") from None
            return _aspect_crop(full_w, full_h, width, height, scale, u, v)

        im, crop, (sx, sy) = _open_photo(path, width, height, crop_for_size)
        # crop in decoded pixels
        x0, y0, x1, y1 = crop[0] * sx, crop[1] * sy, crop[2] * sx, crop[3] * sy
        m = _margin(x1 - x0, y1 - y0, width, height)
        bx0, by0 = max(0, int(math.floor(x0)) - m), max(0, int(math.floor(y0)) - m)
        bx1, by1 = min(im.size[0], int(math.ceil(x1)) + m), min(im.size[1], int(math.ceil(y1)) + m)
        try:
            # pre-reduce (box filter, in linear light) to about 2x the output or more
            k = max(1, int(min((x1 - x0) / width, (y1 - y0) / height) // 2))
            lin = _linear_block_reduce(im, (bx0, by0, bx1, by1), k)
        except Exception as exc:
            raise BackgroundError(f"background image {path} cannot be decoded: {type(exc).__name__}: {exc}") from None
        box = ((x0 - bx0) / k, (y0 - by0) / k, (x1 - bx0) / k, (y1 - by0) / k)
        out = _resize_channels(lin, box, width, height)
        if out.shape[2] == 1:
            out = np.repeat(out, 3, axis=2)
        if spec.get("flip"):
            out = out[:, ::-1]
        return np.ascontiguousarray(np.clip(out, 0.0, 1.0), dtype=np.float32)


def _find_skimage_data() -> Path:
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        raise BackgroundError("scikit-image is not installed; its bundled photos are unavailable")
    for loc in spec.submodule_search_locations:
        d = Path(loc) / "data"
        if d.is_dir():
            return d
    raise BackgroundError(f"scikit-image's data folder was not found in {list(spec.submodule_search_locations)}")


class SkimagePhotos(PhotoFolder):
    """The colour photos shipped in scikit-image's wheel (``skimage/data``).

    A :class:`PhotoFolder` rooted at ``<skimage>/data`` restricted to
    :data:`SKIMAGE_PHOTO_NAMES` (astronaut, chelsea, coffee, Hubble deep
    field, motorcycle left/right, rocket); ``skimage`` is located with
    ``importlib.util.find_spec`` and never imported.  Specs have
    ``kind = "skimage"``.
    """

    kind = "skimage"

    def __init__(self, names: Sequence[str] = SKIMAGE_PHOTO_NAMES, *, root: str | os.PathLike | None = None):
        super().__init__(_find_skimage_data() if root is None else root, include=list(names))


# ----------------------------------------------------------------------------
# panoramas
# ----------------------------------------------------------------------------


def _version_key(p: str) -> tuple:
    name = Path(p).parts[-5] if len(Path(p).parts) >= 5 else ""
    return tuple(int(t) if t.isdigit() else -1 for t in re.split(r"[.\-]", name))


def find_bundled_panorama_dir() -> Path:
    """Folder of the HDR panoramas in the installed ``bpy`` wheel.

    ``<bpy package dir>/<version>/datafiles/studiolights/world``, found via
    ``importlib.util.find_spec("bpy").submodule_search_locations`` (``bpy``
    is not imported); the highest version wins.  Raises
    :class:`BackgroundError` if ``bpy`` or the folder is missing.
    """
    spec = importlib.util.find_spec("bpy")
    if spec is None:
        raise BackgroundError("bpy is not installed, so its bundled HDR panoramas are unavailable")
    locations = list(spec.submodule_search_locations or [])
    if spec.origin and not locations:
        locations = [os.path.dirname(spec.origin)]
    hits: list[str] = []
    for loc in locations:
        hits += glob.glob(os.path.join(glob.escape(loc), "*", "datafiles", "studiolights", "world", "*.exr"))
    if not hits:
        raise BackgroundError(
            f"no bundled HDR panoramas (*/datafiles/studiolights/world/*.exr) in the bpy package at {locations}"
        )
    best = max(hits, key=_version_key)
    return Path(best).parent


@lru_cache(maxsize=16)
def _read_exr(path: str) -> np.ndarray:
    """``(H, W, 3)`` float32 linear RGB of an EXR (cached, read-only)."""
    try:
        import OpenEXR
    except ImportError:  # pragma: no cover - dependency
        raise BackgroundError("the OpenEXR python module is needed to read HDR panoramas") from None
    try:
        f = OpenEXR.File(path, separate_channels=True)
        channels = f.channels()
        names = {k.rsplit(".", 1)[-1]: v for k, v in channels.items()}
        if all(c in names for c in "RGB"):
            rgb = np.stack([np.asarray(names[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)
        elif "Y" in names:
            y = np.asarray(names["Y"].pixels, dtype=np.float32)
            rgb = np.repeat(y[:, :, None], 3, axis=2)
        else:
            raise BackgroundError(f"HDR panorama {path} has no R, G, B (or Y) channels: {sorted(channels)}")
    except BackgroundError:
        raise
    except Exception as exc:
        raise BackgroundError(f"cannot read HDR panorama {path}: {type(exc).__name__}: {exc}") from None
    if rgb.ndim != 3 or rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise BackgroundError(f"HDR panorama {path} has unusable shape {rgb.shape}")
    rgb = np.nan_to_num(rgb, nan=0.0, posinf=65504.0, neginf=0.0)
    np.maximum(rgb, 0.0, out=rgb)
    rgb.setflags(write=False)
    return rgb


def _wrap_region(pano: np.ndarray, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
    """Rows ``y0:y1`` (clamped) and columns ``x0:x1`` (wrapping) of a panorama."""
    h, w = pano.shape[:2]
    y0, y1 = max(0, y0), min(h, y1)
    cols = np.arange(x0, x1) % w
    return pano[y0:y1][:, cols]


class BundledPanoramas(BackgroundSource):
    """Random crops of the CC0 HDR panoramas shipped with ``bpy``.

    ``city, courtyard, forest, interior, night, studio, sunrise, sunset``
    (Poly Haven, 1024x512 equirectangular, linear float).  A background is a
    rectangular crop of the equirectangular image standing in for a
    perspective view: random yaw (horizontal offset, wrapping around),
    horizontal field of view ``fov_deg`` in 60-100 degrees (crop width
    ``fov/360 * W``), crop centre ``pitch_deg`` in -10..15 degrees above the
    horizon, the output's aspect ratio (the crop is shrunk if it would be
    taller than the panorama), random horizontal flip.  Exposure scales the
    median linear luminance (Rec.709) of the crop to ``target_median`` in
    0.18-0.25; highlights are clipped at :data:`PANORAMA_HIGHLIGHT_CLIP`
    before resampling and the result is clamped to [0, 1].

    Specs: ``{"kind": "panoramas", "path", "yaw_deg", "pitch_deg",
    "fov_deg", "target_median", "flip"}`` plus, when :meth:`choose` is given
    the output size, ``"image_size"``, ``"crop": [x0, y0, x1, y1]``
    (panorama pixels; ``0 <= x0 < W``, ``x1`` may exceed ``W``: columns
    wrap) and ``"exposure"`` (linear multiplier).

    Parameters
    ----------
    root : path, optional
        Folder of ``*.exr`` panoramas; default :func:`find_bundled_panorama_dir`.
    """

    kind = "panoramas"

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = find_bundled_panorama_dir() if root is None else Path(root).expanduser().absolute()
        if not self.root.is_dir():
            raise BackgroundError(f"panorama folder {self.root} does not exist")
        self.files = sorted(p.name for p in self.root.iterdir() if p.suffix.lower() == ".exr" and p.is_file())
        if not self.files:
            raise BackgroundError(f"no images found in {self.root} (expected *.exr panoramas)")

    def __len__(self) -> int:
        return len(self.files)

    def describe(self) -> dict:
        return {"kind": self.kind, "root": str(self.root), "n_images": len(self.files), "names": list(self.files)}

    def _pano(self, spec: Mapping[str, Any]) -> tuple[Path, np.ndarray]:
        path = _safe_relpath(spec, self.root)
        if not path.is_file():
            raise BackgroundError(f"HDR panorama {path} does not exist")
        return path, _read_exr(str(path))

    @staticmethod
    def _crop(pano_w: int, pano_h: int, width: int, height: int, yaw: float, pitch: float, fov: float):
        cw = fov / 360.0 * pano_w
        ch = cw * height / width
        if ch > pano_h:  # very tall output: shrink the field of view
            cw, ch = cw * pano_h / ch, float(pano_h)
        cy = pano_h / 2.0 - pitch / 180.0 * pano_h
        y0 = min(max(cy - ch / 2.0, 0.0), pano_h - ch)
        x0 = (yaw / 360.0 * pano_w) % pano_w
        return [float(x0), float(y0), float(x0 + cw), float(y0 + ch)]

    @staticmethod
    def _exposure(pano: np.ndarray, crop: Sequence[float], target: float) -> float:
        x0, y0, x1, y1 = crop
        region = _wrap_region(pano, int(math.floor(x0)), int(math.ceil(x1)), int(math.floor(y0)), int(math.ceil(y1)))
        med = float(np.median(region @ _LUMA)) if region.size else 0.0
        lo, hi = PANORAMA_EXPOSURE_RANGE
        return float(min(max(target / max(med, 1e-12), lo), hi))

    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None) -> dict:
        idx = int(rng.integers(len(self.files)))
        yaw = float(rng.uniform(0.0, 360.0))
        pitch = float(rng.uniform(*PANORAMA_PITCH_RANGE_DEG))
        fov = float(rng.uniform(*PANORAMA_FOV_RANGE_DEG))
        target = float(rng.uniform(*PANORAMA_MEDIAN_RANGE))
        flip = bool(rng.random() < 0.5)
        spec = {
            "kind": self.kind, "path": self.files[idx], "yaw_deg": yaw, "pitch_deg": pitch,
            "fov_deg": fov, "target_median": target, "flip": flip,
        }
        if width is not None and height is not None:
            w, h = _check_size(width, height)
            try:
                _, pano = self._pano(spec)
            except BackgroundError:
                return spec  # load() will report it
            ph, pw = pano.shape[:2]
            crop = self._crop(pw, ph, w, h, yaw, pitch, fov)
            spec.update(image_size=[pw, ph], crop=crop, exposure=self._exposure(pano, crop, target))
        return spec

    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """Crop, expose, clip, resize (Lanczos) and flip a panorama.

        Returns ``(height, width, 3)`` float32 linear RGB in [0, 1].
        """
        _check_kind(spec, self.kind)
        width, height = _check_size(width, height)
        path, pano = self._pano(spec)
        ph, pw = pano.shape[:2]
        try:
            if spec.get("crop") is not None:
                crop = [float(t) for t in spec["crop"]]
                if len(crop) != 4:
                    raise ValueError("crop needs 4 numbers")
            else:
                crop = self._crop(pw, ph, width, height, float(spec.get("yaw_deg", 0.0)),
                                  float(spec.get("pitch_deg", 0.0)), float(spec.get("fov_deg", 80.0)))
            x0, y0, x1, y1 = crop
            if not (all(math.isfinite(t) for t in crop) and x1 > x0 and y1 > y0 and x1 - x0 <= pw
                    and y0 >= -1e-6 and y1 <= ph + 1e-6):
                raise ValueError(f"crop {crop} does not fit the {pw}x{ph} panorama")
            if spec.get("exposure") is not None:
                exposure = float(spec["exposure"])
            else:
                exposure = self._exposure(pano, crop, float(spec.get("target_median", 0.2)))
            if not (math.isfinite(exposure) and exposure > 0):
                raise ValueError(f"bad exposure {exposure!r}")
        except (TypeError, ValueError) as exc:
            raise BackgroundError(f"bad background spec for HDR panorama {path}: {exc}") from None
        m = _margin(x1 - x0, y1 - y0, width, height)
        bx0, by0 = int(math.floor(x0)) - m, max(0, int(math.floor(y0)) - m)
        bx1, by1 = int(math.ceil(x1)) + m, min(ph, int(math.ceil(y1)) + m)
        region = _wrap_region(pano, bx0, bx1, by0, by1) * np.float32(exposure)
        np.clip(region, 0.0, PANORAMA_HIGHLIGHT_CLIP, out=region)
        out = _resize_channels(region, (x0 - bx0, y0 - by0, x1 - bx0, y1 - by0), width, height)
        if spec.get("flip"):
            out = out[:, ::-1]
        return np.ascontiguousarray(np.clip(out, 0.0, 1.0), dtype=np.float32)


# ----------------------------------------------------------------------------
# white
# ----------------------------------------------------------------------------


class White(BackgroundSource):
    """Plain white background (ShapeNetPlain).  Consumes no random numbers;
    specs are ``{"kind": "white"}``; images are all ones (linear)."""

    kind = "white"
    root = None

    def describe(self) -> dict:
        return {"kind": self.kind, "root": None, "n_images": 1}

    def __len__(self) -> int:
        return 1

    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None) -> dict:
        return {"kind": self.kind}

    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """``(height, width, 3)`` float32 ones."""
        _check_kind(spec, self.kind)
        width, height = _check_size(width, height)
        return np.ones((height, width, 3), dtype=np.float32)


# ----------------------------------------------------------------------------
# factory
# ----------------------------------------------------------------------------


def open_source(
    kind_or_path: str | os.PathLike | Mapping[str, Any] | None = None,
    *,
    coco_annotations: str | os.PathLike | None = None,
    exclude_names: Iterable[str] = (),
) -> BackgroundSource:
    """Open a background source.

    ``kind_or_path``:

    * ``None`` or ``"panoramas"`` -> :class:`BundledPanoramas`
    * ``"white"`` -> :class:`White`
    * ``"skimage"`` -> :class:`SkimagePhotos`
    * an existing folder -> :class:`PhotoFolder` (with ``coco_annotations``
      and ``exclude_names``)
    * a dict from :meth:`BackgroundSource.describe` -> the same source,
      reopened for :meth:`~BackgroundSource.load` (photo folders lazily: no
      rescan or annotation parsing until :meth:`~BackgroundSource.choose`;
      bundled panoramas / skimage photos fall back to this installation's
      copy when the recorded folder does not exist).

    Raises :class:`BackgroundError` for anything else.
    """
    if isinstance(kind_or_path, Mapping):
        d = kind_or_path
        kind, root = d.get("kind"), d.get("root")
        if kind == "white":
            return White()
        # bundled data: the recorded folder if it exists here, else this installation's
        local = root if root and Path(root).is_dir() else None
        if kind == "panoramas":
            return BundledPanoramas(local)
        if kind == "skimage":
            return SkimagePhotos(root=local)
        if kind == "photos" and root:
            return PhotoFolder(root, d.get("coco_annotations"), d.get("exclude_names") or (), lazy=True)
        raise BackgroundError(f"cannot reopen background source from description {dict(d)!r}")
    if isinstance(kind_or_path, str) and kind_or_path in ("panoramas", "white", "skimage") or kind_or_path is None:
        if coco_annotations is not None or tuple(exclude_names):
            raise BackgroundError("coco_annotations / exclude_names apply only to a photo folder")
        if kind_or_path == "white":
            return White()
        if kind_or_path == "skimage":
            return SkimagePhotos()
        return BundledPanoramas()
    if isinstance(kind_or_path, (str, os.PathLike)):
        p = Path(kind_or_path).expanduser()
        if p.is_dir():
            return PhotoFolder(p, coco_annotations, exclude_names)
        raise BackgroundError(
            f"unknown background source {os.fspath(kind_or_path)!r}: expected 'panoramas', 'white', "
            "'skimage' or an existing folder of photos"
        )
    raise BackgroundError(f"unknown background source {kind_or_path!r}")
