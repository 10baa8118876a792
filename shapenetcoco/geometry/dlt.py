"""The camera from a NOCS map: normalised DLT (Hartley & Zisserman, alg. 7.1) and P = K[R|t].

A NOCS map is a set of 2D-3D correspondences: pixel (u, v) (OpenCV, pixel
centres at integers) <-> NOCS point X. The DLT gives the 3x4 projection P with
``[u, v, 1] ~ P [X, 1]`` in the canonical NOCS space (as the paper's appendix
does), decomposed by RQ into intrinsics K, rotation R and the centre C
(NOCS units, i.e. bounding-box diagonals). ``true_nocs_camera`` expresses the
recorded camera (``world_to_camera``, ``K`` and the instance's nocs transform,
``x_world = (X - 0.5) * diagonal + centre``) in the same space.

Predicted maps are noisy and often nearly planar: the linear DLT then may pick
the camera's twin on the other side of the points (all of them behind it);
``camera_from_map`` takes the twin that has them in front. With the true K the
pose is also refined on the reprojection error from both twins (``refine``).
numpy + scipy: core geometry, used by ``verify`` and by the reference model (``model/``).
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
               *, seed: int = 0, sample: int = 8) -> tuple[np.ndarray, np.ndarray]:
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


def calibrated_dlt(x: np.ndarray, X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose with known intrinsics: DLT on K^-1-normalised pixels, M projected to the nearest
    scaled rotation (SVD). Returns R (3, 3) and t (3,)."""
    K = np.asarray(K, dtype=np.float64)
    xn = np.c_[x, np.ones(len(x))] @ np.linalg.inv(K).T
    P = dlt(xn[:, :2] / xn[:, 2:3], X)
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P = -P
        M = -M
    U, S, Vt = np.linalg.svd(M)
    R = U @ Vt
    t = P[:, 3] / S.mean()
    return R, t


def depths(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(n,) depth of each point along the optical axis (positive: in front of the camera)."""
    return (X @ R.T + t)[:, 2]


def mirror_pose(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose that sees a planar point set exactly as (R, t) does from the other side of
    its plane (the reflection H across the best-fit plane, and every camera coordinate
    negated): R' = -R H, a proper rotation. Near-planar noisy NOCS points leave the linear
    DLT free to pick this twin with all points behind the camera."""
    c = X.mean(axis=0)
    n = np.linalg.svd(X - c, full_matrices=False)[2][-1]
    H = np.eye(3) - 2.0 * np.outer(n, n)
    return -R @ H, R @ H @ c - R @ c - t


def _refine(x, X, K, R, t, free_K: bool, scale_px: float):
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    def unpack(p):
        Rp = Rotation.from_rotvec(p[:3]).as_matrix()
        Kp = K if not free_K else np.array([[p[6], p[7], p[8]], [0.0, p[9], p[10]], [0.0, 0.0, 1.0]])
        return Kp, Rp, p[3:6]

    def residuals(p):
        Kp, Rp, tp = unpack(p)
        return (project(Kp @ np.c_[Rp, tp], X) - x).ravel()

    p0 = np.r_[Rotation.from_matrix(R).as_rotvec(), t]
    if free_K:
        p0 = np.r_[p0, K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]]
    with np.errstate(all="ignore"):
        sol = least_squares(residuals, p0, loss="soft_l1", f_scale=scale_px)
    if not np.all(np.isfinite(sol.x)):
        return K, R, t, np.inf
    Kp, Rp, tp = unpack(sol.x)
    return Kp, Rp, tp, float(sol.cost)


def refine(x: np.ndarray, X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, *, free_K: bool = True,
           scale_px: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimise the reprojection error (robust soft-L1, ``scale_px``) over R, t and, with
    ``free_K``, the five intrinsics (H&Z's gold standard after the DLT), from the given
    estimate and from its ``mirror_pose``; returns the K, R, t with most points in front of
    the camera, then the lowest cost."""
    x = np.asarray(x, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    best = None
    for R0, t0 in ((R, t), mirror_pose(R, t, X)):
        Kr, Rr, tr, cost = _refine(x, X, K, R0, t0, free_K, scale_px)
        front = float(np.mean(depths(Kr, Rr, tr, X) > 0))
        key = (front > 0.5, -cost)
        if best is None or key > best[0]:
            best = (key, Kr, Rr, tr)
    return best[1], best[2], best[3]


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


def camera_from_map(nocs: np.ndarray, mask: np.ndarray, K: np.ndarray | None = None, robust: bool = False,
                    *, refined: bool = True, threshold: float = 2.0, seed: int = 0) -> dict | None:
    """Camera from a (3, H, W) NOCS map and a (H, W) bool mask; None with < 8 pixels.

    The normalised DLT (``robust``: RANSAC, ``threshold`` px) decomposed into K, R, t, C
    (its ``mirror_pose`` twin if most points are behind it). Returns P, K, R, t, C,
    ``rms_px``, ``front`` (fraction of points in front), ``inliers``, ``pixels``. With a
    known ``K`` also ``R_known_K``, ``C_known_K``, ``rms_px_known_K``: the pose alone
    (``calibrated_dlt``, with ``refined`` then ``refine``d on the reprojection error).
    Refining all 11 parameters is ill-posed on noisy maps (the focal length runs off
    with the distance), so the full camera stays the DLT's."""
    v, u = np.nonzero(mask)
    if len(u) < 8:
        return None
    x = np.stack([u, v], axis=1).astype(np.float64)
    X = nocs[:, v, u].T.astype(np.float64)
    if robust:
        P, inl = ransac_dlt(x, X, threshold=threshold, seed=seed)
    else:
        P, inl = dlt(x, X), np.ones(len(x), dtype=bool)
    Ke, R, t, C = decompose(P)
    if np.mean(depths(Ke, R, t, X[inl]) > 0) < 0.5:     # the twin behind the points: take the other
        R, t = mirror_pose(R, t, X[inl])
        C = -R.T @ t
        P = Ke @ np.c_[R, t]
    out = {"P": P, "K": Ke, "R": R, "t": t, "C": C, "rms_px": reprojection_rms(P, x[inl], X[inl]),
           "front": float(np.mean(depths(Ke, R, t, X[inl]) > 0)), "inliers": int(inl.sum()),
           "pixels": int(len(x))}
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        Rk, tk = calibrated_dlt(x[inl], X[inl], K)
        if refined:
            _, Rk, tk = refine(x[inl], X[inl], K, Rk, tk, free_K=False)
        out["R_known_K"], out["C_known_K"] = Rk, -Rk.T @ tk
        out["rms_px_known_K"] = reprojection_rms(K @ np.c_[Rk, tk], x[inl], X[inl])
    return out
