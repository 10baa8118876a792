"""Geometry of the procedural models: data types, lofting, closed primitives, atlas assembly.

Everything here works in the ShapeNetCore v2 frame (+Y up, front -Z, right
+X). Every primitive returns a ``Part``: a closed, consistently wound triangle
mesh with outward normals and tile-local UVs laid out as described in the
package docstring (side surface, start cap, end cap regions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ATLAS_SIZE = 512          # texture atlas is ATLAS_SIZE x ATLAS_SIZE pixels
TILE_PAD_PX = 3           # inset of the UV rectangle inside each tile, pixels

# Tile-local regions (u0, v0, u1, v1): side surface, start cap, end cap.
_SIDE = (0.0, 0.0, 1.0, 0.48)
_CAP0 = (0.0, 0.52, 0.48, 1.0)
_CAP1 = (0.52, 0.52, 1.0, 1.0)

_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------
# Data types
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class ProceduralModel:
    """One generated, textured model (arrays are read-only).

    vertices: (n, 3) float64, file/world frame (+Y up, front -Z), bbox centred, diagonal 1.
    faces:    (m, 3) int64 vertex indices, CCW seen from outside.
    uvs:      (m, 3, 2) float64 per-corner UV in [0, 1] (OBJ convention, v up).
    texture:  (h, w, 3) uint8 sRGB atlas.
    parts:    names of the parts present, in face order.
    """

    category: str
    model_id: str
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    texture: np.ndarray
    parts: tuple[str, ...]


@dataclass(frozen=True)
class Part:
    """One closed part before atlas packing.

    vertices: (n, 3) float64; faces: (m, 3) int64 indices into ``vertices``;
    uvs: (m, 3, 2) float64 tile-local UV in [0, 1]; material: tile name.
    """

    name: str
    material: str
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray


# --------------------------------------------------------------------------
# Geometry primitives
# --------------------------------------------------------------------------

def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if n == 0.0:
        raise ValueError("zero-length direction")
    return v / n


def _frame(axis, ref=None) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (e1, e2), both perpendicular to ``axis``; e1 is ``ref`` made perpendicular.

    (e1, e2, axis) is right-handed. Without ``ref`` (or if parallel to the
    axis) a world axis is used: -Y for mostly horizontal axes, +Z otherwise.
    """
    a = _unit(axis)
    candidates = ([ref] if ref is not None else []) + [-_Y, _Z, _X]
    for r in candidates:
        r = np.asarray(r, dtype=np.float64)
        r = r - np.dot(r, a) * a
        if np.linalg.norm(r) > 1e-6:
            e1 = _unit(r)
            return e1, np.cross(a, e1)
    raise AssertionError("unreachable")


def _region(uv: np.ndarray, region: tuple[float, float, float, float]) -> np.ndarray:
    """Map (..., 2) UVs in [0, 1] into ``region`` (u0, v0, u1, v1) of the tile."""
    u0, v0, u1, v1 = region
    out = np.empty_like(uv)
    out[..., 0] = u0 + uv[..., 0] * (u1 - u0)
    out[..., 1] = v0 + uv[..., 1] * (v1 - v0)
    return out


def _cap_uv(points: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar projection of a ring (n, 3) and its centre (3,) into [0, 1]^2 (aspect kept)."""
    normal = np.zeros(3)
    nxt = np.roll(points, -1, axis=0)
    normal[0] = np.sum((points[:, 1] - nxt[:, 1]) * (points[:, 2] + nxt[:, 2]))
    normal[1] = np.sum((points[:, 2] - nxt[:, 2]) * (points[:, 0] + nxt[:, 0]))
    normal[2] = np.sum((points[:, 0] - nxt[:, 0]) * (points[:, 1] + nxt[:, 1]))
    e1, e2 = _frame(normal, points[1] - points[0])
    rel = np.vstack([points, centre[None]]) - centre
    x, y = rel @ e1, rel @ e2
    ext = max(x.max() - x.min(), y.max() - y.min(), 1e-12)
    cu = 0.5 + (x - 0.5 * (x.max() + x.min())) / ext
    cv = 0.5 + (y - 0.5 * (y.max() + y.min())) / ext
    uv = np.clip(np.stack([cu, cv], axis=1), 0.0, 1.0)
    return uv[:-1], uv[-1]


def _loft(rings, start_apex=None, end_apex=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed mesh through cross-section rings.

    rings: (k, n, 3) points, k >= 2 rings (k >= 1 with an apex) of n >= 3 points, every ring a
    star-shaped polygon traversed in the same rotational sense. The ends are
    closed by an apex point (3,) if given, otherwise by a flat cap (a fan from
    vertex 0 for n == 4, from the ring centroid otherwise).

    Returns (vertices (V, 3), faces (F, 3) int64, uvs (F, 3, 2) tile-local),
    wound so the normals point outward (positive signed volume).
    """
    rings = np.asarray(rings, dtype=np.float64)
    k, n, _ = rings.shape
    verts = [rings.reshape(-1, 3)]
    nv = k * n
    faces: list[np.ndarray] = []
    uvs: list[np.ndarray] = []

    seg = np.linalg.norm(np.roll(rings, -1, axis=1) - rings, axis=2)  # (k, n)
    u = np.concatenate([np.zeros((k, 1)), np.cumsum(seg, axis=1)], axis=1)
    u = (u / u[:, -1:]).mean(axis=0)  # (n + 1,) perimeter fraction
    path = [rings.mean(axis=1)]
    if start_apex is not None:
        path.insert(0, np.asarray(start_apex, dtype=np.float64)[None])
    if end_apex is not None:
        path.append(np.asarray(end_apex, dtype=np.float64)[None])
    path = np.concatenate(path)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    v = dist / dist[-1] if dist[-1] > 0 else np.linspace(0.0, 1.0, len(path))
    v_ring = v[1:k + 1] if start_apex is not None else v[:k]

    j = np.arange(n)
    jn = (j + 1) % n
    for i in range(k - 1):
        a, b = i * n + j, i * n + jn
        c, d = (i + 1) * n + jn, (i + 1) * n + j
        ua, ub = u[j], u[j + 1]
        va, vb = np.full(n, v_ring[i]), np.full(n, v_ring[i + 1])
        pa, pb = np.stack([ua, va], 1), np.stack([ub, va], 1)
        pc, pd = np.stack([ub, vb], 1), np.stack([ua, vb], 1)
        faces.append(np.stack([a, b, c], axis=1))
        uvs.append(_region(np.stack([pa, pb, pc], 1), _SIDE))
        faces.append(np.stack([a, c, d], axis=1))
        uvs.append(_region(np.stack([pa, pc, pd], 1), _SIDE))

    def apex(ring_i: int, point, first: bool) -> None:
        nonlocal nv
        verts.append(np.asarray(point, dtype=np.float64)[None])
        idx = nv
        nv += 1
        base = ring_i * n
        vr, va = v_ring[ring_i], (0.0 if first else 1.0)
        um = 0.5 * (u[j] + u[j + 1])
        if first:
            tri = np.stack([base + jn, base + j, np.full(n, idx)], 1)
            tuv = np.stack([np.stack([u[j + 1], np.full(n, vr)], 1),
                            np.stack([u[j], np.full(n, vr)], 1),
                            np.stack([um, np.full(n, va)], 1)], 1)
        else:
            tri = np.stack([base + j, base + jn, np.full(n, idx)], 1)
            tuv = np.stack([np.stack([u[j], np.full(n, vr)], 1),
                            np.stack([u[j + 1], np.full(n, vr)], 1),
                            np.stack([um, np.full(n, va)], 1)], 1)
        faces.append(tri)
        uvs.append(_region(tuv, _SIDE))

    def cap(ring_i: int, first: bool) -> None:
        nonlocal nv
        ring = rings[ring_i]
        base = ring_i * n
        centre = ring.mean(axis=0)
        ruv, cuv = _cap_uv(ring, centre)
        region = _CAP0 if first else _CAP1
        if n == 4:
            jj = np.arange(1, n - 1)
            if first:
                tri = np.stack([np.zeros_like(jj), jj + 1, jj], 1)
            else:
                tri = np.stack([np.zeros_like(jj), jj, jj + 1], 1)
            faces.append(tri + base)
            uvs.append(_region(ruv[tri], region))
            return
        verts.append(centre[None])
        idx = nv
        nv += 1
        if first:
            tri = np.stack([np.full(n, -1), jn, j], 1)
        else:
            tri = np.stack([np.full(n, -1), j, jn], 1)
        local = np.where(tri[..., None] >= 0, ruv[np.maximum(tri, 0)], cuv)
        faces.append(np.where(tri >= 0, tri + base, idx))
        uvs.append(_region(local, region))

    if start_apex is not None:
        apex(0, start_apex, True)
    else:
        cap(0, True)
    if end_apex is not None:
        apex(k - 1, end_apex, False)
    else:
        cap(k - 1, False)

    vertices = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int64)
    t = np.concatenate(uvs)
    p0, p1, p2 = vertices[f[:, 0]], vertices[f[:, 1]], vertices[f[:, 2]]
    volume = np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() / 6.0
    if volume < 0:
        f = f[:, ::-1].copy()
        t = t[:, ::-1].copy()
    return vertices, f, np.clip(t, 0.0, 1.0)


def _part(name: str, material: str, mesh) -> Part:
    v, f, t = mesh
    return Part(name, material, v, f, t)


def _ring_superellipse(centre, e1, e2, a, b, n=16, power=2.0, phase=-math.pi / 2,
                       taper_top=0.0) -> np.ndarray:
    """(n, 3) ring ``centre + x e1 + y e2`` on the superellipse |x/a|^p + |y/b|^p = 1.

    ``phase`` is the parameter angle of vertex 0 (-pi/2: the -e2 extreme);
    ``taper_top`` narrows x linearly towards +e2 (0: none, 0.1: 10% at the top).
    """
    t = phase + 2.0 * math.pi * np.arange(n) / n
    c, s = np.cos(t), np.sin(t)
    x = np.sign(c) * np.abs(c) ** (2.0 / power)
    y = np.sign(s) * np.abs(s) ** (2.0 / power)
    x = x * (1.0 - taper_top * 0.5 * (y + 1.0))
    centre = np.asarray(centre, dtype=np.float64)
    return centre + (a * x)[:, None] * np.asarray(e1) + (b * y)[:, None] * np.asarray(e2)


def _ring_rect(centre, e1, e2, w, d) -> np.ndarray:
    """(4, 3) rectangle ``w`` along e1 by ``d`` along e2 around ``centre``."""
    centre = np.asarray(centre, dtype=np.float64)
    offs = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [w, d]
    return centre + offs[:, :1] * e1 + offs[:, 1:] * e2


def cylinder(name, material, p0, p1, r0, r1=None, n=16, ref=None) -> Part:
    """Closed (optionally tapered) cylinder from p0 (radius r0) to p1 (radius r1); n segments."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    e1, e2 = _frame(p1 - p0, ref)
    r1 = r0 if r1 is None else r1
    rings = [_ring_superellipse(p0, e1, e2, r0, r0, n, phase=0.0),
             _ring_superellipse(p1, e1, e2, r1, r1, n, phase=0.0)]
    return _part(name, material, _loft(rings))


def beam(name, material, p0, p1, w, d, width_dir=_X, w1=None, d1=None,
         power=None, n=16) -> Part:
    """Closed beam from p0 to p1 with a ``w`` x ``d`` cross-section (tapering to w1 x d1).

    ``w`` is measured along ``width_dir`` (made perpendicular to the beam axis),
    ``d`` along axis x width_dir. ``power`` (e.g. 4) rounds the section into a
    superellipse with n points instead of a rectangle.
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    ew, ed = _frame(p1 - p0, width_dir)
    w1 = w if w1 is None else w1
    d1 = d if d1 is None else d1
    if power is None:
        rings = [_ring_rect(p0, ew, ed, w, d), _ring_rect(p1, ew, ed, w1, d1)]
    else:
        rings = [_ring_superellipse(p0, ew, ed, w / 2, d / 2, n, power),
                 _ring_superellipse(p1, ew, ed, w1 / 2, d1 / 2, n, power)]
    return _part(name, material, _loft(rings))


def box(name, material, centre, size) -> Part:
    """Axis-aligned closed box: centre (3,), size (3,) = (x, y, z) extents."""
    c = np.asarray(centre, float)
    sx, sy, sz = size
    return beam(name, material, c - [0, sy / 2, 0], c + [0, sy / 2, 0], sx, sz, _X)


def _airfoil(m=9, te=0.004) -> np.ndarray:
    """(2m-1, 2) symmetric NACA-00xx section for unit chord and unit thickness ratio.

    Columns: chord position in [0, 1] (0 = leading edge), thickness offset.
    Ordered: upper surface TE -> LE, then lower surface LE -> TE; the trailing
    edge is slightly blunt (``te`` of chord per unit thickness).
    """
    x = 0.5 * (1.0 - np.cos(np.linspace(0.0, math.pi, m)))
    yt = 5.0 * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3 - 0.1015 * x**4)
    yt = yt + te * x / 0.12
    upper = np.stack([x[::-1], yt[::-1]], 1)
    lower = np.stack([x[1:], -yt[1:]], 1)
    return np.concatenate([upper, lower])


def lifting_surface(name, material, le_points, chords, tcs, e_chord, e_thick, m=9) -> Part:
    """Closed wing/fin lofted through airfoil sections.

    le_points: (k, 3) leading-edge point of each section; chords: (k,) chord
    lengths along ``e_chord``; tcs: (k,) thickness ratios, thickness along
    ``e_thick``.
    """
    foil = _airfoil(m)
    rings = []
    for p, c, tc in zip(np.asarray(le_points, float), chords, tcs):
        rings.append(p + (foil[:, :1] * c) * e_chord + (foil[:, 1:] * c * tc) * e_thick)
    return _part(name, material, _loft(np.array(rings)))


def _mirror_x(part: Part, name: str) -> Part:
    """Mirror a part through the x = 0 plane (winding re-oriented outward)."""
    v = part.vertices * [-1.0, 1.0, 1.0]
    return Part(name, part.material, v, part.faces[:, ::-1].copy(), part.uvs[:, ::-1].copy())


# --------------------------------------------------------------------------
# Normalisation and atlas assembly
# --------------------------------------------------------------------------

def _normalise(parts: list[Part]) -> list[Part]:
    """Centre the union bbox at the origin and scale its diagonal to 1."""
    allv = np.concatenate([p.vertices for p in parts])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    centre, diag = (lo + hi) / 2.0, float(np.linalg.norm(hi - lo))
    return [Part(p.name, p.material, (p.vertices - centre) / diag, p.faces, p.uvs) for p in parts]


def _assemble(category: str, mid: str, parts: list[Part], materials: dict) -> ProceduralModel:
    names = [p.name for p in parts]
    if len(set(names)) != len(names):
        raise AssertionError(f"duplicate part names in {names}")
    used: list[str] = []
    for p in parts:
        if p.material not in used:
            used.append(p.material)
    grid = 2 if len(used) <= 4 else 4
    if len(used) > grid * grid:
        raise AssertionError("too many materials for the atlas")
    tile = ATLAS_SIZE // grid
    pad = TILE_PAD_PX
    atlas = np.full((ATLAS_SIZE, ATLAS_SIZE, 3), 128, dtype=np.uint8)
    rects = {}
    for k, mat in enumerate(used):
        row, col = divmod(k, grid)
        img = np.clip(materials[mat](tile, pad), 0.0, 1.0)
        atlas[row * tile:(row + 1) * tile, col * tile:(col + 1) * tile] = np.round(img * 255.0).astype(np.uint8)
        u0 = (col * tile + pad) / ATLAS_SIZE
        v0 = (ATLAS_SIZE - (row + 1) * tile + pad) / ATLAS_SIZE
        span = (tile - 2 * pad) / ATLAS_SIZE
        rects[mat] = (u0, v0, span)

    verts, faces, uvs = [], [], []
    offset = 0
    for p in parts:
        u0, v0, span = rects[p.material]
        verts.append(p.vertices)
        faces.append(p.faces + offset)
        uvs.append(np.stack([u0 + p.uvs[..., 0] * span, v0 + p.uvs[..., 1] * span], axis=-1))
        offset += len(p.vertices)
    arrays = [np.ascontiguousarray(np.concatenate(verts), dtype=np.float64),
              np.ascontiguousarray(np.concatenate(faces), dtype=np.int64),
              np.ascontiguousarray(np.clip(np.concatenate(uvs), 0.0, 1.0), dtype=np.float64),
              atlas]
    for a in arrays:
        a.flags.writeable = False
    return ProceduralModel(category, mid, arrays[0], arrays[1], arrays[2], arrays[3], tuple(names))

