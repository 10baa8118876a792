"""Turn a worker's raw renders into the per-view files of the data contract.

Inputs per view (``raw_dir``): ``rgb_<4-digit view>.exr`` (premultiplied linear RGBA) and
``peel_<4-digit view>.exr`` (AOVs, see ``blender_scripts/worker.py``). Outputs (README
"Data format"): Color_00/Color_01/NOXRayTL_00/NOXRayTL_01 PNGs, Layers.exr and
CameraPose.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from . import cameras
from .io import exr
from .sources.backgrounds import linear_to_srgb

WHITE = 255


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


def stack(channels: dict, name: str) -> np.ndarray:
    return np.stack([channels[f"{name}.{c}"] for c in "RGB"], axis=-1)


def read_view(raw_dir: Path, index: int, layers: int) -> dict:
    """Raw maps of one view: (H, W) / (H, W, 3) float32 arrays and the (H, W) int32 hit count."""
    peel = exr.read_channels(raw_dir / f"peel_{index:04d}.exr")
    rgb = exr.read_channels(raw_dir / f"rgb_{index:04d}.exr")
    needed = ["hits.X", "depth_0.X", "depth_last.X"] + [f"{n}.{c}" for n in ("nocs_0", "nocs_last", "albedo_last")
                                                        for c in "RGB"]
    missing = [c for c in needed if c not in peel] + [c for c in "RGBA" if c not in rgb]
    if missing:
        raise exr.ExrError(f"raw render of view {index} is incomplete (missing {', '.join(missing)}): "
                           "truncated file, full disk?")
    hits = np.rint(peel["hits.X"]).astype(np.int32)
    mask = hits >= 1
    maps = {
        "hits": hits,
        "mask": mask,
        "nocs_00": np.where(mask[..., None], stack(peel, "nocs_0"), 0.0).astype(np.float32),
        "depth_00": np.where(mask, peel["depth_0.X"], 0.0).astype(np.float32),
        "nocs_01": np.where(mask[..., None], stack(peel, "nocs_last"), 0.0).astype(np.float32),
        "depth_01": np.where(mask, peel["depth_last.X"], 0.0).astype(np.float32),
        "peel_01": np.where(mask[..., None], stack(peel, "albedo_last"), 0.0).astype(np.float32),
        "rgb": np.stack([rgb[c] for c in "RGB"], axis=-1),
        "alpha": rgb["A"],
    }
    for k in range(layers):
        maps[f"nocs_k{k}"] = np.where((hits > k)[..., None], stack(peel, f"nocs_{k}"), 0.0).astype(np.float32)
        maps[f"depth_k{k}"] = np.where(hits > k, peel[f"depth_{k}.X"], 0.0).astype(np.float32)
    return maps


def composite(rgb: np.ndarray, alpha: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of premultiplied linear ``rgb`` over a linear background (white if None)."""
    bg = np.ones_like(rgb) if background is None else background.astype(np.float32)
    linear = rgb + bg * (1.0 - np.clip(alpha, 0.0, 1.0))[..., None]
    return to_uint8(linear_to_srgb(np.clip(linear, 0.0, 1.0)))


def camera_pose(view: dict, width: int, height: int, nocs: dict, meta: dict) -> dict:
    """CameraPose.json: the original "position"/"rotation" keys plus the full camera."""
    w2c = np.asarray(view["world_to_camera"], dtype=np.float64)
    pose = cameras.to_unity(w2c)
    pose.update({
        "K": view["K"], "width": width, "height": height,
        "world_to_camera": w2c.tolist(),
        "camera_to_world": cameras.invert_rigid(w2c).tolist(),
        "convention": "OpenCV camera (x right, y down, z forward); world = model file frame; "
                      "position/rotation: Unity frames, see README",
        "nocs": {"centre": nocs["centre"], "diagonal": nocs["diagonal"]},
    })
    pose.update(meta)  # sampled angles and distance, background spec and any skipped photos
    return pose


def save_png(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path, format="PNG", compress_level=4)


def write_view(raw_dir: Path, out_dir: Path, job: dict, view: dict, meta: dict,
               background: np.ndarray | None, half: bool = False, all_layers: bool = False) -> list[Path]:
    """Write the six files of one view into ``out_dir``; returns their paths."""
    index = view["index"]
    layers = int(job["render"]["layers"])
    width, height = job["render"]["width"], job["render"]["height"]
    maps = read_view(raw_dir, index, layers)
    mask = maps["mask"]
    if not mask.any():
        raise EmptyView(f"view {index}: the object is not in the image (empty mask); check the camera "
                        "distance and intrinsics, or the mesh's scale")
    stem = out_dir / f"frame_{index:08d}_"
    paths = [Path(f"{stem}{name}") for name in
             ("Color_00.png", "Color_01.png", "NOXRayTL_00.png", "NOXRayTL_01.png", "Layers.exr",
              "CameraPose.json")]
    save_png(paths[0], composite(maps["rgb"], maps["alpha"], background))
    peel = to_uint8(linear_to_srgb(np.clip(maps["peel_01"], 0.0, 1.0)))
    peel[~mask] = WHITE
    save_png(paths[1], peel)
    save_png(paths[2], nocs_png(maps["nocs_00"], mask))
    save_png(paths[3], nocs_png(maps["nocs_01"], mask))
    channels = {"hits.Y": maps["hits"].astype(np.float32),
                "mask_00.Y": mask.astype(np.float32), "mask_01.Y": mask.astype(np.float32),
                "depth_00.Z": maps["depth_00"], "depth_01.Z": maps["depth_01"]}
    for c, name in enumerate("RGB"):
        channels[f"nocs_00.{name}"] = maps["nocs_00"][..., c]
        channels[f"nocs_01.{name}"] = maps["nocs_01"][..., c]
        channels[f"peel_01.{name}"] = maps["peel_01"][..., c]
    if all_layers:
        for k in range(layers):
            channels[f"depth_k{k}.Z"] = maps[f"depth_k{k}"]
            for c, name in enumerate("RGB"):
                channels[f"nocs_k{k}.{name}"] = maps[f"nocs_k{k}"][..., c]
    exr.write_channels(paths[4], channels, half=half)
    pose = camera_pose(view, width, height, job["nocs"], meta)
    paths[5].write_text(json.dumps(pose, indent=1, sort_keys=True))
    return paths
