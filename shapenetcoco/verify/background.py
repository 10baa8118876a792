"""Color_00 against the recorded background, wherever no geometry reaches (:func:`check_color`).

A white background is compared at every pixel (a comparison with a constant). A photo or
panorama background is made again from its recorded spec; re-projecting the whole HDR panorama
behind every view cost as much as the rest of verify together, so by default a panorama is
projected at ``pixels`` seeded pixels of those the check judges (:func:`panorama_at`: the
generator's own projection functions, :mod:`shapenetcoco.sources.backgrounds.projection`,
called on those pixels only; they equal :meth:`BundledPanoramas.load` there). Clean data
differs from its background on none of them; where any sampled pixel differs, the whole
background is made with :meth:`~BundledPanoramas.load` and the view is judged exactly as a
check of every pixel judges it. So sampling never fails a view that the full check passes,
and it passes one that the full check fails only when none of the sampled pixels lands on a
differing one: with ``n`` pixels sampled and a fraction ``f`` of the judged pixels differing,
with probability ``(1 - f) ** n`` (``f`` = 0.1 %, the smallest that fails, and ``n`` = 4096:
1.7 %; ``f`` = 0.5 %: 1e-9). docs/accuracy.md, "Sampled checks", has the cases. Photo folders'
backgrounds are loaded and compared whole (their cost is the photo's decoding).
"""

from __future__ import annotations

import zlib

import numpy as np

from ..dataset import contract
from ..geometry.colour import linear_to_srgb
from .mesh import InstanceMesh, edge_footprint
from .report import Tolerances

PHOTO = "Color_00 against the background photo"  # skip names in the summary line
THIN = "Color_00 next to geometry thinner than a pixel"
BACKGROUND_PIXELS = 4096  # default pixels sampled per view of a photo or panorama background

_SOURCES: dict = {}  # the background sources opened in this process, by their recorded description


def dilate(mask: np.ndarray, iterations: int = 1, structure=None) -> np.ndarray:
    """``scipy.ndimage.binary_dilation(mask, structure, iterations)``, computed on the mask's
    bounding box grown by the dilation's reach (the same result: nothing outside it can be
    reached), which is a small part of the image for most objects."""
    from scipy import ndimage

    reach = iterations * (1 if structure is None else max(np.asarray(structure).shape) // 2)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    out = np.zeros_like(mask, dtype=bool)
    if not rows.size:
        return out
    r0, r1 = max(rows[0] - reach, 0), min(rows[-1] + reach + 1, mask.shape[0])
    c0, c1 = max(cols[0] - reach, 0), min(cols[-1] + reach + 1, mask.shape[1])
    out[r0:r1, c0:c1] = ndimage.binary_dilation(mask[r0:r1, c0:c1], structure=structure, iterations=iterations)
    return out


def open_background(meta: dict, record: dict):
    """The background source of ``record``'s category as dataset.json records it (opened once
    per process)."""
    import json

    from ..sources.backgrounds import open_source

    desc = meta["config"]["background"]
    desc = desc.get("per_category", {}).get(record["category"], desc) if "per_category" in desc else desc
    key = json.dumps(desc, sort_keys=True, default=str)
    if key not in _SOURCES:
        _SOURCES[key] = open_source(desc)
    return _SOURCES[key]


def panorama_at(source, spec, width: int, height: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
    """``(n, 3)`` float32: :meth:`BundledPanoramas.load(spec, width, height)
    <shapenetcoco.sources.backgrounds.BundledPanoramas.load>` at pixels ``(rows, cols)`` only
    (:meth:`~shapenetcoco.sources.backgrounds.BundledPanoramas.load_at`), or None where
    ``source`` is not a panorama source or the spec has no camera (its backgrounds are loaded
    whole)."""
    from ..sources.backgrounds import panoramas

    if not isinstance(source, panoramas.BundledPanoramas) or spec.get("camera") is None:
        return None
    return source.load_at(spec, width, height, rows, cols)


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """The 8-bit sRGB code of linear values, as the background check has always made it."""
    return np.round(linear_to_srgb(linear) * 255).astype(np.uint8)


def sample_rng(seed: int, key: str, index: int) -> np.random.Generator:
    """The seeded generator of one view's sampled pixels (``--seed``, the instance, the view)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(key.encode("utf-8", "replace")), int(index)])


def check_color(color, mask, camera, out, record, name, bad, skip=lambda check, reason: None,
                *, tol: Tolerances = Tolerances(), mesh: InstanceMesh | None = None, K=None, w2c=None,
                meta: dict | None = None, pixels: int | None = None, rng: np.random.Generator | None = None,
                coverage: dict | None = None) -> None:
    """Color_00 is the recorded background (white, or the photo) wherever no geometry reaches.

    The antialiased RGB sees any geometry within the pixel filter's reach of a pixel centre
    (Blackman-Harris, 1.5 px wide: ``verify/mesh.py``), and the denoiser carries some of it a
    pixel further; the mask samples each pixel centre only. So Color_00 may differ from the
    background near the mask, and also along geometry thinner than a pixel that no pixel
    centre hits (an edge-on wing, a thin chair leg at a small size). First the pixels more
    than ``tol.background_halo_px`` (filter footprint and denoiser) from the mask are
    judged; where more than ``tol.background_fraction`` of them differ by more than
    ``tol.background_levels``, the same is judged beyond ``tol.background_denoise_px``
    of every pixel whose footprint the mask or a projected mesh edge reaches
    (:func:`edge_footprint`). Without the mesh only gross differences (over
    ``tol.background_gross_fraction``) fail; smaller ones are named as not checked.
    docs/accuracy.md, "Verify tolerances", has the measurements.

    ``pixels``: a panorama background is projected at this many seeded pixels (``rng``) of
    the judged ones first, and whole only where one of them differs (module docstring);
    None: at every pixel. ``meta``: dataset.json (read from ``out`` when not given).
    ``coverage`` counts the views judged on sampled pixels (``"sampled"``) and at every
    pixel (``"every_pixel"``).
    """
    if color is None:
        return
    far = ~dilate(mask, tol.background_halo_px)
    if not far.any():
        return
    spec = camera.get("background")
    count = "every_pixel"
    if spec is None or (isinstance(spec, dict) and spec.get("kind") == "white"):
        low = color < contract.WHITE - tol.background_levels  # |color - white| > levels
        differs = low[..., 0] | low[..., 1] | low[..., 2]
    else:
        H, W = color.shape[:2]
        try:
            if meta is None:
                import json

                meta = json.loads((out / contract.DATASET_JSON).read_text())
            source = open_background(meta, record)
        except Exception:
            return skip(PHOTO, "photo source not at hand")
        judged = np.flatnonzero(far)
        if pixels is not None and judged.size > pixels:
            rng = rng if rng is not None else np.random.default_rng(0)
            pick = judged[rng.choice(judged.size, size=pixels, replace=False)]
            rows, cols = np.divmod(pick, W)
            try:
                values = panorama_at(source, spec, W, H, rows, cols)
            except Exception:  # a spec load refuses (it is refused below), or anything else: the whole image
                values = None
            if values is not None and not (np.abs(color[rows, cols].astype(np.int16) - to_srgb8(values))
                                           > tol.background_levels).any():
                if coverage is not None:
                    coverage["sampled"] = coverage.get("sampled", 0) + 1
                return
        try:
            expect = to_srgb8(source.load(spec, W, H))
        except Exception:
            return skip(PHOTO, "photo source not at hand")
        over = np.abs(color.astype(np.int16) - expect) > tol.background_levels
        differs = over[..., 0] | over[..., 1] | over[..., 2]
    if coverage is not None:
        coverage[count] = coverage.get(count, 0) + 1
    fraction = differs[far].mean()
    if fraction <= tol.background_fraction:
        return
    loaded = mesh.get() if mesh is not None and K is not None and w2c is not None else None
    if loaded is not None:
        # the footprint of every edge (the filter's reach included) and of the mask, plus the denoiser's
        reach = dilate(mask, 1, np.ones((3, 3), dtype=bool))
        reach |= edge_footprint(loaded.vertices, mesh.edges(), K, w2c, mask.shape)
        far = ~dilate(reach, tol.background_denoise_px)
        fraction = differs[far].mean() if far.any() else 0.0
        if fraction <= tol.background_fraction:
            return
    elif fraction <= tol.background_gross_fraction:
        return skip(THIN, mesh.reason if mesh is not None and mesh.reason else "mesh not at hand")
    where = "where no geometry of the mesh reaches" if loaded is not None else "away from the object"
    bad(f"differs from the recorded background {where} on {100 * fraction:.1f} % of those pixels "
        "(mask_00 disagrees with the object in Color_00, the image was altered, or the Camera.json with the "
        "background record belongs to another view)", name)
