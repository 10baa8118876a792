"""Independent ray-cast reference for checking the Blender depth-peeled renders.

This module deliberately shares no code with ``shapenetcoco``: it uses only
numpy and trimesh's pure-python ray/triangle intersector
(``trimesh.ray.ray_triangle.RayMeshIntersector``, not embree).

Camera convention (OpenCV pinhole):

* camera frame: x right, y down, z forward;
* ``world_to_camera`` is a 4x4 matrix, ``x_cam = R @ x_world + t``;
* pixel (row ``v``, column ``u``) has its centre at the integer coordinates
  ``(u, v)``, so its ray has camera-frame direction ``K^-1 [u, v, 1]``;
* flattened pixel arrays are row-major: ``index = v * W + u``.

Notes on trimesh (checked against trimesh 5.2 ``trimesh/ray/ray_triangle.py``):

* ``intersects_id(..., multiple_hits=True, return_locations=False)`` returns
  every (triangle, ray) pair whose plane intersection lies inside the
  triangle (barycentric tolerance ``tol.zero``) and in front of the origin.
  Nothing stops early and nothing is deduplicated; the pairs come in
  candidate order, NOT sorted along the ray.
* With ``return_locations=True`` trimesh drops rows with identical
  (location, ray) - which would silently merge duplicated / coincident faces.
  We therefore ask only for the ids and compute the ray parameter ourselves
  from the triangle plane, then sort per ray.
* A ray through an edge shared by two triangles is reported once per
  triangle; ``hits`` keeps that raw count, ``hits_dedup`` merges hits closer
  than ``DEDUP_DISTANCE`` along the same ray.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

__all__ = ["DEDUP_DISTANCE", "pixel_rays", "sorted_hits", "cast_layers"]

#: Hits of one ray closer than this (in ray distance, scene units) to the
#: previous hit are merged when computing ``hits_dedup``.
DEDUP_DISTANCE = 1e-6


def _check_pose(K: np.ndarray, world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    M = np.asarray(world_to_camera, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    if M.shape != (4, 4):
        raise ValueError(f"world_to_camera must be 4x4, got {M.shape}")
    return K, M


def pixel_rays(
    K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rays through the pixel centres, in world coordinates.

    Returns ``origins`` (H*W, 3) (all equal to the camera centre) and unit
    ``directions`` (H*W, 3), row-major (``index = v * W + u``).
    """
    K, M = _check_pose(K, world_to_camera)
    width, height = int(width), int(height)
    R = M[:3, :3]
    t = M[:3, 3]
    # camera centre: R c + t = 0  ->  c = -R^T t
    centre = -R.T @ t

    v, u = np.meshgrid(
        np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij"
    )
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)  # (N, 3)
    d_cam = np.linalg.solve(K, pix.T).T  # K^-1 [u, v, 1]
    d_world = d_cam @ R  # (R^T d)^T = d^T R
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    origins = np.broadcast_to(centre, d_world.shape).copy()
    return origins, d_world


def sorted_hits(
    vertices: np.ndarray,
    faces: np.ndarray,
    origins: np.ndarray,
    directions: np.ndarray,
) -> dict:
    """All ray/mesh intersections as flat arrays, sorted by (ray, distance).

    Returns a dict of 1-D arrays of equal length (one entry per raw hit):
    ``ray`` (int64), ``distance`` (float64, along the unit direction),
    ``triangle`` (int64), ``points`` (h, 3) world coordinates.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)

    empty = {
        "ray": np.zeros(0, np.int64),
        "distance": np.zeros(0, np.float64),
        "triangle": np.zeros(0, np.int64),
        "points": np.zeros((0, 3), np.float64),
    }
    if len(faces) == 0 or len(origins) == 0:
        return empty

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
    intersector = RayMeshIntersector(mesh)
    index_tri, index_ray = intersector.intersects_id(
        ray_origins=origins,
        ray_directions=directions,
        multiple_hits=True,
        return_locations=False,
    )
    index_tri = np.asarray(index_tri, dtype=np.int64)
    index_ray = np.asarray(index_ray, dtype=np.int64)
    if index_tri.size == 0:
        return empty

    # Ray parameter from the triangle plane: n . (o + s d - v0) = 0.
    tri = vertices[faces[index_tri]]  # (h, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    o = origins[index_ray]
    d = directions[index_ray]
    denom = np.einsum("ij,ij->i", normal, d)
    numer = np.einsum("ij,ij->i", normal, tri[:, 0] - o)
    ok = np.abs(denom) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(ok, numer / np.where(ok, denom, 1.0), np.nan)
    ok &= np.isfinite(dist) & (dist > 0)  # strictly in front of the camera

    index_tri, index_ray, dist = index_tri[ok], index_ray[ok], dist[ok]
    order = np.lexsort((index_tri, dist, index_ray))  # by ray, then distance
    index_tri, index_ray, dist = index_tri[order], index_ray[order], dist[order]
    points = origins[index_ray] + dist[:, None] * directions[index_ray]
    return {"ray": index_ray, "distance": dist, "triangle": index_tri, "points": points}


def cast_layers(
    vertices: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    world_to_camera: np.ndarray,
    width: int,
    height: int,
    nocs_centre: np.ndarray,
    nocs_diagonal: float,
) -> dict:
    """Every intersection of every pixel-centre ray with the triangle mesh.

    Returns a dict of per-pixel arrays of shape (H, W) or (H, W, 3):

    * ``hits`` int32: raw number of intersections (shared edges and
      duplicated faces count once per triangle);
    * ``hits_dedup`` int32: hits closer than ``DEDUP_DISTANCE`` along the ray
      to the previous hit merged;
    * ``mask_00``, ``mask_01`` bool: ``hits >= 1``;
    * ``depth_00``, ``depth_01`` float64: camera-frame z of the first / last
      hit, 0 where none;
    * ``points_00``, ``points_01`` float64 (H, W, 3): world coordinates of the
      first / last hit, 0 where none;
    * ``nocs_00``, ``nocs_01`` float64 (H, W, 3):
      ``(p - nocs_centre) / nocs_diagonal + 0.5`` of the first / last hit,
      0 where none.
    """
    K, M = _check_pose(K, world_to_camera)
    width, height = int(width), int(height)
    n_pix = width * height
    centre = np.asarray(nocs_centre, dtype=np.float64).reshape(3)
    diagonal = float(nocs_diagonal)

    origins, directions = pixel_rays(K, M, width, height)
    h = sorted_hits(vertices, faces, origins, directions)
    ray, dist, points = h["ray"], h["distance"], h["points"]

    hits = np.bincount(ray, minlength=n_pix).astype(np.int32)

    hits_dedup = np.zeros(n_pix, dtype=np.int32)
    first = np.zeros((n_pix, 3))
    last = np.zeros((n_pix, 3))
    has = hits > 0
    if ray.size:
        new_ray = np.ones(ray.size, dtype=bool)
        new_ray[1:] = ray[1:] != ray[:-1]
        new_layer = new_ray.copy()
        new_layer[1:] |= np.diff(dist) > DEDUP_DISTANCE
        hits_dedup = np.bincount(ray[new_layer], minlength=n_pix).astype(np.int32)

        start = np.flatnonzero(new_ray)  # first hit of each hit ray (sorted)
        end = np.append(start[1:], ray.size) - 1  # last hit of each hit ray
        first[ray[start]] = points[start]
        last[ray[end]] = points[end]

    R, t = M[:3, :3], M[:3, 3]
    depth_first = np.where(has, first @ R[2] + t[2], 0.0)
    depth_last = np.where(has, last @ R[2] + t[2], 0.0)
    nocs_first = np.where(has[:, None], (first - centre) / diagonal + 0.5, 0.0)
    nocs_last = np.where(has[:, None], (last - centre) / diagonal + 0.5, 0.0)

    s1, s3 = (height, width), (height, width, 3)
    mask = has.reshape(s1)
    return {
        "hits": hits.reshape(s1),
        "hits_dedup": hits_dedup.reshape(s1),
        "mask_00": mask,
        "mask_01": mask.copy(),
        "depth_00": depth_first.reshape(s1),
        "depth_01": depth_last.reshape(s1),
        "nocs_00": nocs_first.reshape(s3),
        "nocs_01": nocs_last.reshape(s3),
        "points_00": first.reshape(s3),
        "points_01": last.reshape(s3),
    }
