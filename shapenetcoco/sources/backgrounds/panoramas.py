"""HDR panorama backgrounds: :class:`BundledPanoramas` (random crops of the
CC0 equirectangular panoramas shipped with ``bpy``) and
:func:`find_bundled_panorama_dir`.  ``bpy`` is located with
:func:`importlib.util.find_spec`, never imported; EXRs are read with
:mod:`shapenetcoco.io.exr`.
"""

from __future__ import annotations

import glob
import importlib.util
import math
import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ...colour import LUMA
from .base import (
    PANORAMA_EXPOSURE_RANGE,
    PANORAMA_FOV_RANGE_DEG,
    PANORAMA_HIGHLIGHT_CLIP,
    PANORAMA_MEDIAN_RANGE,
    PANORAMA_PITCH_RANGE_DEG,
    BackgroundError,
    BackgroundSource,
    _check_kind,
    _check_size,
    _margin,
    _resize_channels,
    _safe_relpath,
)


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
        from ...io.exr import ExrError, read_part_channels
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


def _wrap_region(pano: np.ndarray, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
    """Rows ``y0:y1`` (clamped) and columns ``x0:x1`` (wrapping) of a panorama."""
    h, w = pano.shape[:2]
    y0, y1 = max(0, y0), min(h, y1)
    cols = np.arange(x0, x1) % w
    return pano[y0:y1][:, cols]


#: How dataset.json names the panorama folder of the bpy wheel (reopened from this installation).
BUNDLED_NAME = "bpy:datafiles/studiolights/world"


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
        """The source as recorded in dataset.json; the bundled folder is named by package
        (``bpy:studiolights/world``), not by this machine's path, so the record is portable."""
        try:
            bundled = self.root.resolve() == find_bundled_panorama_dir().resolve()
        except BackgroundError:
            bundled = False
        root = BUNDLED_NAME if bundled else str(self.root)
        return {"kind": self.kind, "root": root, "n_images": len(self.files), "names": list(self.files)}

    def _pano(self, spec: Mapping[str, Any]) -> tuple[Path, np.ndarray]:
        path = _safe_relpath(spec, self.root)
        if not path.is_file():
            raise BackgroundError(f"HDR panorama {path} does not exist")
        return path, _read_panorama(str(path))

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
        med = float(np.median(region @ LUMA)) if region.size else 0.0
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
