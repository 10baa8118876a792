"""Camera geometry on NOCS maps: back-projection, projection, DLT camera recovery.

Camera recovery from the same correspondences (the DLT) is ``geometry/dlt.py``. All functions
take OpenCV cameras (``K`` (3, 3), ``world_to_camera`` (4, 4);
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
