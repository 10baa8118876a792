"""Point sets from a dataset's files: one view's NOCS maps, an instance folder, .ply or .npy.

The union of both layers over an instance's views is the point set the paper's Chamfer
evaluation used (``geometry.chamfer``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry.chamfer import PointsError, check_points
from . import contract


class PointSetError(UserError, PointsError):
    """A path that holds no usable point set (the message names it and why)."""


def view_points(layers_exr: Path) -> np.ndarray:
    """(n, 3) NOCS points of both layers of one view's Layers.exr (masked pixels)."""
    from .exr import read_channels

    ch = read_channels(layers_exr)
    out = []
    for nocs, mask in ((contract.EXR_NOCS_00, contract.EXR_MASK_00), (contract.EXR_NOCS_01, contract.EXR_MASK_01)):
        out.append(contract.stack(ch, nocs)[contract.channel(ch, mask) > 0.5])
    return np.concatenate(out).astype(np.float64)


def png_points(png: Path) -> np.ndarray:
    """(n, 3) NOCS points of an 8-bit NOXRayTL PNG (not-white pixels), in [0, 1]."""
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB"))
    mask = (img != contract.WHITE).any(axis=-1)
    return img[mask].astype(np.float64) / 255.0


def points_from(path: Path) -> np.ndarray:
    """A point set from a .ply, .npy, a view (Layers.exr or NOXRayTL PNG), or an instance
    folder (the union of both layers over all its views)."""
    path = Path(path)
    if path.is_dir():
        views = [contract.frame_path(path, i, contract.LAYERS)
                 for i in contract.view_indices(path, contract.LAYERS.suffix)]
        if not views:
            raise PointSetError(f"{path} holds no frame_*_Layers.exr (not an instance folder)")
        return np.concatenate([view_points(v) for v in views])
    if not path.is_file():
        raise PointSetError(f"{path} is not a regular file" if path.exists() else f"{path} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            return check_points(np.load(path))
        if suffix == ".ply":
            import trimesh

            return check_points(np.asarray(trimesh.load(str(path), process=False).vertices))
        if suffix == ".exr":
            return check_points(view_points(path))
        if suffix == ".png":
            return check_points(png_points(path))
    except PointsError as exc:
        raise PointSetError(f"{path}: {exc}") from None
    except Exception as exc:
        raise PointSetError(f"cannot read points from {path}: {type(exc).__name__}: {exc}") from exc
    raise PointSetError(f"{path}: expected .ply, .npy, a Layers.exr / NOXRayTL PNG, or an instance folder")
