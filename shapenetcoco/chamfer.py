"""The paper's Chamfer distance between point sets, and point sets from NOCS maps.

``d(S1, S2) = mean_{x in S1} min_{y in S2} |x - y|^2 + mean_{y in S2} min_{x in S1} |x - y|^2``
(squared Euclidean distances; the paper reports it x100). The original
evaluation pruned each cloud to at most 8000 random points and used the union
of both layers over the views (``points_from``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import contract


class PointsError(ValueError):
    """A path that holds no usable point set."""


def chamfer(a: np.ndarray, b: np.ndarray, workers: int = -1) -> float:
    """2-way Chamfer distance of (n, 3) and (m, 3) point sets, with KD-trees."""
    a, b = _check(a), _check(b)
    da, _ = cKDTree(b).query(a, k=1, workers=workers)
    db, _ = cKDTree(a).query(b, k=1, workers=workers)
    return float(np.mean(da ** 2) + np.mean(db ** 2))


def chamfer_dense(a: np.ndarray, b: np.ndarray, chunk: int = 256) -> float:
    """The same by dense numpy distances in chunks (the reference for tests and benchmarks)."""
    a, b = _check(a), _check(b)

    def one_way(p, q):
        q2 = np.einsum("ij,ij->i", q, q)
        best = np.empty(len(p))
        for s in range(0, len(p), chunk):
            block = p[s:s + chunk]
            d = np.einsum("ij,ij->i", block, block)[:, None] - 2.0 * block @ q.T + q2[None, :]
            best[s:s + chunk] = np.maximum(d.min(axis=1), 0.0)
        return best.mean()

    return float(one_way(a, b) + one_way(b, a))


def prune(points: np.ndarray, max_points: int | None, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` rows chosen at random without replacement (seeded)."""
    if max_points is None or len(points) <= max_points:
        return points
    index = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    return points[np.sort(index)]


def _check(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise PointsError(f"expected a non-empty (n, 3) point set, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise PointsError("point set holds NaN or infinite values")
    return p


def view_points(layers_exr: Path) -> np.ndarray:
    """(n, 3) NOCS points of both layers of one view's Layers.exr (masked pixels)."""
    from .io.exr import read_channels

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
            raise PointsError(f"{path} holds no frame_*_Layers.exr (not an instance folder)")
        return np.concatenate([view_points(v) for v in views])
    if not path.is_file():
        raise PointsError(f"{path} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            return _check(np.load(path))
        if suffix == ".ply":
            import trimesh

            return _check(np.asarray(trimesh.load(str(path), process=False).vertices))
        if suffix == ".exr":
            return _check(view_points(path))
        if suffix == ".png":
            return _check(png_points(path))
    except PointsError:
        raise
    except Exception as exc:
        raise PointsError(f"cannot read points from {path}: {type(exc).__name__}: {exc}") from exc
    raise PointsError(f"{path}: expected .ply, .npy, a Layers.exr / NOXRayTL PNG, or an instance folder")
