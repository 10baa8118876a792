"""Background images behind the rendered views.

Every rendered view is composited over a background.  The background is
*decided* in the main process (:meth:`BackgroundSource.choose`, driven by a
``numpy.random.Generator``), *recorded* per view as a small JSON-able spec,
and *loaded* later, possibly in another process, as a linear-RGB float image
of the render's size (:meth:`BackgroundSource.load`).

Sources
-------
``PhotoFolder(root, coco_annotations=None, exclude_names=())``
    Any folder (searched recursively; symlinked folders and photo links that
    resolve outside it are left out, each kind said in one warning) of ``.jpg
    .jpeg .png .bmp .webp`` photos, e.g. a COCO ``train2017`` folder.  Optionally filtered with a COCO
    ``instances_*.json`` to drop photos showing given categories.
``BundledPanoramas()``
    The eight CC0 equirectangular HDR panoramas shipped in the ``bpy`` wheel
    (``<bpy>/<version>/datafiles/studiolights/world/*.exr``); a background is
    what the render's pinhole camera sees of one, at a random yaw, pitch and
    roll, exposed by one per-panorama rule with a highlight shoulder; the same
    panorama, rotated to match, can light the object
    (:meth:`BundledPanoramas.environment`).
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
  (:func:`srgb_to_linear`); resampling is done in linear light with a
  ringing-free filter (:mod:`.resample`: Catmull-Rom clamped to the range of
  each output pixel's source neighbourhood).
* Crops are ``[x0, y0, x1, y1]`` in source pixels (floats, pixel-edge
  coordinates: the full image is ``[0, 0, W, H]``) of the source image *as
  displayed*, i.e. after its EXIF orientation is applied.
* Neither this package nor ``shapenetcoco`` imports ``bpy`` or ``skimage``; their
  data folders are found with :func:`importlib.util.find_spec`.

Modules
-------
``base``
    Constants, :class:`BackgroundError`, :class:`BackgroundSource` (with
    :meth:`~BackgroundSource.unreported`: a run prints a photo's warning once,
    every view records its own, each a :class:`~.base.PhotoNote`) and the crop
    helpers.
``resample``, ``projection``
    The ringing-free filter and photo resizing; pinhole views of
    equirectangular panoramas (Blender's convention).
``photos``, ``decode``, ``coco``
    :class:`PhotoFolder` and :class:`SkimagePhotos`; photo decoding; COCO
    annotation parsing.
``panoramas``
    :class:`BundledPanoramas`, :func:`find_bundled_panorama_dir`, the
    exposure rule and highlight shoulder.
``wallpapers``
    :func:`fetch_wallpapers`: the nature photographs of Debian's ``mate-backgrounds`` (GPL-2+) as a
    photo folder with a ``LICENSES.json``.
``white``, ``factory``
    :class:`White`; :func:`open_source`.

The sRGB transfer functions live in :mod:`shapenetcoco.geometry.colour` and are
re-exported here.
"""

from __future__ import annotations

from ...geometry.colour import linear_to_srgb, srgb_to_linear
from .base import (
    JPEG_DRAFT_PIXELS,
    MAX_PIXELS,
    MIN_SIDE,
    PANORAMA_DEFAULT_FOV_DEG,
    PANORAMA_EXPOSURE_BAND_DEG,
    PANORAMA_EXPOSURE_RANGE,
    PANORAMA_HIGHLIGHT_LEVEL,
    PANORAMA_HIGHLIGHT_PERCENTILE,
    PANORAMA_PITCH_RANGE_DEG,
    PANORAMA_ROLL_RANGE_DEG,
    PANORAMA_SHOULDER_KNEE,
    PANORAMA_TARGET_MEDIAN,
    PHOTO_EXTENSIONS,
    PHOTO_SCALE_RANGE,
    SKIMAGE_PHOTO_NAMES,
    BackgroundError,
    BackgroundSource,
)
from .factory import open_source
from .panoramas import BundledPanoramas, find_bundled_panorama_dir
from .photos import PhotoFolder, SkimagePhotos
from .projection import camera_to_panorama, project_panorama
from .wallpapers import fetch_wallpapers
from .white import White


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
    "camera_to_panorama",
    "project_panorama",
    "fetch_wallpapers",
    "PHOTO_EXTENSIONS",
    "MAX_PIXELS",
    "MIN_SIDE",
    "JPEG_DRAFT_PIXELS",
    "SKIMAGE_PHOTO_NAMES",
    "PHOTO_SCALE_RANGE",
    "PANORAMA_DEFAULT_FOV_DEG",
    "PANORAMA_EXPOSURE_BAND_DEG",
    "PANORAMA_EXPOSURE_RANGE",
    "PANORAMA_HIGHLIGHT_LEVEL",
    "PANORAMA_HIGHLIGHT_PERCENTILE",
    "PANORAMA_PITCH_RANGE_DEG",
    "PANORAMA_ROLL_RANGE_DEG",
    "PANORAMA_SHOULDER_KNEE",
    "PANORAMA_TARGET_MEDIAN",
]
