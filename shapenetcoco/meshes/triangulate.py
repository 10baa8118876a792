"""Polygons split into triangles once, here, for every reader: the canonical OBJ that Blender
imports holds triangles only, and verify, the NOCS transform and the Chamfer check use the
same ones (:meth:`canonical.Canon.triangulated`).

A polygon is projected onto the plane of its Newell normal (the axis of the normal's largest
component dropped), then split:

- a triangle stays as it is;
- a polygon that is convex in that projection (every turn the same way, one turn around) is
  a fan from its first corner, the split that Blender and trimesh make of a convex quad;
- a quad with one reflex corner is cut along the diagonal through that corner;
- any other polygon (concave or self-intersecting, of five corners or more) is ear-clipped
  (mapbox earcut); where earcut finds no triangle (a polygon of zero area in its plane) it
  is a fan.

Every triangle keeps the polygon's winding. A non-planar polygon has no one right split; this
one is deterministic and shared, which is what keeps the renderer and the checks in step.
"""

from __future__ import annotations

import numpy as np

_TURN_EPS = 1e-12  # relative to the polygon's squared size: a straight corner is not a reflex one


def _project(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, n, 2) coordinates of ``points`` (m, n, 3) in the plane of each polygon's Newell
    normal, and (m,) the sign that makes the polygon's winding positive in them."""
    nxt = np.roll(points, -1, axis=1)
    normal = np.cross(points, nxt).sum(axis=1)                      # (m, 3), twice the vector area
    drop = np.abs(normal).argmax(axis=1)                           # (m,)
    keep = np.array([[1, 2], [2, 0], [0, 1]])[drop]                # a right-handed pair per dropped axis
    xy = np.take_along_axis(points, keep[:, None, :], axis=2)
    sign = np.where(normal[np.arange(len(points)), drop] < 0, -1.0, 1.0)
    return xy, sign


def _turns(xy: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """(m, n) signed turn at each corner (positive: the polygon's own winding)."""
    before = xy - np.roll(xy, 1, axis=1)
    after = np.roll(xy, -1, axis=1) - xy
    cross = before[..., 0] * after[..., 1] - before[..., 1] * after[..., 0]
    return cross * sign[:, None]


def _convex(xy: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """(m,) True where the polygon is convex in its projection (no reflex corner, one turn around)."""
    turns = _turns(xy, sign)
    size = np.ptp(xy.reshape(len(xy), -1), axis=1) ** 2 + 1e-300
    no_reflex = (turns >= -_TURN_EPS * size[:, None]).all(axis=1)
    before = xy - np.roll(xy, 1, axis=1)
    heading = np.arctan2(before[..., 1], before[..., 0])
    step = np.angle(np.exp(1j * (np.roll(heading, -1, axis=1) - heading)))  # each turn in (-pi, pi]
    once = np.abs(np.abs(step.sum(axis=1)) - 2 * np.pi) < 1e-6
    return no_reflex & once


def _fan(n: int, start: np.ndarray) -> np.ndarray:
    """(m, n - 2, 3) local corner indices of a fan from corner ``start`` (m,) of n-gons."""
    j = np.arange(n - 2)
    local = np.stack([np.zeros(n - 2, np.int64), j + 1, j + 2], axis=1)  # (n-2, 3)
    return (local[None] + start[:, None, None]) % n


def _earcut(xy: np.ndarray, sign: float) -> np.ndarray:
    """(k, 3) local corner indices of one polygon ear-clipped, wound like the polygon."""
    import mapbox_earcut

    n = len(xy)
    tri = np.asarray(mapbox_earcut.triangulate_float64(np.ascontiguousarray(xy, dtype=np.float64),
                                                       np.array([n], dtype=np.uint32)), dtype=np.int64)
    tri = tri.reshape(-1, 3)
    if not len(tri):
        return _fan(n, np.zeros(1, np.int64))[0]
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    flip = area * sign < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def triangulate(vertices: np.ndarray, sizes: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split polygon faces into triangles.

    ``vertices`` (n, 3) float64; ``sizes`` (F,) corners per face (each >= 3); ``v`` (C,) the
    vertex index of each corner, faces one after another. Returns ``corners`` (T, 3): for
    each triangle the indices into the flat corner arrays (``v``, and a mesh's ``vt``/``vn``),
    and ``face`` (T,): the face each triangle comes from. Triangles are in face order.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    starts = np.cumsum(sizes) - sizes
    if not len(sizes) or (sizes == 3).all():
        corners = starts[:, None] + np.arange(3)[None, :]
        return corners.astype(np.int64).reshape(-1, 3), np.arange(len(sizes), dtype=np.int64)
    pieces: list[tuple[np.ndarray, np.ndarray]] = []  # (face (k,), corners (k, 3)) per size group
    for n in np.unique(sizes):
        n = int(n)
        faces = np.flatnonzero(sizes == n)
        local = np.arange(n)
        if n == 3:
            tri = np.broadcast_to(local, (len(faces), 1, 3))
        else:
            points = vertices[v[starts[faces][:, None] + local[None, :]]]
            xy, sign = _project(points)
            start = np.zeros(len(faces), np.int64)
            convex = _convex(xy, sign)
            if n == 4:  # a concave quad: the fan from its one reflex corner
                turns = _turns(xy, sign)
                start = np.where(convex, 0, turns.argmin(axis=1))
                tri = _fan(4, start)
            else:
                tri = _fan(n, start)
                for i in np.flatnonzero(~convex):
                    ear = _earcut(xy[i], float(sign[i]))
                    pieces.append((np.full(len(ear), faces[i]), starts[faces[i]] + ear))
                faces, tri = faces[convex], tri[convex]
        k = tri.shape[1]
        pieces.append((np.repeat(faces, k), (starts[faces][:, None, None] + tri).reshape(-1, 3)))
    face = np.concatenate([p[0] for p in pieces])
    corners = np.concatenate([p[1] for p in pieces])
    order = np.argsort(face, kind="stable")
    return corners[order].astype(np.int64), face[order].astype(np.int64)
