"""Camera geometry on NOCS maps: back-projection, projection, DLT camera recovery.

All functions take OpenCV cameras (``K`` (3, 3), ``world_to_camera`` (4, 4);
pixel centres at integer coordinates) and work in the model file's frame.
"""

from __future__ import annotations

import numpy as np


def nocs_to_world(nocs: np.ndarray, centre, diagonal: float) -> np.ndarray:
    """(..., 3) NOCS -> model-file coordinates: ``(nocs - 0.5) * diagonal + centre``."""
    return (np.asarray(nocs, dtype=np.float64) - 0.5) * float(diagonal) + np.asarray(centre, dtype=np.float64)


def project(points: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) world points -> ((n, 2) pixel coordinates (u, v), (n,) depth z along the optical axis)."""
    w2c = np.asarray(world_to_camera, dtype=np.float64)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = (cam[:, :2] / z[:, None]) * [K[0][0], K[1][1]] + [K[0][2], K[1][2]]
    return uv, z


def pixel_grid(mask: np.ndarray) -> np.ndarray:
    """(n, 2) float (u, v) = (column, row) of the True pixels of an (H, W) mask, row-major."""
    rows, cols = np.nonzero(mask)
    return np.stack([cols, rows], axis=1).astype(np.float64)


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Similarity moving the centroid to 0 and the mean distance to sqrt(dim) (Hartley)."""
    dim = points.shape[1]
    centroid = points.mean(axis=0)
    scale = np.sqrt(dim) / max(np.linalg.norm(points - centroid, axis=1).mean(), 1e-12)
    T = np.eye(dim + 1)
    T[:dim, :dim] *= scale
    T[:dim, dim] = -scale * centroid
    return T


def dlt(pixels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(3, 4) projection matrix from n >= 6 correspondences (n, 2) pixels <-> (n, 3) points,
    by the normalised direct linear transform (Hartley & Zisserman, alg. 7.1)."""
    pixels = np.asarray(pixels, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if len(pixels) < 6:
        raise ValueError(f"DLT needs at least 6 correspondences, got {len(pixels)}")
    T2, T3 = _normaliser(pixels), _normaliser(points)
    x = pixels @ T2[:2, :2].T + T2[:2, 2]
    X = np.c_[points @ T3[:3, :3].T + T3[:3, 3], np.ones(len(points))]
    zeros = np.zeros_like(X)
    A = np.empty((2 * len(x), 12))
    A[0::2] = np.c_[X, zeros, -x[:, :1] * X]
    A[1::2] = np.c_[zeros, X, -x[:, 1:2] * X]
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    P = vt[-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ P @ T3
    return P / np.linalg.norm(P[2, :3])


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P = K [R | t] -> (K (3, 3) with positive diagonal, R (3, 3) rotation, camera centre (3,))."""
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    # RQ decomposition through QR of the flipped transpose
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    centre = -np.linalg.solve(M, P[:, 3])
    return K / K[2, 2], R, centre


def reprojection_rms(P: np.ndarray, pixels: np.ndarray, points: np.ndarray) -> float:
    """RMS pixel distance of P's projections of ``points`` from ``pixels``."""
    X = np.c_[points, np.ones(len(points))] @ P.T
    uv = X[:, :2] / X[:, 2:3]
    return float(np.sqrt(np.mean(np.sum((uv - pixels) ** 2, axis=1))))
