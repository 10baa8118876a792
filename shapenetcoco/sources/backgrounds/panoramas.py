"""HDR panorama backgrounds: :class:`BundledPanoramas` (pinhole views of the
CC0 equirectangular panoramas shipped with ``bpy``) and
:func:`find_bundled_panorama_dir`.  ``bpy`` is located with
:func:`importlib.util.find_spec`, never imported; EXRs are read with
:mod:`shapenetcoco.dataset.exr`.

A background is what a pinhole camera (the render's intrinsics) sees of the
panorama, projected with :func:`.projection.project_panorama` (Blender's
equirectangular convention, ringing-free filter), so that Blender can light
the object with the same panorama, rotated to match
(:meth:`BundledPanoramas.environment`).

Exposure (one rule)
-------------------
Per panorama (not per view, so it is known before any image is made, and is
the world strength the renderer lights the object with), from the Rec.709
luminance ``L`` of the panorama's pixels with elevations in
:data:`~.base.PANORAMA_EXPOSURE_BAND_DEG`, weighted by solid angle
(``cos(elevation)``)::

    exposure = min(TARGET_MEDIAN / median(L), HIGHLIGHT_LEVEL / percentile(L, HIGHLIGHT_PERCENTILE))

clamped to :data:`~.base.PANORAMA_EXPOSURE_RANGE` (constants
``PANORAMA_*`` in :mod:`.base`: 0.18, 4.0, the 98th percentile).  A scene
whose median is dark but whose sky or lamps are bright (night, studio) is
brightened only until its brightest 2 % reach 4.0, instead of until the
median is mid-grey; a scene with a bright sky is darkened until the sky fits.

The exposed radiance ``x = exposure * pano`` is then mapped into [0, 1) by a
hue-preserving highlight shoulder on each pixel's largest channel ``m``:
``m' = m`` up to the knee ``k`` (:data:`~.base.PANORAMA_SHOULDER_KNEE`, 0.6),
above it ``m' = k + (1 - k) t / (1 + t)`` with ``t = (m - k) / (1 - k)``
(continuous with slope 1 at the knee, ``m' -> 1`` as ``m -> inf``); the pixel
is scaled by ``m' / m``.  A channel reaches the 8-bit code 255 only where the
pixel's largest channel exceeds about 36 after exposure (the sun's disc, a
bare lamp); a 98th-percentile highlight (4.0) lands at code 250, and a bright
blue sky stays blue instead of turning white.  The shoulder applies to the
background image only; the renderer lights with ``exposure * pano``.

Measured on the eight bundled panoramas (96 random views at 160x120 through
the original camera scaled down, f = 154.3 px; tests/test_background_projection.py):
no pixel at sRGB (255, 255, 255); median luminance per panorama city 0.17,
courtyard 0.16, forest 0.08, interior 0.13, night 0.10, studio 0.10,
sunrise 0.22, sunset 0.17; exposures 0.42 (courtyard) to 15.7 (studio).
"""

from __future__ import annotations

import glob
import importlib.util
import math
import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ...geometry.colour import LUMA
from .base import (
    PANORAMA_DEFAULT_FOV_DEG,
    PANORAMA_EXPOSURE_BAND_DEG,
    PANORAMA_EXPOSURE_RANGE,
    PANORAMA_HIGHLIGHT_LEVEL,
    PANORAMA_HIGHLIGHT_PERCENTILE,
    PANORAMA_PITCH_RANGE_DEG,
    PANORAMA_ROLL_RANGE_DEG,
    PANORAMA_SHOULDER_KNEE,
    PANORAMA_TARGET_MEDIAN,
    BackgroundError,
    BackgroundSource,
    DeferredBackground,
    _check_kind,
    _check_size,
    _safe_relpath,
)
from .projection import camera_to_panorama, default_camera, project_panorama, project_pixels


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
def _read_panorama(path: str) -> np.ndarray:
    """``(H, W, 3)`` float32 linear RGB of an EXR (cached, read-only).

    Uses the first part's ``R``, ``G``, ``B`` channels (of any layer: the
    last component of the channel name counts), else its ``Y`` channel
    repeated.  NaN -> 0, +inf -> 65504 (the half-float maximum), negatives
    -> 0.
    """
    try:
        from ...dataset.exr import ExrError, read_part_channels
    except ImportError:  # pragma: no cover - dependency
        raise BackgroundError("the OpenEXR python module is needed to read HDR panoramas") from None
    try:
        channels = read_part_channels(path)
    except ExrError as exc:
        cause = exc.__cause__ or exc
        raise BackgroundError(f"cannot read HDR panorama {path}: {type(cause).__name__}: {cause}") from None
    try:
        names = {k.rsplit(".", 1)[-1]: v for k, v in channels.items()}
        if all(c in names for c in "RGB"):
            rgb = np.stack([names[c] for c in "RGB"], axis=-1)
        elif "Y" in names:
            rgb = np.repeat(names["Y"][:, :, None], 3, axis=2)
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


def _weighted_percentiles(values: np.ndarray, weights: np.ndarray, qs) -> list[float]:
    """Percentiles ``qs`` (0-100) of ``values`` (any shape) under ``weights`` (broadcastable)."""
    v = values.ravel()
    w = np.broadcast_to(weights, values.shape).ravel()
    order = np.argsort(v, kind="stable")
    v, c = v[order], np.cumsum(w[order], dtype=np.float64)
    return [float(v[min(int(np.searchsorted(c, q / 100.0 * c[-1])), v.size - 1)]) for q in qs]


def exposure_of(pano: np.ndarray) -> float:
    """The exposure rule of the module docstring for a ``(H, W, 3)`` linear panorama (a multiplier)."""
    h = pano.shape[0]
    elevation = 90.0 - (np.arange(h) + 0.5) * 180.0 / h  # row centres, degrees
    lo, hi = PANORAMA_EXPOSURE_BAND_DEG
    band = (elevation >= lo) & (elevation <= hi)
    if not band.any():
        band[:] = True
    lum = pano[band] @ LUMA
    weight = np.cos(np.radians(elevation[band]))[:, None]
    median, high = _weighted_percentiles(lum, weight, (50.0, PANORAMA_HIGHLIGHT_PERCENTILE))
    tiny = 1e-12
    exposure = min(PANORAMA_TARGET_MEDIAN / max(median, tiny), PANORAMA_HIGHLIGHT_LEVEL / max(high, tiny))
    return float(min(max(exposure, PANORAMA_EXPOSURE_RANGE[0]), PANORAMA_EXPOSURE_RANGE[1]))


@lru_cache(maxsize=16)
def _cached_exposure(path: str) -> float:
    return exposure_of(_read_panorama(path))


def highlight_shoulder(rgb: np.ndarray, knee: float = PANORAMA_SHOULDER_KNEE) -> np.ndarray:
    """Map exposed linear radiance ``(..., 3)`` (>= 0, any size) into [0, 1), hue-preserving.

    Module docstring: on each pixel's largest channel ``m``, identity up to
    ``knee``, then ``knee + (1 - knee) t / (1 + t)`` with ``t = (m - knee) /
    (1 - knee)``; all channels scaled by ``m' / m``.  Returns float32, same shape.
    """
    rgb = np.maximum(np.asarray(rgb, dtype=np.float32), 0.0)
    m = rgb.max(axis=-1, keepdims=True)
    t = np.maximum(m - knee, 0.0) / np.float32(1.0 - knee)
    compressed = knee + (1.0 - knee) * t / (1.0 + t)
    scale = np.where(m > knee, compressed / np.maximum(m, np.float32(1e-30)), np.float32(1.0))
    return (rgb * scale).astype(np.float32, copy=False)


#: How dataset.json names the panorama folder of the bpy wheel (reopened from this installation).
BUNDLED_NAME = "bpy:datafiles/studiolights/world"

#: Keys of the panorama specs of generators before the pinhole projection (raw crops).
_LEGACY_KEYS = ("crop", "flip", "fov_deg", "target_median")


def _numbers(spec: Mapping[str, Any], key: str, n: int | None = None, default=None):
    value = spec.get(key, default)
    try:
        out = [float(t) for t in value] if n is not None else float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{key!r} must be {'a list of %d numbers' % n if n else 'a number'}, got {value!r}") from None
    if n is not None and len(out) != n:
        raise ValueError(f"{key!r} must be a list of {n} numbers, got {value!r}")
    if not all(math.isfinite(t) for t in (out if n is not None else [out])):
        raise ValueError(f"{key!r} must be finite, got {value!r}")
    return out


class BundledPanoramas(BackgroundSource):
    """Pinhole views of the CC0 HDR panoramas shipped with ``bpy``.

    ``city, courtyard, forest, interior, night, studio, sunrise, sunset``
    (Poly Haven, 1024x512 equirectangular, linear float).  A background is
    the panorama as the render camera sees it (:mod:`.projection`): random
    yaw (uniform over 360 degrees), pitch in
    :data:`~.base.PANORAMA_PITCH_RANGE_DEG` (-10..15), roll in
    :data:`~.base.PANORAMA_ROLL_RANGE_DEG` (-5..5), the camera's intrinsics;
    no flip or crop (the panorama also lights the object, which a mirrored
    or cropped panorama could not do consistently).  Exposure and highlight
    shoulder: module docstring.

    Specs: ``{"kind": "panoramas", "path", "yaw_deg", "pitch_deg",
    "roll_deg", "exposure", "camera"}``: angles in degrees
    (:func:`.projection.camera_to_panorama`), ``exposure`` the linear
    multiplier of the panorama's radiance (also the world strength to light
    with; present whenever the file is readable), ``camera`` ``[fx, fy, cx,
    cy]`` in output pixels (present when :meth:`choose` is given intrinsics
    or the output size, and then used verbatim by :meth:`load`, so load the
    spec at that size; without it :meth:`load` uses the default camera,
    :data:`~.base.PANORAMA_DEFAULT_FOV_DEG` horizontally, for its size).
    Specs of older generators (raw crops: ``crop``, ``flip``, ``fov_deg``)
    are refused with a message saying so.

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
        """The source as recorded in dataset.json; the bundled folder is named by package
        (``bpy:studiolights/world``), not by this machine's path, so the record is portable."""
        try:
            bundled = self.root.resolve() == find_bundled_panorama_dir().resolve()
        except BackgroundError:
            bundled = False
        root = BUNDLED_NAME if bundled else str(self.root)
        return {"kind": self.kind, "root": root, "n_images": len(self.files), "names": list(self.files)}

    def _path(self, spec: Mapping[str, Any]) -> Path:
        path = _safe_relpath(spec, self.root)
        if not path.is_file():
            raise BackgroundError(f"HDR panorama {path} does not exist")
        return path

    def exposure(self, name: str) -> float:
        """The exposure (linear multiplier) of panorama ``name`` (cached per file)."""
        return _cached_exposure(str(self._path({"path": name})))

    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None,
               intrinsics: Any = None) -> dict:
        idx = int(rng.integers(len(self.files)))
        yaw = float(rng.uniform(0.0, 360.0))
        pitch = float(rng.uniform(*PANORAMA_PITCH_RANGE_DEG))
        roll = float(rng.uniform(*PANORAMA_ROLL_RANGE_DEG))
        spec: dict = {"kind": self.kind, "path": self.files[idx], "yaw_deg": yaw, "pitch_deg": pitch,
                      "roll_deg": roll}
        try:
            spec["exposure"] = self.exposure(self.files[idx])
        except BackgroundError:
            pass  # load() will report it
        if intrinsics is not None:
            spec["camera"] = [float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy)]
        elif width is not None and height is not None:
            spec["camera"] = list(default_camera(*_check_size(width, height), PANORAMA_DEFAULT_FOV_DEG))
        return spec

    @staticmethod
    def camera_to_panorama(spec: Mapping[str, Any]) -> np.ndarray:
        """``(3, 3)`` float64 rotation from OpenCV camera directions to the panorama's
        frame for ``spec`` (:func:`.projection.camera_to_panorama` of its angles)."""
        try:
            angles = [_numbers(spec, k, default=0.0) for k in ("yaw_deg", "pitch_deg", "roll_deg")]
        except ValueError as exc:
            raise BackgroundError(f"bad panorama background spec: {exc}") from None
        return camera_to_panorama(*angles)

    def environment(self, spec: Mapping[str, Any], world_to_camera) -> dict:
        """The job's ``environment`` that lights the object with this view's panorama.

        ``world_to_camera``: the view's OpenCV world-to-camera transform,
        ``(4, 4)`` or its ``(3, 3)`` rotation.  Returns ``{"path": absolute
        EXR path, "rotation": camera_to_panorama @ R_world_to_camera (3x3
        list: panorama direction of a world direction), "strength":
        exposure}``, so the world seen behind the object is the background.
        """
        _check_kind(spec, self.kind)
        path = self._path(spec)
        rotation = self.camera_to_panorama(spec) @ np.asarray(world_to_camera, dtype=np.float64)[:3, :3]
        strength = float(spec["exposure"]) if spec.get("exposure") is not None else _cached_exposure(str(path))
        return {"path": str(path), "rotation": rotation.tolist(), "strength": strength}

    def _resolved(self, spec: Mapping[str, Any], width: int, height: int):
        """What :meth:`load` projects for ``spec``, every check done: ``(pano, (fx, fy, cx, cy),
        R, exposure)``."""
        _check_kind(spec, self.kind)
        width, height = _check_size(width, height)
        path = self._path(spec)
        legacy = [k for k in _LEGACY_KEYS if k in spec]
        if legacy and "camera" not in spec:
            raise BackgroundError(
                f"background spec for HDR panorama {path} has {legacy}: it was recorded by an older generator "
                "(raw crops of the panorama), which this version cannot reproduce; regenerate the dataset"
            )
        pano = _read_panorama(str(path))
        try:
            R = self.camera_to_panorama(spec)
            if spec.get("camera") is not None:
                fx, fy, cx, cy = _numbers(spec, "camera", 4)
            else:
                fx, fy, cx, cy = default_camera(width, height, PANORAMA_DEFAULT_FOV_DEG)
            if not (fx > 0 and fy > 0):
                raise ValueError(f"camera focal lengths must be positive, got {spec.get('camera')!r}")
            exposure = _numbers(spec, "exposure") if spec.get("exposure") is not None else _cached_exposure(str(path))
            if not exposure > 0:
                raise ValueError(f"exposure must be positive, got {exposure!r}")
        except (ValueError, BackgroundError) as exc:
            raise BackgroundError(f"bad background spec for HDR panorama {path}: {exc}") from None
        return pano, (fx, fy, cx, cy), R, exposure

    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """Project, expose and shoulder a panorama.

        Returns ``(height, width, 3)`` float32 linear RGB in [0, 1).
        """
        pano, camera, R, exposure = self._resolved(spec, width, height)
        out = project_panorama(pano, *camera, int(width), int(height), R)
        out *= np.float32(exposure)
        return np.ascontiguousarray(np.clip(highlight_shoulder(out), 0.0, 1.0), dtype=np.float32)

    def load_at(self, spec: Mapping[str, Any], width: int, height: int, rows, cols) -> np.ndarray:
        """``load(spec, width, height)[rows, cols]``, bit for bit, computed for those pixels only.

        ``rows``, ``cols``: same-length integer arrays. Returns ``(n, 3)`` float32.
        """
        pano, camera, R, exposure = self._resolved(spec, width, height)
        rows, cols = np.asarray(rows).ravel(), np.asarray(cols).ravel()
        out = project_pixels(pano, *camera, cols.astype(np.float32), rows.astype(np.float32), R)
        out *= np.float32(exposure)
        return np.clip(highlight_shoulder(out), 0.0, 1.0).astype(np.float32, copy=False)

    def deferred(self, spec: Mapping[str, Any], width: int, height: int) -> "DeferredBackground":
        """The background of ``spec``, checked now and projected when the composite asks for
        its uncovered pixels (:class:`~.base.DeferredBackground`)."""
        self._resolved(spec, width, height)
        return DeferredBackground(width, height, lambda rows, cols: self.load_at(spec, width, height, rows, cols))
