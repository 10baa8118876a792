"""Turn a worker's raw renders into the per-view files of the data contract.

Inputs per view (``raw_dir``): ``rgb_<4-digit view>.exr`` (premultiplied linear RGBA) and
``peel_<4-digit view>.exr`` (AOVs, see ``blender_scripts/worker.py``), each of the object's
box alone where a box file lies beside it (:func:`read_raw`). Outputs: the
``contract.VIEW_FILES`` of the view.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from ..dataset import contract, exr
from ..geometry import cameras
from ..geometry.colour import linear_to_srgb8
from .job import (PASS_ALBEDO_LAST, PASS_DEPTH_LAST, PASS_HITS, PASS_NOCS_LAST, RAW_BOX_SUFFIX, RAW_PEEL, RAW_RGB,
                  layer_pass, raw_name)

WHITE = contract.WHITE


class EmptyView(ValueError):
    """A view in which no pixel sees the object."""


def to_uint8(x: np.ndarray) -> np.ndarray:
    """Floats in [0, 1] -> uint8 by rounding (values outside are clipped)."""
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def nocs_png(nocs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 NOCS map, pure white where ``mask`` is False (the original convention)."""
    out = to_uint8(nocs)
    out[~mask] = WHITE
    return out


def read_raw(path: Path) -> dict[str, np.ndarray]:
    """The channels of a raw render, each ``(H, W)`` float32 for the whole image. The worker
    writes the object's box alone where it can, with a box file beside it (``<raw>.box``:
    ``{"box": [x0, y0, x1, y1], "size": [W, H]}``, pixels); the image is zero outside the box.
    A raw render without a box file is the whole image."""
    channels = exr.read_channels(path)
    box_path = path.with_name(path.name + RAW_BOX_SUFFIX)
    if not box_path.exists():
        return channels
    try:
        placed = json.loads(box_path.read_text())
        x0, y0, x1, y1 = (int(v) for v in placed["box"])
        width, height = (int(v) for v in placed["size"])
    except (ValueError, KeyError, TypeError) as exc:
        raise exr.ExrError(f"box file {box_path} is unreadable ({exc}): truncated file, full disk?") from None
    full = {}
    for name, array in channels.items():
        if array.shape != (y1 - y0, x1 - x0) or not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise exr.ExrError(f"raw render {path} is {array.shape[1]}x{array.shape[0]} pixels, not its box "
                               f"{[x0, y0, x1, y1]} in {width}x{height}: truncated file, full disk?")
        full[name] = np.zeros((height, width), np.float32)
        full[name][y0:y1, x0:x1] = array
    return full


def read_raw_rgb(raw_dir: Path, index: int) -> dict[str, np.ndarray]:
    """The R, G, B, A channels of view ``index``'s raw RGB render, whole (:func:`read_raw`)."""
    return read_raw(raw_dir / raw_name(RAW_RGB, index))


def read_view(raw_dir: Path, index: int, layers: int, *, all_layers: bool = True) -> dict:
    """Raw maps of one view: (H, W) / (H, W, 3) float32 arrays and the (H, W) int32 hit count;
    with ``all_layers`` also ``nocs_k<k>``/``depth_k<k>`` of each of the ``layers`` peel layers."""
    peel = read_raw(raw_dir / raw_name(RAW_PEEL, index))
    rgb = read_raw_rgb(raw_dir, index)
    first_nocs, first_depth = layer_pass("nocs", 0), layer_pass("depth", 0)
    needed = [f"{PASS_HITS}.X", f"{first_depth}.X", f"{PASS_DEPTH_LAST}.X"] + [
        f"{n}.{c}" for n in (first_nocs, PASS_NOCS_LAST, PASS_ALBEDO_LAST) for c in "RGB"]
    missing = [c for c in needed if c not in peel] + [c for c in "RGBA" if c not in rgb]
    if missing:
        raise exr.ExrError(f"raw render of view {index} is incomplete (missing {', '.join(missing)}): "
                           "truncated file, full disk?")
    hits = np.rint(peel[f"{PASS_HITS}.X"]).astype(np.int32)
    mask = hits >= 1

    def gated(name: str, keep: np.ndarray) -> np.ndarray:
        """A raw channel, zero where ``keep`` is False: ``np.where(keep, channel, 0.0)``, done in
        place (the arrays read here are this function's own)."""
        a = peel[name]
        if not a.flags.writeable:
            a = a.copy()
        a[~keep] = 0.0
        return a

    def gated3(layer: str, keep: np.ndarray) -> np.ndarray:
        return np.stack([gated(f"{layer}.{c}", keep) for c in "RGB"], axis=-1)

    maps = {
        "hits": hits,
        "mask": mask,
        "nocs_00": gated3(first_nocs, mask),
        "depth_00": gated(f"{first_depth}.X", mask),
        "nocs_01": gated3(PASS_NOCS_LAST, mask),
        "depth_01": gated(f"{PASS_DEPTH_LAST}.X", mask),
        "peel_01": gated3(PASS_ALBEDO_LAST, mask),
        "rgb": np.stack([rgb[c] for c in "RGB"], axis=-1),
        "alpha": rgb["A"],
    }
    for k in range(layers if all_layers else 0):
        if k == 0:  # the first layer is the first hit: gated on hits > 0, the mask, as above
            maps["nocs_k0"], maps["depth_k0"] = maps["nocs_00"], maps["depth_00"]
            continue
        maps[f"nocs_k{k}"] = gated3(layer_pass("nocs", k), hits > k)
        maps[f"depth_k{k}"] = gated(f"{layer_pass('depth', k)}.X", hits > k)
    return maps


def composite(rgb: np.ndarray, alpha: np.ndarray, background) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of premultiplied linear ``rgb`` over a linear background: an
    (H, W, 3) array, a ``DeferredBackground`` (made only where ``alpha < 1``: where the object
    covers a pixel the background adds ``bg * 0``, so the result is the same bit for bit) or
    None (white)."""
    a = np.clip(alpha, 0.0, 1.0)
    if background is None or isinstance(background, np.ndarray):
        bg = np.ones_like(rgb) if background is None else background.astype(np.float32)
        linear = rgb + bg * (1.0 - a)[..., None]
    else:
        h, w = a.shape
        flat = np.flatnonzero(a < 1.0)
        linear = rgb.reshape(h * w, -1).copy()
        linear[flat] += background.at(flat // w, flat % w) * (1.0 - a.reshape(-1)[flat])[:, None]
        linear = linear.reshape(rgb.shape)
    return linear_to_srgb8(linear)


def camera_pose(view: dict, nocs: dict) -> dict:
    """CameraPose.json: exactly "position" and "rotation", the authors' convention."""
    return cameras.to_unity(np.asarray(view["world_to_camera"], dtype=np.float64), nocs["centre"],
                            nocs["diagonal"])


def camera_record(view: dict, width: int, height: int, nocs: dict, meta: dict) -> dict:
    """Camera.json: ``contract.CAMERA_KEYS``, the same in every view (``meta``: the sampled
    angles and distance, the background spec and the view's warnings, from ``plan``)."""
    w2c = np.asarray(view["world_to_camera"], dtype=np.float64)
    record = {
        "K": view["K"], "width": width, "height": height,
        "world_to_camera": w2c.tolist(),
        "camera_to_world": cameras.invert_rigid(w2c).tolist(),
        "nocs": {"centre": nocs["centre"], "diagonal": nocs["diagonal"]},
        "convention": contract.CAMERA_CONVENTION,
        **meta,
    }
    if sorted(record) != sorted(contract.CAMERA_KEYS):
        raise ValueError(f"Camera.json keys {sorted(record)} differ from the contract's {sorted(contract.CAMERA_KEYS)}")
    return record


def save_png(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path, format="PNG", compress_level=4)


def write_view(raw_dir: Path, out_dir: Path, job: dict, view: dict, meta: dict,
               background, *, half: bool = False, all_layers: bool = False) -> list[Path]:
    """Write the ``contract.VIEW_FILES`` of one view into ``out_dir``; returns their paths."""
    index = view["index"]
    layers = int(job["render"]["layers"])
    width, height = job["render"]["width"], job["render"]["height"]
    maps = read_view(raw_dir, index, layers, all_layers=all_layers)
    mask = maps["mask"]
    if not mask.any():
        raise EmptyView(f"view {index}: the object is not in the image (empty mask); check the camera "
                        "distance and intrinsics, or the mesh's scale")
    paths = {f: contract.frame_path(out_dir, index, f) for f in contract.VIEW_FILES}
    save_png(paths[contract.COLOR_00], composite(maps["rgb"], maps["alpha"], background))
    peel = linear_to_srgb8(maps["peel_01"])
    peel[~mask] = WHITE
    save_png(paths[contract.COLOR_01], peel)
    save_png(paths[contract.NOCS_00], nocs_png(maps["nocs_00"], mask))
    save_png(paths[contract.NOCS_01], nocs_png(maps["nocs_01"], mask))
    layers_maps = {contract.EXR_HITS: maps["hits"].astype(np.float32),
                   contract.EXR_MASK_00: mask.astype(np.float32), contract.EXR_MASK_01: mask.astype(np.float32),
                   contract.EXR_DEPTH_00: maps["depth_00"], contract.EXR_DEPTH_01: maps["depth_01"],
                   contract.EXR_NOCS_00: maps["nocs_00"], contract.EXR_NOCS_01: maps["nocs_01"], contract.EXR_PEEL_01: maps["peel_01"]}
    if all_layers:
        for k in range(layers):
            nocs_k, depth_k = contract.peel_layers(k)
            layers_maps[depth_k] = maps[f"depth_k{k}"]
            layers_maps[nocs_k] = maps[f"nocs_k{k}"]
    channels = {}
    for layer, array in layers_maps.items():
        channels.update(contract.unstack(layer, array))
    exr.write_channels(paths[contract.LAYERS], channels, half=half)
    paths[contract.POSE].write_text(json.dumps(camera_pose(view, job["nocs"]), indent=1, sort_keys=True))
    record = camera_record(view, width, height, job["nocs"], meta)
    paths[contract.CAMERA].write_text(json.dumps(record, indent=1, sort_keys=True))
    paths = list(paths.values())
    return paths
