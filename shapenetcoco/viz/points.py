"""The union point cloud of an instance's views, a numpy splatting renderer, and a PLY writer.

Point order (PLY and ``Cloud``): views in index order; per view layer 00 then
layer 01; per layer the masked pixels in row-major order. Positions are NOCS
(float32, from ``Layers.exr``); colours are the input views' RGB: ``Color_00``
at layer-00 pixels, the peeled colour ``Color_01`` at layer-01 pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import View


@dataclass
class Cloud:
    """(n, 3) float32 ``xyz`` (NOCS), (n, 3) uint8 ``rgb``, (n,) uint16 ``view``, (n,) uint8 ``layer``."""

    xyz: np.ndarray
    rgb: np.ndarray
    view: np.ndarray
    layer: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)

    @staticmethod
    def concat(parts: list["Cloud"]) -> "Cloud":
        if not parts:
            return Cloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                         np.zeros(0, np.uint16), np.zeros(0, np.uint8))
        return Cloud(*(np.concatenate([getattr(p, k) for p in parts])
                       for k in ("xyz", "rgb", "view", "layer")))

    def select(self, index) -> "Cloud":
        return Cloud(self.xyz[index], self.rgb[index], self.view[index], self.layer[index])

    def nocs_rgb(self) -> np.ndarray:
        """(n, 3) uint8 colour of each point's NOCS position (the NOCS maps' colouring)."""
        return np.round(255 * np.clip(self.xyz, 0.0, 1.0)).astype(np.uint8)

    def subsample(self, max_points: int | None, seed: int = 0) -> "Cloud":
        """At most ``max_points`` points, a seeded random subset in the original order."""
        if max_points is None or len(self) <= max_points:
            return self
        index = np.sort(np.random.default_rng(seed).choice(len(self), size=max_points, replace=False))
        return self.select(index)


def view_cloud(view: View) -> Cloud:
    """Both layers of one view as points (masked pixels only)."""
    parts = []
    for layer, (mask, colours) in enumerate(zip(view.mask, (view.color_00, view.color_01))):
        xyz = view.nocs(f"{layer:02d}")[mask].astype(np.float32)
        n = len(xyz)
        parts.append(Cloud(xyz, colours[mask].astype(np.uint8), np.full(n, view.index, np.uint16),
                           np.full(n, layer, np.uint8)))
    return Cloud.concat(parts)


# Fixed viewpoints of the cloud renders: (name, camera direction from the centre, image-up hint).
# In ShapeNet v2's frame (+y up, front -z; the embedded default's frame) "front" looks at the front.
def _direction(azimuth: float, elevation: float) -> np.ndarray:
    a, e = np.radians(azimuth), np.radians(elevation)
    return np.array([np.sin(a) * np.cos(e), np.sin(e), -np.cos(a) * np.cos(e)])


VIEWPOINTS = (
    ("front 3/4 (az 35, el 25)", _direction(35, 25), np.array([0.0, 1.0, 0.0])),
    ("back 3/4 (az 215, el 25)", _direction(215, 25), np.array([0.0, 1.0, 0.0])),
    ("top (el 90, front down)", np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])),
)


def camera_axes(direction: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) rows = image right, image down, forward (OpenCV camera axes) for a camera at ``direction``."""
    forward = -np.asarray(direction, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def render(xyz: np.ndarray, colours: np.ndarray, size: int, direction: np.ndarray, up: np.ndarray,
           background=(32, 32, 32), splat: int | None = None, shade: float = 0.3) -> np.ndarray:
    """Orthographic z-buffered render of (n, 3) NOCS points as a (size, size, 3) uint8 image.

    The sphere of radius 0.5 around (0.5, 0.5, 0.5), which holds every NOCS point
    (the tight box's diagonal is 1), maps to the same square in every render, so
    renders of different clouds are at the same scale. Each point is a
    ``splat`` x ``splat`` square; the nearest point wins a pixel; colours darken
    by up to ``shade`` with depth.
    """
    image = np.empty((size, size, 3), np.uint8)
    image[:] = background
    if len(xyz) == 0:
        return image
    splat = splat or max(2, int(round(size / 128)))
    axes = camera_axes(direction, up)
    cam = (np.asarray(xyz, np.float64) - 0.5) @ axes.T  # (n, 3): right, down, forward
    scale = (size - splat) / 1.04  # half-extent 0.52 NOCS units
    u = np.floor(size / 2 + cam[:, 0] * scale - splat / 2).astype(np.int64)
    v = np.floor(size / 2 + cam[:, 1] * scale - splat / 2).astype(np.int64)
    z = cam[:, 2]
    tone = 1.0 - shade * np.clip((z + 0.5), 0.0, 1.0)
    shaded = np.clip(colours.astype(np.float64) * tone[:, None], 0, 255).astype(np.uint8)
    order = np.argsort(z, kind="stable")  # nearest first: rank i = i-th nearest point
    u, v, shaded = u[order], v[order], shaded[order]
    # points with the same splat corner cover the same square: only the nearest can show
    near = (u > -splat) & (u < size) & (v > -splat) & (v < size)
    u, v, shaded = u[near], v[near], shaded[near]
    _, first_seen = np.unique((v + splat) * (size + splat) + (u + splat), return_index=True)
    keep = np.sort(first_seen)  # return_index gives each corner's first (nearest) point
    u, v, shaded = u[keep], v[keep], shaded[keep]
    n = len(u)
    if n == 0:
        return image
    rank = np.arange(n, dtype=np.int64)
    keys = []
    for dv in range(splat):
        for du in range(splat):
            uu, vv = u + du, v + dv
            inside = (uu >= 0) & (uu < size) & (vv >= 0) & (vv < size)
            keys.append((vv[inside] * size + uu[inside]) * n + rank[inside])
    key = np.sort(np.concatenate(keys))  # by pixel, then by rank
    pix = key // n
    first = np.ones(len(key), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]  # the nearest point of each covered pixel
    image.reshape(-1, 3)[pix[first]] = shaded[key[first] % n]
    return image


def voxel_ids(xyz: np.ndarray, resolution: int = 64) -> np.ndarray:
    """Unique occupied voxel ids of NOCS points on a ``resolution``^3 grid over [0, 1]^3."""
    q = np.clip((np.asarray(xyz) * resolution).astype(np.int64), 0, resolution - 1)
    return np.unique((q[:, 0] * resolution + q[:, 1]) * resolution + q[:, 2])


def completeness(reference: np.ndarray, xyz: np.ndarray, threshold: float = 0.01, sample: int = 20_000,
                 *, max_tree: int = 200_000, seed: int = 0) -> float:
    """Share of the (n, 3) ``reference`` points within ``threshold`` of the (m, 3) ``xyz`` points.

    Estimated on a seeded random sample of ``sample`` reference points against at most
    ``max_tree`` points of ``xyz``; 0 when ``xyz`` is empty.
    """
    from scipy.spatial import cKDTree

    if len(xyz) == 0 or len(reference) == 0:
        return 0.0
    rng = np.random.default_rng(seed)
    if len(reference) > sample:
        reference = reference[rng.choice(len(reference), size=sample, replace=False)]
    if len(xyz) > max_tree:
        xyz = xyz[rng.choice(len(xyz), size=max_tree, replace=False)]
    dist, _ = cKDTree(np.asarray(xyz, np.float64)).query(np.asarray(reference, np.float64), k=1,
                                                         distance_upper_bound=threshold)
    return float(np.mean(dist <= threshold))


def write_ply(path: Path, cloud: Cloud, comments: list[str] = ()) -> None:
    """Binary little-endian PLY: float x, y, z (NOCS); uchar red, green, blue; uchar layer; ushort view."""
    n = len(cloud)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                      ("blue", "u1"), ("layer", "u1"), ("view", "<u2")])
    rec = np.empty(n, dtype)
    rec["x"], rec["y"], rec["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    rec["red"], rec["green"], rec["blue"] = cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]
    rec["layer"], rec["view"] = cloud.layer, cloud.view
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [f"element vertex {n}", "property float x", "property float y", "property float z",
               "property uchar red", "property uchar green", "property uchar blue",
               "property uchar layer", "property ushort view", "end_header"]
    Path(path).write_bytes(("\n".join(header) + "\n").encode("ascii") + rec.tobytes())
