"""The paper's Chamfer distance between point sets.

``d(S1, S2) = mean_{x in S1} min_{y in S2} |x - y|^2 + mean_{y in S2} min_{x in S1} |x - y|^2``
(squared Euclidean distances; the paper reports it x100). The original
evaluation pruned each cloud to at most 8000 random points and used the union
of both layers over the views (``dataset.points.points_from``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


class PointsError(ValueError):
    """An array that is not a non-empty, finite (n, 3) point set."""


def chamfer(a: np.ndarray, b: np.ndarray, workers: int = -1) -> float:
    """2-way Chamfer distance of (n, 3) and (m, 3) point sets, with KD-trees."""
    a, b = check_points(a), check_points(b)
    da, _ = cKDTree(b).query(a, k=1, workers=workers)
    db, _ = cKDTree(a).query(b, k=1, workers=workers)
    return float(np.mean(da ** 2) + np.mean(db ** 2))


def chamfer_dense(a: np.ndarray, b: np.ndarray, chunk: int = 256) -> float:
    """The same by dense numpy distances in chunks (the reference for tests and benchmarks)."""
    a, b = check_points(a), check_points(b)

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


def check_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise PointsError(f"expected a non-empty (n, 3) point set, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise PointsError("point set holds NaN or infinite values")
    return p
