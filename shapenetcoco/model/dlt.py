"""The camera from a NOCS map: normalised DLT (Hartley & Zisserman, alg. 7.1) and P = K[R|t].

A NOCS map is a set of 2D-3D correspondences: pixel (u, v) (OpenCV, pixel
centres at integers) <-> NOCS point X. The DLT gives the 3x4 projection P with
``[u, v, 1] ~ P [X, 1]`` in the canonical NOCS space (as the paper's appendix
does), decomposed by RQ into intrinsics K, rotation R and the centre C
(NOCS units, i.e. bounding-box diagonals). ``true_nocs_camera`` expresses the
recorded camera (``world_to_camera``, ``K`` and the instance's nocs transform,
``x_world = (X - 0.5) * diagonal + centre``) in the same space. numpy only.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import rq


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Similarity T (d+1 x d+1): centroid to 0, mean distance sqrt(d)."""
    d = points.shape[1]
    c = points.mean(axis=0)
    s = np.sqrt(d) / max(np.linalg.norm(points - c, axis=1).mean(), 1e-12)
    T = np.eye(d + 1)
    T[:d, :d] *= s
    T[:d, d] = -s * c
    return T


def dlt(x: np.ndarray, X: np.ndarray) -> np.ndarray:
    """P (3, 4) from (n, 2) pixels and (n, 3) points, n >= 6 (not all coplanar)."""
    x = np.asarray(x, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    if len(x) < 6 or len(x) != len(X):
        raise ValueError(f"DLT needs >= 6 correspondences, got {len(x)} pixels and {len(X)} points")
    T, U = _normaliser(x), _normaliser(X)
    xn = (np.c_[x, np.ones(len(x))] @ T.T)
    Xn = (np.c_[X, np.ones(len(X))] @ U.T)
    zero = np.zeros_like(Xn)
    A = np.empty((2 * len(x), 12))
    A[0::2] = np.hstack([zero, -xn[:, 2:3] * Xn, xn[:, 1:2] * Xn])
    A[1::2] = np.hstack([xn[:, 2:3] * Xn, zero, -xn[:, 0:1] * Xn])
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    Pn = vt[-1].reshape(3, 4)
    P = np.linalg.inv(T) @ Pn @ U
    return P / np.linalg.norm(P)


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """P = K [R | t] -> K (3, 3) with K[2, 2] = 1 and a positive diagonal, R (3, 3) a proper
    rotation, t (3,), camera centre C (3,) = -R^T t."""
    P = np.asarray(P, dtype=np.float64)
    M = P[:, :3]
    if np.linalg.det(M) < 0:        # the overall sign of P is free: choose det(KR) > 0
        P = -P
        M = -M
    K, R = rq(M)
    signs = np.sign(np.diag(K))
    S = np.diag(np.where(signs == 0, 1.0, signs))
    K, R = K @ S, S @ R             # S @ S = I
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]                 # P is homogeneous: t is unchanged
    if np.linalg.det(R) < 0:        # cannot happen with det(M) > 0 and diag(K) > 0
        R, t = -R, -t
    C = -R.T @ t
    return K, R, t, C


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    h = np.c_[X, np.ones(len(X))] @ P.T
    return h[:, :2] / h[:, 2:3]


def reprojection_rms(P: np.ndarray, x: np.ndarray, X: np.ndarray) -> float:
    """RMS pixel distance between x and P X."""
    return float(np.sqrt(np.mean(np.sum((project(P, X) - x) ** 2, axis=1))))


def ransac_dlt(x: np.ndarray, X: np.ndarray, threshold: float = 2.0, iterations: int = 200,
               seed: int = 0, sample: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """DLT robust to wrong correspondences (predicted maps): the most inliers (reprojection
    error < ``threshold`` px) over random ``sample``-point DLTs, refitted on them. Returns
    P and the inlier mask."""
    x = np.asarray(x, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    n = len(x)
    if n < sample:
        raise ValueError(f"DLT needs >= {sample} correspondences, got {n}")
    rng = np.random.default_rng(seed)
    best = np.ones(n, dtype=bool)
    best_count = -1
    for _ in range(iterations):
        idx = rng.choice(n, size=sample, replace=False)
        try:
            P = dlt(x[idx], X[idx])
            with np.errstate(all="ignore"):
                err = np.linalg.norm(project(P, X) - x, axis=1)
        except (np.linalg.LinAlgError, ValueError):
            continue
        inliers = np.nan_to_num(err, nan=np.inf) < threshold
        if inliers.sum() > best_count:
            best, best_count = inliers, int(inliers.sum())
    if best_count < 6:
        best = np.ones(n, dtype=bool)
    P = dlt(x[best], X[best])
    with np.errstate(all="ignore"):
        inliers = np.nan_to_num(np.linalg.norm(project(P, X) - x, axis=1), nan=np.inf) < threshold
    if inliers.sum() >= 6:
        P, best = dlt(x[inliers], X[inliers]), inliers
    return P, best


def true_nocs_camera(K: np.ndarray, world_to_camera: np.ndarray, centre, diagonal: float):
    """The recorded camera in NOCS space: P (3, 4), R (3, 3), centre C (3,) in NOCS units."""
    K = np.asarray(K, dtype=np.float64)
    E = np.asarray(world_to_camera, dtype=np.float64)
    R, t = E[:3, :3], E[:3, 3]
    centre = np.asarray(centre, dtype=np.float64)
    # x_cam = R ((X - 0.5) d + c) + t = d R X + R (c - 0.5 d) + t
    t_nocs = (R @ (centre - 0.5 * diagonal) + t) / diagonal
    P = K @ np.c_[R, t_nocs]
    C_world = -R.T @ t
    C = (C_world - centre) / diagonal + 0.5
    return P, R, C


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def camera_from_map(nocs: np.ndarray, mask: np.ndarray, robust: bool = True, threshold: float = 2.0,
                    seed: int = 0) -> dict | None:
    """Camera from a (3, H, W) NOCS map and a (H, W) bool mask; None with < 8 pixels.
    Returns P, K, R, t, C, the reprojection RMS (px, over the inliers) and the inlier count."""
    v, u = np.nonzero(mask)
    if len(u) < 8:
        return None
    x = np.stack([u, v], axis=1).astype(np.float64)
    X = nocs[:, v, u].T.astype(np.float64)
    if robust:
        P, inl = ransac_dlt(x, X, threshold=threshold, seed=seed)
    else:
        P, inl = dlt(x, X), np.ones(len(x), dtype=bool)
    K, R, t, C = decompose(P)
    return {"P": P, "K": K, "R": R, "t": t, "C": C, "rms_px": reprojection_rms(P, x[inl], X[inl]),
            "inliers": int(inl.sum()), "pixels": int(len(x))}
