"""Procedural cars, chairs and airplanes: the embedded default dataset source.

When no ShapeNet copy is available, the pipeline renders these deterministic,
textured stand-ins instead. Every model is built from simple closed parts
(boxes, beams, cylinders, lofts through cross-section rings, airfoils) in
ShapeNetCore v2's canonical frame:

* +Y is up, the object's front faces -Z, the object's right is +X;
* the bounding box is centred on the origin and its diagonal is 1 (like
  ShapeNetCore's normalisation), so proportions, not sizes, are what vary.

Parts may interpenetrate, as in real ShapeNet meshes, but each part on its own
is a closed, consistently wound triangle mesh with outward normals (CCW seen
from outside). Parts that share a material (the four legs of a chair, the four
wheels of a car) share one tile of the model's single texture atlas.

Texture layout inside one tile (tile-local UV, v up): the side surface of a
part (around x along) uses ``[0, 1] x [0, 0.48]``, its start cap
``[0, 0.48] x [0.52, 1]`` and its end cap ``[0.52, 1] x [0.52, 1]``. Tiles are
inset by a few pixels inside the atlas so bilinear sampling stays in the tile.

UVs follow the OBJ / OpenGL convention: ``(0, 0)`` is the bottom-left corner
of the texture image, ``v`` grows upwards (image row 0 is ``v = 1``).

Pure Python + numpy + pillow; never imports ``bpy``.
"""

from __future__ import annotations

import colorsys
import hashlib
import math
import operator
import pathlib
from dataclasses import dataclass
from typing import Callable

import numpy as np
from PIL import Image

__all__ = [
    "PROCEDURAL_CATEGORIES",
    "ProceduralModel",
    "Part",
    "model_id",
    "generate",
    "generate_parts",
    "write_obj",
    "is_closed_oriented",
]

PROCEDURAL_CATEGORIES = ("cars", "chairs", "airplanes")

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
# Public data types and API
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


def _key(category: str, index: int, seed: int) -> str:
    if category not in PROCEDURAL_CATEGORIES:
        raise ValueError(
            f"unknown procedural category {category!r}; expected one of {PROCEDURAL_CATEGORIES}"
        )
    return f"{category}/{operator.index(seed)}/{operator.index(index)}"


def model_id(category: str, index: int, seed: int) -> str:
    """Stable, filesystem-safe id: ``"proc-"`` + 16 hex chars of sha256("category/seed/index")."""
    digest = hashlib.sha256(_key(category, index, seed).encode("ascii")).hexdigest()
    return "proc-" + digest[:16]


def _rng(category: str, index: int, seed: int) -> np.random.Generator:
    digest = hashlib.sha256(_key(category, index, seed).encode("ascii")).digest()
    return np.random.default_rng(int.from_bytes(digest, "little"))


def generate_parts(category: str, index: int, seed: int) -> tuple[list[Part], dict[str, Callable]]:
    """The normalised parts of one model and its material painters.

    Returns ``(parts, materials)``: parts already in the final frame (bbox
    centred, diagonal 1) with tile-local UVs; ``materials`` maps a material
    name to ``painter(tile_px, pad_px) -> (tile_px, tile_px, 3) float`` image.
    Deterministic in (category, index, seed).
    """
    rng = _rng(category, index, seed)
    builder = {"cars": _build_car, "chairs": _build_chair, "airplanes": _build_airplane}[category]
    parts, materials = builder(rng)
    return _normalise(parts), materials


def generate(category: str, index: int, seed: int) -> ProceduralModel:
    """Generate one textured model; same arguments give bit-identical arrays.

    Raises ValueError for a category not in PROCEDURAL_CATEGORIES.
    """
    mid = model_id(category, index, seed)
    parts, materials = generate_parts(category, index, seed)
    return _assemble(category, mid, parts, materials)


def write_obj(model: ProceduralModel, folder: pathlib.Path) -> pathlib.Path:
    """Write ``folder/model.obj``, ``model.mtl`` and ``texture.png``; return the OBJ path.

    Standard Wavefront OBJ (``v``, ``vt``, ``f v/vt``, 1-based, one material
    ``body``), numbers as ``%.6f``: output is byte-deterministic.
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    Image.fromarray(np.ascontiguousarray(model.texture), "RGB").save(
        folder / "texture.png", format="PNG", compress_level=6
    )
    (folder / "model.mtl").write_text(
        "# shapenetcoco procedural material\n"
        "newmtl body\n"
        "Ka 0.000000 0.000000 0.000000\n"
        "Kd 1.000000 1.000000 1.000000\n"
        "Ks 0.000000 0.000000 0.000000\n"
        "Ns 10.000000\n"
        "d 1.000000\n"
        "illum 1\n"
        "map_Kd texture.png\n",
        encoding="ascii",
        newline="\n",
    )

    vt_index: dict[str, int] = {}
    vt_lines: list[str] = []
    corner_vt = np.empty(model.uvs.shape[0] * 3, dtype=np.int64)
    for k, (u, v) in enumerate(model.uvs.reshape(-1, 2).tolist()):
        text = "vt %.6f %.6f" % (u, v)
        idx = vt_index.get(text)
        if idx is None:
            idx = len(vt_lines) + 1
            vt_index[text] = idx
            vt_lines.append(text)
        corner_vt[k] = idx
    corner_vt = corner_vt.reshape(-1, 3)

    lines = [
        f"# shapenetcoco procedural model {model.model_id} ({model.category})",
        f"# parts: {' '.join(model.parts)}",
        "mtllib model.mtl",
        f"o {model.model_id}",
    ]
    lines += ["v %.6f %.6f %.6f" % tuple(p) for p in model.vertices.tolist()]
    lines += vt_lines
    lines += ["usemtl body", "s off"]
    fv = (model.faces + 1).tolist()
    ft = corner_vt.tolist()
    lines += [
        f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(fv, ft)
    ]
    path = folder / "model.obj"
    path.write_text("\n".join(lines) + "\n", encoding="ascii", newline="\n")
    return path


def is_closed_oriented(faces: np.ndarray) -> bool:
    """True if every directed edge of ``faces`` (m, 3) has exactly one opposite twin.

    That is: the mesh is closed (watertight, 2-manifold along edges) and its
    winding is consistent.
    """
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(f.max()) + 1
    fwd = edges[:, 0] * n + edges[:, 1]
    rev = edges[:, 1] * n + edges[:, 0]
    if len(np.unique(fwd)) != len(fwd):
        return False
    return bool(np.array_equal(np.sort(fwd), np.sort(rev)))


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


# --------------------------------------------------------------------------
# Texture painters: painter(tile_px, pad_px) -> (tile_px, tile_px, 3) float in [0, 1]
# --------------------------------------------------------------------------

def _tile_uv(ts: int, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Tile-local (u, v) of every pixel centre, (ts, ts) each, v up, matching the UV inset."""
    span = ts - 2 * pad
    u = (np.arange(ts) + 0.5 - pad) / span
    v = ((ts - pad) - (np.arange(ts) + 0.5)) / span
    return np.meshgrid(u, v)


class _Regions:
    """Masks and region-local coordinates of one tile: side (su, sv), caps (cu, cv)."""

    def __init__(self, ts: int, pad: int):
        u, v = _tile_uv(ts, pad)
        self.u, self.v = u, v
        self.side = v < 0.5
        self.cap0 = (v >= 0.5) & (u < 0.5)
        self.cap1 = (v >= 0.5) & (u >= 0.5)
        self.su, self.sv = u, v / 0.48
        self.cu = np.where(u < 0.5, u / 0.48, (u - 0.52) / 0.48)
        self.cv = (v - 0.52) / 0.48
        self.r = 2.0 * np.hypot(self.cu - 0.5, self.cv - 0.5)       # 0 centre .. 1 edge of cap
        self.theta = np.arctan2(self.cv - 0.5, self.cu - 0.5)


def _noise(rng: np.random.Generator, ts: int, cells=(6, 6)) -> np.ndarray:
    """(ts, ts) smooth value noise in [0, 1]; ``cells`` = (rows, cols) of the lattice."""
    cy, cx = cells
    grid = rng.random((cy + 1, cx + 1))
    y = np.linspace(0.0, cy, ts, endpoint=False) + 0.5 * cy / ts
    x = np.linspace(0.0, cx, ts, endpoint=False) + 0.5 * cx / ts
    iy, ix = np.minimum(y.astype(int), cy - 1), np.minimum(x.astype(int), cx - 1)
    fy, fx = y - iy, x - ix
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    g00 = grid[iy][:, ix]
    g01 = grid[iy][:, ix + 1]
    g10 = grid[iy + 1][:, ix]
    g11 = grid[iy + 1][:, ix + 1]
    top = g00 + (g01 - g00) * fx[None]
    bot = g10 + (g11 - g10) * fx[None]
    return top + (bot - top) * fy[:, None]


def _col(c) -> np.ndarray:
    return np.asarray(c, dtype=np.float64).reshape(1, 1, 3)


def _mix(a, b, t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)[..., None]
    return a * (1.0 - t) + b * t


def _hsv(h, s, v) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))


def _jitter(rng, rgb, amount=0.06) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)
    return tuple(float(x) for x in c)


def _painter(fn, seed: int, **kw) -> Callable:
    """Bind a pattern function's colours and noise seed: ``painter(tile_px, pad_px) -> image``.

    The pattern function is called as ``fn(regions, rng, tile_px, **kw)`` and
    returns a (tile_px, tile_px, 3) float image in [0, 1].
    """
    def paint(ts: int, pad: int) -> np.ndarray:
        return fn(_Regions(ts, pad), np.random.default_rng(seed), ts, **kw)
    return paint


def _grain(R, rng, ts, amp=0.06):
    return 1.0 + amp * (2.0 * _noise(rng, ts, (5, 5)) - 1.0) + 0.5 * amp * (rng.random((ts, ts)) - 0.5)


def _pat_paint(R, rng, ts, color, accent, stripe, seams):
    """Car paint: colour with soft noise, dark door seams along the sides, optional stripes."""
    base = _col(color) * _grain(R, rng, ts, 0.05)[..., None]
    img = base.copy()
    side_band = ((R.su > 0.12) & (R.su < 0.38)) | ((R.su > 0.62) & (R.su < 0.88))
    for s in seams:
        line = R.side & side_band & (np.abs(R.sv - s) < 0.006)
        img[line] = img[line] * 0.35
    acc = _col(accent)[0, 0]
    if stripe == "racing":
        m = R.side & ((np.abs(R.su - 0.5 - 0.035) < 0.02) | (np.abs(R.su - 0.5 + 0.035) < 0.02))
        img[m] = acc
    elif stripe == "side":
        m = R.side & ((np.abs(R.su - 0.3) < 0.012) | (np.abs(R.su - 0.7) < 0.012))
        img[m] = acc
    return img


def _pat_cabin(R, rng, ts, paint, glass, pillars, sunroof):
    """Cabin: paint roof and sill, dark glass window band with reflections, pillars."""
    img = _col(paint) * _grain(R, rng, ts, 0.04)[..., None]
    win = R.side & (R.sv > 0.16) & (R.sv < 0.86)
    streak = (np.mod(R.su * 9.0 + R.sv * 1.5, 1.0) < 0.12).astype(float)
    g = _col(glass) * (0.75 + 0.5 * R.sv)[..., None] + 0.18 * streak[..., None]
    for p in pillars:
        win &= np.abs(R.su - p) > 0.018
    img[win] = g[win]
    if sunroof:
        m = R.cap1 & (np.abs(R.cu - 0.5) < 0.22) & (np.abs(R.cv - 0.5) < 0.16)
        img[m] = g[m] * 0.7
    return img


def _pat_tire(R, rng, ts, rim, spokes, rim_r):
    """Tyre: rubber with tread blocks on the side, rim with spokes on both caps."""
    rubber = np.array([0.07, 0.07, 0.08])
    img = np.ones((ts, ts, 3)) * rubber * _grain(R, rng, ts, 0.15)[..., None]
    tread = (np.mod(R.su * 64.0, 1.0) < 0.35) & (R.sv > 0.08) & (R.sv < 0.92)
    groove = np.abs(np.mod(R.sv * 3.0, 1.0) - 0.5) < 0.05
    img[R.side & (tread | groove)] *= 0.45
    cap = R.cap0 | R.cap1
    rimc = _col(rim)[0, 0]
    shade = 0.85 + 0.3 * (R.cu - R.cv)
    in_rim = cap & (R.r < rim_r)
    img[in_rim] = (rimc * shade[..., None])[in_rim]
    spoke = np.cos(spokes * R.theta) > 0.2
    holes = cap & (R.r > 0.25) & (R.r < rim_r - 0.08) & ~spoke
    img[holes] = rimc * 0.18
    lip = cap & (np.abs(R.r - rim_r) < 0.03)
    img[lip] = rimc * 0.6
    nuts = cap & (np.abs(R.r - 0.16) < 0.035) & (np.cos(5 * R.theta) > 0.85)
    img[nuts] = rimc * 0.4
    wall = cap & (R.r > rim_r + 0.03) & (np.abs(R.r - 0.5 * (rim_r + 1.0)) < 0.012)
    img[wall] = rubber * 2.2
    return img


def _pat_light(R, rng, ts, color):
    """Lamp: bright colour with a grid of reflector cells."""
    cells = ((np.floor(R.u * 10) + np.floor(R.v * 6)) % 2).astype(float)
    img = _col(color) * (0.82 + 0.18 * cells)[..., None]
    border = (np.mod(R.u * 10, 1.0) < 0.08) | (np.mod(R.v * 6, 1.0) < 0.08)
    img[border] *= 0.7
    return img


def _pat_trim(R, rng, ts, color):
    """Black/grey trim: slats of a grille, slightly noisy."""
    img = _col(color) * _grain(R, rng, ts, 0.1)[..., None]
    slat = np.mod(R.v * 14.0, 1.0) < 0.3
    img[slat] *= 0.45
    return img


def _pat_wood(R, rng, ts, color, dark):
    """Wood grain: along the part on the side surface, across each cap."""
    warp = _noise(rng, ts, (3, 8))
    freq = rng.uniform(10.0, 22.0)
    grain = 0.5 + 0.5 * np.sin(2 * math.pi * (R.su * freq + 1.5 * warp))
    flat = 0.5 + 0.5 * np.sin(2 * math.pi * (R.cu * freq * 0.5 + 0.08 * np.sin(3 * R.cv) + 1.2 * warp))
    t = np.where(R.side, grain, flat) ** 3
    img = _mix(_col(color)[0, 0], _col(dark)[0, 0], 0.75 * t)
    return img * _grain(R, rng, ts, 0.05)[..., None]


def _pat_fabric(R, rng, ts, color, accent, kind):
    """Upholstery: woven texture, optionally plaid or quilted."""
    f = 48.0
    weave = 0.5 + 0.5 * np.sin(2 * math.pi * R.u * f) * np.sin(2 * math.pi * R.v * f)
    img = _col(color) * (0.82 + 0.3 * weave)[..., None] * _grain(R, rng, ts, 0.08)[..., None]
    acc = _col(accent)[0, 0]
    if kind == "plaid":
        m = (np.mod(R.u * 6, 1.0) < 0.15) | (np.mod(R.v * 6, 1.0) < 0.15)
        img[m] = 0.5 * img[m] + 0.5 * acc
    elif kind == "quilted":
        d = np.abs(np.mod(R.u * 5 + R.v * 5, 1.0) - 0.5) < 0.03
        d |= np.abs(np.mod(R.u * 5 - R.v * 5, 1.0) - 0.5) < 0.03
        img[d] *= 0.55
    return img


def _pat_metal(R, rng, ts, color, bands):
    """Brushed metal: streaks along u, soft highlight bands."""
    streak = _noise(rng, ts, (64, 3))
    img = _col(color) * (0.85 + 0.25 * streak)[..., None]
    hl = 0.5 + 0.5 * np.cos(2 * math.pi * R.u * bands)
    return img * (0.85 + 0.25 * hl)[..., None]


def _pat_plastic(R, rng, ts, color):
    """Moulded plastic: flat colour with a fine dot texture and speckle."""
    dots = (np.hypot(np.mod(R.u * 20, 1.0) - 0.5, np.mod(R.v * 20, 1.0) - 0.5) < 0.25).astype(float)
    return _col(color) * (0.8 + 0.25 * dots)[..., None] * _grain(R, rng, ts, 0.06)[..., None]


def _pat_checker(R, rng, ts, color, other, n):
    """Checkerboard of two colours."""
    c = ((np.floor(R.u * n) + np.floor(R.v * n)) % 2).astype(float)
    return _mix(_col(color)[0, 0], _col(other)[0, 0], c) * _grain(R, rng, ts, 0.04)[..., None]


def _pat_livery(R, rng, ts, base, accent, belly, style, nose):
    """Fuselage livery (side: u around from the belly, v nose -> tail): cheat line, windows."""
    img = _col(base) * _grain(R, rng, ts, 0.03)[..., None]
    su, sv = R.su, R.sv
    bel = R.side & ((su < 0.16) | (su > 0.84))
    img[bel] = _col(belly)[0, 0]
    acc = _col(accent)[0, 0]
    if style in ("line", "double"):
        m = R.side & ((np.abs(su - 0.235) < 0.018) | (np.abs(su - 0.765) < 0.018)) & (sv > 0.08)
        img[m] = acc
    if style == "double":
        m = R.side & ((np.abs(su - 0.19) < 0.008) | (np.abs(su - 0.81) < 0.008)) & (sv > 0.08)
        img[m] = acc * 0.6
    if style == "tail":
        m = R.side & (sv > 0.62 + 0.3 * np.abs(su - 0.5))
        img[m] = acc
    win = R.side & ((np.abs(su - 0.29) < 0.01) | (np.abs(su - 0.71) < 0.01))
    win &= (sv > 0.16) & (sv < 0.78) & (np.mod(sv * 70.0, 1.0) < 0.55)
    img[win] = np.array([0.08, 0.09, 0.12])
    cockpit = R.side & (sv > 0.04) & (sv < 0.085) & (np.abs(su - 0.5) > 0.04) & (np.abs(su - 0.5) < 0.2)
    img[cockpit] = np.array([0.05, 0.06, 0.08])
    img[R.side & (sv < 0.035)] = _col(nose)[0, 0]
    img[R.cap1] = _col(belly)[0, 0] * 0.7
    return img


def _pat_wing(R, rng, ts, base, accent):
    """Wing: panel lines on a grey/base skin, accent band at the tip (v along span)."""
    img = _col(base) * _grain(R, rng, ts, 0.04)[..., None]
    lines = (np.abs(np.mod(R.su * 8.0, 1.0) - 0.5) > 0.47) | (np.abs(np.mod(R.sv * 6.0, 1.0) - 0.5) > 0.48)
    img[R.side & lines] *= 0.72
    tip = R.side & (R.sv > 0.9)
    img[tip] = _col(accent)[0, 0]
    return img


def _pat_tail(R, rng, ts, base, accent, logo):
    """Tail livery: accent colour with a logo disc on both sides and a diagonal band."""
    img = _col(accent) * _grain(R, rng, ts, 0.04)[..., None]
    band = R.side & (np.abs(np.mod(R.sv - 0.8 * R.su, 0.5) - 0.25) < 0.04)
    img[band] = _col(base)[0, 0]
    for cu in (0.25, 0.75):
        disc = R.side & (np.hypot(R.su - cu, (R.sv - 0.55) * 0.48) < 0.07)
        img[disc] = _col(logo)[0, 0]
    return img


# --------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------

_CAR_PAINTS = (
    ((0.93, 0.93, 0.92), 0.18), ((0.06, 0.06, 0.07), 0.14), ((0.70, 0.71, 0.73), 0.14),
    ((0.38, 0.39, 0.41), 0.10), ((0.62, 0.05, 0.06), 0.09), ((0.08, 0.20, 0.52), 0.09),
    ((0.10, 0.28, 0.18), 0.04), ((0.85, 0.65, 0.08), 0.04), ((0.85, 0.35, 0.05), 0.04),
)
_WOODS = ((0.76, 0.60, 0.42), (0.36, 0.22, 0.13), (0.55, 0.27, 0.16), (0.86, 0.74, 0.55),
          (0.18, 0.13, 0.10), (0.62, 0.45, 0.28))


def _car_paint(rng) -> tuple[float, float, float]:
    weights = np.array([w for _, w in _CAR_PAINTS])
    if rng.random() < 1.0 - weights.sum():
        return _hsv(rng.random(), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.85))
    k = int(rng.choice(len(_CAR_PAINTS), p=weights / weights.sum()))
    return _jitter(rng, _CAR_PAINTS[k][0], 0.08)


def _random_bright(rng) -> tuple[float, float, float]:
    return _hsv(rng.random(), rng.uniform(0.55, 0.95), rng.uniform(0.45, 0.95))


def _seed(rng) -> int:
    return int(rng.integers(0, 2**63 - 1))


# --------------------------------------------------------------------------
# Cars
# --------------------------------------------------------------------------

# Per style: ranges (lo, hi) in metres or fractions of the length from the front.
_CAR_STYLES = {
    "sedan": dict(L=(4.3, 5.1), W=(1.70, 1.90), clear=(0.13, 0.19), h=(0.55, 0.70), ch=(0.38, 0.48),
                  s0=(0.28, 0.36), ws=(0.12, 0.18), roof=(0.18, 0.28), rear=(0.10, 0.16),
                  nose=(0.50, 0.70), tail=(0.85, 1.0), wr=(0.30, 0.36), p=(2.8, 4.0)),
    "hatchback": dict(L=(3.6, 4.4), W=(1.60, 1.80), clear=(0.13, 0.18), h=(0.55, 0.70), ch=(0.42, 0.52),
                      s0=(0.25, 0.33), ws=(0.12, 0.18), roof=(0.30, 0.40), rear=(0.06, 0.12),
                      nose=(0.50, 0.70), tail=(0.95, 1.0), wr=(0.28, 0.34), p=(2.8, 4.0)),
    "wagon": dict(L=(4.4, 5.0), W=(1.70, 1.90), clear=(0.13, 0.19), h=(0.55, 0.70), ch=(0.42, 0.50),
                  s0=(0.28, 0.34), ws=(0.12, 0.16), roof=(0.42, 0.52), rear=(0.03, 0.08),
                  nose=(0.50, 0.70), tail=(0.95, 1.0), wr=(0.30, 0.36), p=(3.0, 4.5)),
    "suv": dict(L=(4.2, 5.0), W=(1.80, 2.00), clear=(0.20, 0.30), h=(0.65, 0.85), ch=(0.50, 0.65),
                s0=(0.27, 0.33), ws=(0.08, 0.14), roof=(0.45, 0.55), rear=(0.02, 0.06),
                nose=(0.65, 0.85), tail=(0.95, 1.0), wr=(0.36, 0.44), p=(3.5, 6.0)),
    "coupe": dict(L=(4.0, 4.7), W=(1.75, 1.95), clear=(0.10, 0.14), h=(0.48, 0.60), ch=(0.32, 0.40),
                  s0=(0.32, 0.40), ws=(0.16, 0.22), roof=(0.10, 0.18), rear=(0.16, 0.26),
                  nose=(0.40, 0.60), tail=(0.85, 1.0), wr=(0.30, 0.35), p=(2.5, 3.5)),
    "van": dict(L=(4.4, 5.3), W=(1.80, 2.00), clear=(0.15, 0.20), h=(0.50, 0.65), ch=(0.85, 1.10),
                s0=(0.08, 0.16), ws=(0.06, 0.12), roof=(0.66, 0.76), rear=(0.01, 0.04),
                nose=(0.60, 0.80), tail=(0.95, 1.0), wr=(0.32, 0.38), p=(4.0, 7.0)),
    "pickup": dict(L=(4.8, 5.6), W=(1.80, 2.00), clear=(0.22, 0.32), h=(0.70, 0.85), ch=(0.50, 0.60),
                   s0=(0.27, 0.32), ws=(0.08, 0.12), roof=(0.12, 0.18), rear=(0.01, 0.03),
                   nose=(0.70, 0.85), tail=(0.95, 1.0), wr=(0.36, 0.42), p=(4.0, 6.0)),
}
_CAR_STYLE_P = {"sedan": 0.24, "hatchback": 0.16, "wagon": 0.1, "suv": 0.18, "coupe": 0.12,
                "van": 0.08, "pickup": 0.12}


def _build_car(rng) -> tuple[list[Part], dict]:
    """Car: body loft, cabin (tapered, sloped), 4 wheels, lamps, optional grille/spoiler/rack/bed."""
    styles = list(_CAR_STYLE_P)
    style = styles[int(rng.choice(len(styles), p=np.array([_CAR_STYLE_P[s] for s in styles])))]
    spec = _CAR_STYLES[style]

    def U(key):
        lo, hi = spec[key]
        return float(rng.uniform(lo, hi))

    L, W, c, h, ch = U("L"), U("W"), U("clear"), U("h"), U("ch")
    s0 = U("s0")
    s1 = s0 + U("ws")
    s2 = min(s1 + U("roof"), 0.93)
    s3 = min(s2 + U("rear"), 0.955)
    nose_h, tail_h = U("nose"), U("tail")
    wr = U("wr")
    ww = float(rng.uniform(0.18, 0.32))
    power = U("p")
    tumble = float(rng.uniform(0.0, 0.08))
    wheelbase = L * float(rng.uniform(0.56, 0.65))
    front_overhang = (L - wheelbase) * float(rng.uniform(0.42, 0.55))
    paint = _car_paint(rng)
    accent = _random_bright(rng) if rng.random() < 0.5 else _jitter(rng, (0.95, 0.95, 0.95))
    stripe = ("none", "racing", "side")[int(rng.choice(3, p=[0.65, 0.15, 0.2]))]

    parts: list[Part] = []
    # Body: rounded cross-sections lofted nose (-Z) to tail (+Z).
    hood_mid = nose_h + 0.08 + (1.0 - nose_h - 0.08) * float(rng.uniform(0.55, 0.8))
    st = [(0.0, nose_h, 0.07, 0.86), (0.025, nose_h + 0.08, 0.01, 0.95),
          (0.5 * s0, hood_mid, 0.0, 0.99), (s0, 1.0, 0.0, 1.0)]
    if s3 < 0.95:
        st.append((s3, 1.0, 0.0, 1.0))
    st += [(0.975, tail_h, 0.01, 0.97), (1.0, tail_h - 0.05, 0.08, 0.9)]
    rings = []
    for s, top, bot, wsc in st:
        y0, y1 = c + bot, c + h * top
        rings.append(_ring_superellipse([0.0, 0.5 * (y0 + y1), -L / 2 + s * L], _X, _Y,
                                        0.5 * W * wsc, 0.5 * (y1 - y0), 16, power, taper_top=tumble))
    parts.append(_part("body", "paint", _loft(rings)))
    body_top_s = np.array([x[0] for x in st])
    body_top_y = np.array([c + h * x[1] for x in st])

    def body_top(z):
        return float(np.interp((z + L / 2) / L, body_top_s, body_top_y))

    # Cabin: rounded plan-view rings lofted upwards, sloped windscreen and rear window.
    belt = c + h
    wb = 0.5 * W * (0.93 - tumble)
    wt = wb * (1.0 - float(rng.uniform(0.1, 0.22)))
    rp = float(rng.uniform(3.0, 6.0))
    zb0, zb1 = -L / 2 + s0 * L, -L / 2 + s3 * L
    zt0, zt1 = -L / 2 + s1 * L, -L / 2 + s2 * L
    cab = []
    for t, shrink in ((0.0, 1.0), (0.85, 1.0), (1.0, 0.96)):
        z0, z1 = zb0 + t * (zt0 - zb0), zb1 + t * (zt1 - zb1)
        a = (wb + t * (wt - wb)) * shrink
        cab.append(_ring_superellipse([0.0, belt - 0.04 + t * (ch + 0.04), 0.5 * (z0 + z1)], _X, _Z,
                                      a, 0.5 * (z1 - z0) * shrink, 16, rp))
    parts.append(_part("cabin", "cabin", _loft(cab)))
    roof_y = belt + ch

    # Wheels: cylinders along X; the lowest vertex of each sits exactly at y = 0.
    z_front = -L / 2 + front_overhang
    z_rear = z_front + wheelbase
    outer = 0.5 * W + float(rng.uniform(-0.03, 0.02))
    k = 0
    for z in (z_front, z_rear):
        for sx in (-1.0, 1.0):
            parts.append(cylinder(f"wheel_{k}", "tire", [sx * (outer - ww), wr, z], [sx * outer, wr, z],
                                  wr, n=24, ref=-_Y))
            k += 1

    # Lamps on the nose and tail.
    hl_w, hl_h = float(rng.uniform(0.18, 0.34)), float(rng.uniform(0.07, 0.14))
    hl_x = min(0.5 * W * float(rng.uniform(0.55, 0.72)), 0.5 * W * 0.84 - hl_w / 2)
    hl_y = c + h * nose_h * float(rng.uniform(0.62, 0.8))
    tl_w, tl_h = float(rng.uniform(0.15, 0.35)), float(rng.uniform(0.06, 0.14))
    tl_x = min(0.5 * W * float(rng.uniform(0.6, 0.75)), 0.5 * W * 0.84 - tl_w / 2)
    tl_y = c + h * tail_h * float(rng.uniform(0.7, 0.85))
    for i, sx in enumerate((-1.0, 1.0)):
        parts.append(box(f"headlight_{i}", "headlight", [sx * hl_x, hl_y, -L / 2 + 0.02],
                         [hl_w, hl_h, 0.07]))
    for i, sx in enumerate((-1.0, 1.0)):
        parts.append(box(f"taillight_{i}", "taillight", [sx * tl_x, tl_y, L / 2 - 0.02],
                         [tl_w, tl_h, 0.07]))
    if rng.random() < 0.6:
        gw = 2 * hl_x - hl_w - 0.06
        if gw > 0.2:
            parts.append(box("grille", "trim", [0.0, hl_y - 0.02, -L / 2 + 0.02],
                             [gw, hl_h * float(rng.uniform(1.0, 1.8)), 0.06]))

    # Optional extras.
    if style in ("sedan", "coupe") and rng.random() < 0.35:
        zs = L / 2 - float(rng.uniform(0.12, 0.22))
        ys = body_top(zs)
        hp = float(rng.uniform(0.07, 0.18))
        px = 0.5 * W * float(rng.uniform(0.45, 0.65))
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(beam(f"spoiler_post_{i}", "trim", [sx * px, ys - 0.03, zs],
                              [sx * px, ys + hp, zs], 0.035, 0.09, _X))
        tilt = math.radians(float(rng.uniform(-12.0, 4.0)))
        wing_dir = np.array([0.0, math.sin(tilt), math.cos(tilt)])
        parts.append(beam("spoiler_wing", "paint" if rng.random() < 0.5 else "trim",
                          [-0.5 * W * 0.85, ys + hp + 0.015, zs], [0.5 * W * 0.85, ys + hp + 0.015, zs],
                          float(rng.uniform(0.14, 0.26)), 0.03, wing_dir))
    if style in ("suv", "wagon", "van", "hatchback") and rng.random() < 0.4:
        rx = wt * 0.78
        za, zc = zt0 + 0.1, zt1 - 0.1
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(box(f"roof_rail_{i}", "trim", [sx * rx, roof_y + 0.02, 0.5 * (za + zc)],
                             [0.04, 0.05, zc - za]))
        nbar = int(rng.integers(2, 4))
        for i in range(nbar):
            zb = za + (zc - za) * (i + 0.5) / nbar
            parts.append(box(f"roof_bar_{i}", "trim", [0.0, roof_y + 0.055, zb], [2 * rx + 0.06, 0.025, 0.05]))
    if style == "pickup":
        hb = float(rng.uniform(0.22, 0.38))
        z0, z1 = zb1 + 0.06, L / 2 - 0.03
        wx = 0.5 * W * 0.95 - 0.03
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(box(f"bed_side_{i}", "paint", [sx * wx, belt + hb / 2 - 0.03, 0.5 * (z0 + z1)],
                             [0.05, hb + 0.06, z1 - z0]))
        parts.append(box("bed_tailgate", "paint", [0.0, belt + hb / 2 - 0.03, z1 - 0.025],
                         [2 * wx, hb + 0.06, 0.05]))
        parts.append(box("bed_front", "paint", [0.0, belt + hb / 2 - 0.03, z0 + 0.025],
                         [2 * wx, hb + 0.06, 0.05]))

    seams = sorted(float(x) for x in (s0 + 0.5 * (s3 - s0) * rng.uniform(0.2, 0.5),
                                      s0 + (s3 - s0) * rng.uniform(0.5, 0.8)))
    glass = _jitter(rng, (0.10, 0.13, 0.17), 0.3)
    rim = _jitter(rng, ((0.78, 0.79, 0.8), (0.12, 0.12, 0.13), (0.55, 0.45, 0.25))[int(rng.integers(3))], 0.05)
    materials = {
        "paint": _painter(_pat_paint, seed=_seed(rng), color=paint, accent=accent, stripe=stripe, seams=seams),
        "cabin": _painter(_pat_cabin, seed=_seed(rng), paint=paint, glass=glass,
                          pillars=(0.09, 0.41, 0.59, 0.91) + ((0.25, 0.75) if rng.random() < 0.7 else ()),
                          sunroof=bool(rng.random() < 0.3)),
        "tire": _painter(_pat_tire, seed=_seed(rng), rim=rim, spokes=int(rng.integers(4, 11)),
                         rim_r=float(rng.uniform(0.55, 0.75))),
        "headlight": _painter(_pat_light, seed=_seed(rng), color=_jitter(rng, (0.95, 0.93, 0.8), 0.05)),
        "taillight": _painter(_pat_light, seed=_seed(rng), color=_jitter(rng, (0.75, 0.05, 0.05), 0.1)),
        "trim": _painter(_pat_trim, seed=_seed(rng), color=_jitter(rng, (0.12, 0.12, 0.13), 0.2)),
    }
    return parts, materials


# --------------------------------------------------------------------------
# Chairs
# --------------------------------------------------------------------------

def _chair_materials(rng, frame_kind: str, seat_kind: str) -> dict:
    """Painters for the chair's frame, seat, cushion and base materials."""
    wood = _jitter(rng, _WOODS[int(rng.integers(len(_WOODS)))], 0.08)
    dark = tuple(0.55 * x for x in wood)
    metal = _jitter(rng, ((0.78, 0.79, 0.81), (0.12, 0.12, 0.13), (0.55, 0.42, 0.25),
                          (0.9, 0.9, 0.88))[int(rng.integers(4))], 0.05)
    fabric = _hsv(rng.random(), rng.uniform(0.15, 0.75), rng.uniform(0.25, 0.85))
    accent = _hsv(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.9))
    if rng.random() < 0.6:
        plastic = _random_bright(rng)
    else:
        plastic = _jitter(rng, ((0.92,) * 3, (0.1,) * 3)[int(rng.integers(2))])

    def make(kind):
        if kind == "wood":
            return _painter(_pat_wood, seed=_seed(rng), color=wood, dark=dark)
        if kind == "metal":
            return _painter(_pat_metal, seed=_seed(rng), color=metal, bands=int(rng.integers(2, 6)))
        if kind == "plastic":
            return _painter(_pat_plastic, seed=_seed(rng), color=plastic)
        if kind == "checker":
            return _painter(_pat_checker, seed=_seed(rng), color=fabric, other=accent, n=int(rng.integers(4, 12)))
        fk = ("weave", "plaid", "quilted")[int(rng.integers(3))]
        return _painter(_pat_fabric, seed=_seed(rng), color=fabric, accent=accent, kind=fk)

    return {"frame": make(frame_kind), "seat": make(seat_kind), "cushion": make("fabric"),
            "base": make("metal" if rng.random() < 0.6 else "plastic")}


def _leg(name, material, top, foot, thick, taper, round_) -> Part:
    if round_:
        return cylinder(name, material, foot, top, 0.5 * thick * taper, 0.5 * thick, n=16, ref=_Z)
    return beam(name, material, foot, top, thick * taper, thick * taper, _X, w1=thick, d1=thick)


def _build_chair(rng) -> tuple[list[Part], dict]:
    """Chair: seat, back (solid/slatted/ladder/spindles), 4 legs, pedestal or sled base, arms, stretchers."""
    base_kind = ("four_legs", "pedestal", "sled")[int(rng.choice(3, p=[0.68, 0.16, 0.16]))]
    if base_kind == "pedestal":
        back_kind = "solid" if rng.random() < 0.85 else "vertical_slats"
    else:
        back_kind = ("solid", "vertical_slats", "horizontal_slats", "spindles")[
            int(rng.choice(4, p=[0.34, 0.28, 0.22, 0.16]))]
    sw = float(rng.uniform(0.38, 0.62))
    sd = float(rng.uniform(0.38, 0.58))
    sh = float(rng.uniform(0.38, 0.52))
    st = float(rng.uniform(0.02, 0.07)) if base_kind != "pedestal" else float(rng.uniform(0.05, 0.1))
    bh = float(rng.uniform(0.28, 0.62))
    recline = math.radians(float(rng.uniform(0.0, 18.0)))
    frame_kind = ("wood", "metal", "plastic")[int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
    if base_kind == "pedestal":
        frame_kind = "plastic" if rng.random() < 0.5 else "metal"
    seat_kind = (frame_kind, "fabric", "checker")[int(rng.choice(3, p=[0.45, 0.45, 0.1]))]
    round_legs = bool(rng.random() < 0.5) or frame_kind == "metal"
    lt = float(rng.uniform(0.022, 0.05)) if frame_kind != "metal" else float(rng.uniform(0.016, 0.03))
    taper = float(rng.uniform(0.55, 1.0)) if rng.random() < 0.5 else 1.0
    inset = float(rng.uniform(0.0, 0.05))
    parts: list[Part] = []

    # Seat (flat box or rounded slab) and optional cushion. ``corner`` pulls legs and
    # back posts inwards so they stay under a rounded seat's corners.
    if rng.random() < 0.4 or base_kind == "pedestal":
        power = float(rng.uniform(3.0, 8.0))
        parts.append(beam("seat", "seat", [0, sh - st, 0], [0, sh, 0], sw, sd, _X, power=power, n=20))
        corner = 0.95 * 2.0 ** (-1.0 / power)
    else:
        parts.append(box("seat", "seat", [0, sh - st / 2, 0], [sw, st, sd]))
        corner = 1.0
    seat_top = sh
    if rng.random() < 0.3 and seat_kind != "fabric":
        ct = float(rng.uniform(0.03, 0.07))
        parts.append(beam("seat_cushion", "cushion", [0, sh - 0.005, 0], [0, sh + ct, 0],
                          sw * 0.94, sd * 0.94, _X, w1=sw * 0.9, d1=sd * 0.9, power=5.0, n=20))
        seat_top = sh + ct

    # Legs / base.
    hx, hz = (sw / 2 - inset - lt / 2) * corner, (sd / 2 - inset - lt / 2) * corner
    legs: list[tuple[np.ndarray, np.ndarray]] = []
    if base_kind == "four_legs":
        splay = math.tan(math.radians(float(rng.uniform(0.0, 10.0)))) if rng.random() < 0.4 else 0.0
        leg_h = sh - st + 0.01
        for i, (sx, sz) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1))):
            top = np.array([sx * hx, leg_h, sz * hz])
            foot = np.array([sx * (hx + splay * leg_h), 0.0, sz * (hz + splay * leg_h)])
            legs.append((foot, top))
            parts.append(_leg(f"leg_{i}", "frame", top, foot, lt, taper, round_legs))
        if rng.random() < 0.5:
            kind = ("box", "H", "sides")[int(rng.integers(3))]
            ys = float(rng.uniform(0.08, 0.25))
            sth = 0.6 * lt

            def at(i):
                foot, top = legs[i]
                return foot + (top - foot) * (ys / leg_h)

            pairs = [(0, 2), (1, 3)]
            if kind == "box":
                pairs += [(0, 1), (2, 3)]
            for k, (a, b) in enumerate(pairs):
                parts.append(_leg(f"stretcher_{k}", "frame", at(a), at(b), sth, 1.0, round_legs))
            if kind == "H":
                parts.append(_leg(f"stretcher_{len(pairs)}", "frame", 0.5 * (at(0) + at(2)),
                                  0.5 * (at(1) + at(3)), sth, 1.0, round_legs))
    elif base_kind == "sled":
        rt = float(rng.uniform(0.018, 0.035))
        rx = sw / 2 - float(rng.uniform(0.0, 0.04))
        zf, zr = -sd / 2 - float(rng.uniform(0.0, 0.06)), sd / 2 + float(rng.uniform(-0.04, 0.04))
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(_leg(f"runner_{i}", "frame", [sx * rx, rt / 2, zf], [sx * rx, rt / 2, zr], rt, 1.0, True))
        for i, (sx, z_foot, z_top) in enumerate(((-1, zf + rt, -hz), (1, zf + rt, -hz),
                                                  (-1, zr - rt, hz), (1, zr - rt, hz))):
            parts.append(_leg(f"leg_{i}", "frame", [sx * hx, sh - st + 0.01, z_top],
                              [sx * rx, rt / 2, z_foot], rt, 1.0, True))
    else:  # pedestal: column, hub, five spokes with casters
        rc = float(rng.uniform(0.022, 0.032))
        hub_y = 2 * rc + float(rng.uniform(0.03, 0.08))
        col_r = float(rng.uniform(0.02, 0.035))
        parts.append(cylinder("base_column", "base", [0, hub_y, 0], [0, sh - st + 0.01, 0], col_r, n=16, ref=_Z))
        parts.append(cylinder("base_hub", "base", [0, hub_y - 0.03, 0], [0, hub_y + 0.03, 0],
                              col_r * 1.8, col_r * 1.5, n=16, ref=_Z))
        nspoke = 5
        ls = float(rng.uniform(0.25, 0.34))
        phase = float(rng.uniform(0.0, 2 * math.pi / nspoke))
        for i in range(nspoke):
            ang = phase + 2 * math.pi * i / nspoke
            d = np.array([math.cos(ang), 0.0, math.sin(ang)])
            tip = d * ls + [0.0, 2 * rc + 0.005, 0.0]
            parts.append(beam(f"base_spoke_{i}", "base", [0, hub_y, 0], tip, 0.045, 0.03,
                              np.cross(_Y, d), w1=0.03, d1=0.025))
            tang = np.cross(_Y, d)
            ctr = tip * [1, 0, 1] + [0.0, rc, 0.0]
            parts.append(cylinder(f"caster_{i}", "base", ctr - tang * 0.011, ctr + tang * 0.011, rc, n=12))

    # Back.
    pt = lt if base_kind != "pedestal" else float(rng.uniform(0.02, 0.04))
    zb = (sd / 2 - inset - pt / 2) * corner
    up = np.array([0.0, math.cos(recline), math.sin(recline)])
    normal = np.array([0.0, -math.sin(recline), math.cos(recline)])
    origin = np.array([0.0, seat_top, zb])

    def back_point(x, t):
        return origin + [x, 0.0, 0.0] + up * (t * bh)

    post_x = (sw / 2 - inset - pt / 2) * corner
    posts = back_kind != "solid" or rng.random() < 0.4
    gap = 0.0
    if back_kind == "solid":
        gap = float(rng.uniform(0.0, 0.12)) if (posts or base_kind == "pedestal") else 0.0
        bt = float(rng.uniform(0.015, 0.05)) if base_kind != "pedestal" else float(rng.uniform(0.04, 0.09))
        bw = sw * float(rng.uniform(0.75, 1.0))
        top_scale = float(rng.uniform(0.8, 1.15))
        p0 = back_point(0, gap / bh) + normal * (bt / 2 - pt / 2)
        p1 = back_point(0, 1.0) + normal * (bt / 2 - pt / 2)
        rounded = base_kind == "pedestal" or rng.random() < 0.3
        parts.append(beam("back_panel", "seat" if seat_kind != frame_kind and rng.random() < 0.7 else "frame",
                          p0, p1, bw, bt, _X, w1=bw * top_scale, power=5.0 if rounded else None, n=20))
        if base_kind == "pedestal":
            parts.append(beam("back_support", "base", [0, sh - st * 0.6, sd / 2 - 0.12],
                              back_point(0, (gap + 0.1) / bh) + normal * bt,
                              0.05, 0.02, _X))
            posts = False
    if posts:  # along the back plane, from the seat's underside to the top of the back
        below = (seat_top - (sh - st)) / up[1]
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(_leg(f"back_post_{i}", "frame", back_point(sx * post_x, 1.0) - up * 0.005,
                              origin + [sx * post_x, 0.0, 0.0] - up * below, pt, 1.0, round_legs))
    span = 2 * post_x - pt
    if back_kind in ("vertical_slats", "spindles"):
        rail_h = float(rng.uniform(0.04, 0.11))
        t_top = 1.0 - rail_h / bh
        parts.append(beam("back_rail_0", "frame", back_point(-post_x, 1.0 - rail_h / (2 * bh)),
                          back_point(post_x, 1.0 - rail_h / (2 * bh)), rail_h, pt * 0.8, up))
        t_bot = 0.0
        if rng.random() < 0.5:
            t_bot = float(rng.uniform(0.1, 0.3))
            parts.append(beam("back_rail_1", "frame", back_point(-post_x, t_bot), back_point(post_x, t_bot),
                              0.035, pt * 0.7, up))
        if back_kind == "vertical_slats":
            n = int(rng.integers(2, 7))
            w = min(float(rng.uniform(0.02, 0.07)), 0.8 * span / n)
            th = float(rng.uniform(0.012, 0.022))
        else:
            n = int(rng.integers(3, 10))
            w = min(float(rng.uniform(0.014, 0.028)), 0.6 * span / n)
        for i in range(n):
            x = -span / 2 + span * (i + 0.5) / n
            a, b = back_point(x, t_bot) - up * 0.01, back_point(x, t_top + 0.01)
            if back_kind == "vertical_slats":
                parts.append(beam(f"back_slat_{i}", "frame", a, b, w, th, _X))
            else:
                parts.append(cylinder(f"back_slat_{i}", "frame", a, b, w / 2, n=10, ref=_X))
    elif back_kind == "horizontal_slats":
        n = int(rng.integers(2, 6))
        rh = min(float(rng.uniform(0.03, 0.09)), 0.6 * bh / n)
        t0 = float(rng.uniform(0.2, 0.45))
        for i in range(n):
            t = t0 + (1.0 - rh / (2 * bh) - t0) * (i / (n - 1) if n > 1 else 1.0)
            parts.append(beam(f"back_rail_{i}", "frame", back_point(-post_x, t), back_point(post_x, t),
                              rh, pt * 0.7, up))

    # Armrests.
    if rng.random() < (0.5 if base_kind == "pedestal" else 0.3):
        ha = float(rng.uniform(0.16, 0.27))
        aw, at = float(rng.uniform(0.035, 0.07)), float(rng.uniform(0.02, 0.04))
        ax = sw / 2 + (0.02 if base_kind == "pedestal" else -aw / 2)
        zf = -sd / 2 + float(rng.uniform(0.04, 0.12))
        zback = zb + ha * math.tan(recline)
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(_leg(f"arm_support_{i}", "frame" if base_kind != "pedestal" else "base",
                              [sx * ax, seat_top + ha, zf + 0.02], [sx * ax, sh - st / 2, zf + 0.02],
                              min(aw, 0.04), 1.0, round_legs and base_kind != "pedestal"))
            parts.append(beam(f"arm_{i}", "frame" if base_kind != "pedestal" else "base",
                              [sx * ax, seat_top + ha + at / 2, zf - 0.04], [sx * ax, seat_top + ha + at / 2, zback],
                              aw, at, _X))

    return parts, _chair_materials(rng, frame_kind, seat_kind)


# --------------------------------------------------------------------------
# Airplanes
# --------------------------------------------------------------------------

_PLANE_TYPES = {  # p, span/L, sweep deg, taper, root chord/L, wing LE position, wing height (x R)
    "airliner": dict(p=0.45, span=(1.02, 1.3), sweep=(22, 38), taper=(0.2, 0.4), cr=(0.14, 0.22),
                     pos=(0.34, 0.44), height=(-0.6, -0.35), engines=("wing2", "wing4"), ep=(0.72, 0.28)),
    "bizjet": dict(p=0.2, span=(1.02, 1.25), sweep=(15, 32), taper=(0.3, 0.5), cr=(0.12, 0.18),
                   pos=(0.40, 0.50), height=(-0.6, -0.4), engines=("rear2",), ep=(1.0,)),
    "prop": dict(p=0.2, span=(1.1, 1.5), sweep=(0, 8), taper=(0.45, 1.0), cr=(0.12, 0.18),
                 pos=(0.25, 0.36), height=(-0.6, 0.75), engines=("nose", "wing2prop"), ep=(0.6, 0.4)),
    "cargo": dict(p=0.15, span=(1.05, 1.35), sweep=(0, 18), taper=(0.35, 0.6), cr=(0.12, 0.17),
                  pos=(0.33, 0.42), height=(0.7, 0.8), engines=("wing4", "wing4prop", "wing2"),
                  ep=(0.4, 0.4, 0.2)),
}


def _propeller(prefix, material, centre, radius, blades, chord, rng, hub_r) -> list[Part]:
    """Spinner cone (apex towards -Z) plus ``blades`` thin tapered blades in the XY plane."""
    centre = np.asarray(centre, float)
    ls = hub_r * float(rng.uniform(1.5, 2.5))
    rings = [_ring_superellipse(centre + [0, 0, -ls * f], _X, _Y, hub_r * r, hub_r * r, 12)
             for f, r in ((0.6, 0.7), (0.3, 0.95), (0.0, 1.0))]
    out = [_part(f"{prefix}spinner", material, _loft(rings, start_apex=centre + [0, 0, -ls]))]
    phase = float(rng.uniform(0, 2 * math.pi))
    pitch = math.radians(float(rng.uniform(15, 35)))
    for b in range(blades):
        ang = phase + 2 * math.pi * b / blades
        d = np.array([math.cos(ang), math.sin(ang), 0.0])
        tang = np.cross(_Z, d)
        wdir = math.cos(pitch) * tang + math.sin(pitch) * _Z
        c0 = centre + [0, 0, -0.4 * ls]
        out.append(beam(f"{prefix}blade_{b}", material, c0 + d * hub_r * 0.5, c0 + d * radius,
                        chord, chord * 0.15, wdir, w1=chord * 0.5, d1=chord * 0.08))
    return out


def _build_airplane(rng) -> tuple[list[Part], dict]:
    """Airplane: fuselage, swept/tapered wings, h-tail, fin, engines (wing/rear/propellers)."""
    types = list(_PLANE_TYPES)
    kind = types[int(rng.choice(len(types), p=np.array([_PLANE_TYPES[t]["p"] for t in types])))]
    spec = _PLANE_TYPES[kind]

    def U(key):
        lo, hi = spec[key]
        return float(rng.uniform(lo, hi))

    L = 1.0
    R = L * float(rng.uniform(0.035, 0.075))
    hr = float(rng.uniform(1.0, 1.15))                    # cross-section height / width
    nf = float(rng.uniform(0.07, 0.15)) if kind != "prop" else float(rng.uniform(0.05, 0.09))
    tf = float(rng.uniform(0.2, 0.32))
    q = float(rng.uniform(0.35, 0.6))                     # nose bluntness
    droop = float(rng.uniform(-0.3, 0.05)) * R
    upsweep = float(rng.uniform(0.3, 0.8)) * R
    r_tail = float(rng.uniform(0.1, 0.25))

    def profile(s):
        """Fuselage radius and centre height at fraction s (0 nose .. 1 tail)."""
        if s < nf:
            w = 1.0 - s / nf
            return R * (1.0 - w * w) ** q, droop * w * w
        if s <= 1.0 - tf:
            return R, 0.0
        w = (s - (1.0 - tf)) / tf
        return R * (1.0 - (1.0 - r_tail) * w ** 1.3), upsweep * w ** 1.5

    stations = list(nf * (1.0 - np.cos(0.5 * math.pi * np.arange(1, 9) / 8)))
    stations += [0.3, 0.5, 1.0 - tf]
    stations += list(1.0 - tf + tf * np.arange(1, 7) / 6)
    rings = []
    for s in stations:
        r, cy = profile(s)
        rings.append(_ring_superellipse([0.0, cy, -L / 2 + s * L], _X, _Y, r, r * hr, 20))
    parts = [_part("fuselage", "fuselage", _loft(rings, start_apex=[0.0, droop, -L / 2]))]

    # Wing parameters (the span is fixed last, once the fore-aft extent is known).
    semi = 0.5 * L * U("span")
    sweep = math.radians(U("sweep"))
    taper = U("taper")
    cr = L * U("cr")
    ct = cr * taper
    z_root = -L / 2 + L * U("pos")
    h_frac = U("height")
    y_root = h_frac * R * hr
    dihedral = math.radians(float(rng.uniform(2.0, 7.0)) if h_frac < 0.3 else float(rng.uniform(-3.0, 1.0)))
    tc_root, tc_tip = float(rng.uniform(0.1, 0.15)), float(rng.uniform(0.08, 0.11))
    crank = kind == "airliner" and rng.random() < 0.6
    layout = spec["engines"][int(rng.choice(len(spec["engines"]), p=np.array(spec["ep"])))]

    # Vertical fin on the tail cone.
    cf = L * float(rng.uniform(0.12, 0.22))
    hf = L * (float(rng.uniform(0.1, 0.19)) if kind != "prop" else float(rng.uniform(0.08, 0.13)))
    fin_sweep = math.radians(float(rng.uniform(25.0, 50.0)))
    fin_taper = float(rng.uniform(0.35, 0.75))
    zf = L / 2 - cf - L * float(rng.uniform(0.0, 0.04))
    rf, cyf = profile((zf + cf / 2 + L / 2) / L)
    y_fin = cyf + 0.3 * rf * hr
    fin_tip_le = np.array([0.0, y_fin + hf, zf + hf * math.tan(fin_sweep)])
    parts.append(lifting_surface("vtail", "tail", [[0.0, y_fin, zf], fin_tip_le], [cf, cf * fin_taper],
                                 [0.11, 0.09], _Z, _X))

    # Horizontal tail: conventional on the tail cone or T-tail on top of the fin.
    t_tail = rng.random() < {"airliner": 0.1, "bizjet": 0.65, "prop": 0.25, "cargo": 0.5}[kind]
    semi_h = L * float(rng.uniform(0.14, 0.24))
    ch_root = L * float(rng.uniform(0.07, 0.13))
    sweep_h = math.radians(min(math.degrees(sweep) + float(rng.uniform(0.0, 10.0)), 45.0))
    if t_tail:
        zh = fin_tip_le[2] + 0.1 * cf * fin_taper
        yh = fin_tip_le[1] - 0.01 * L
        ch_root = min(ch_root, 0.8 * cf * fin_taper)
    else:
        zh = L / 2 - ch_root - L * float(rng.uniform(0.0, 0.05))
        rh_, cyh = profile((zh + ch_root / 2 + L / 2) / L)
        yh = cyh + 0.1 * rh_
    dih_h = math.radians(float(rng.uniform(0.0, 8.0)) if not t_tail else float(rng.uniform(-3.0, 2.0)))
    ht_tip = np.array([semi_h, yh + semi_h * math.tan(dih_h), zh + semi_h * math.tan(sweep_h)])
    ht = lifting_surface("htail_right", "tail", [[0.0, yh, zh], ht_tip],
                         [ch_root, ch_root * float(rng.uniform(0.35, 0.7))], [0.1, 0.09], _Z, _Y)
    parts += [_mirror_x(ht, "htail_left"), ht]
    if layout == "nose":
        r0, _ = profile(0.02)
        parts += _propeller("prop_", "prop", [0.0, droop, -L / 2 + 0.01 * L], R * float(rng.uniform(2.0, 3.0)),
                            int(rng.integers(2, 5)), 0.45 * R, rng, max(0.55 * R, r0))

    # Wings: the span always exceeds the fore-aft extent (ShapeNet airplanes: X is the largest
    # extent), and the swept tip's trailing edge stays inside that extent.
    allz = np.concatenate([p.vertices[:, 2] for p in parts])
    z_lo, z_hi = float(allz.min()), float(allz.max())
    semi = max(semi, 0.52 * (z_hi - z_lo))
    max_tip = z_hi - 0.01 * L - ct - z_root
    if semi * math.tan(sweep) > max_tip:
        sweep = math.atan(max(max_tip, 0.0) / semi)

    def wing_le(f):
        x = f * semi
        return np.array([x, y_root + x * math.tan(dihedral), z_root + x * math.tan(sweep)])

    def wing_chord(f):
        return cr + (ct - cr) * f

    if crank:
        fk = float(rng.uniform(0.28, 0.4))
        fs = [0.0, fk, 1.0]
        chords = [1.25 * cr, wing_chord(fk), ct]     # straight leading edge, kinked trailing edge
    else:
        fs = [0.0, 1.0]
        chords = [cr, ct]
    tcs = [tc_root + (tc_tip - tc_root) * f for f in fs]
    right = lifting_surface("wing_right", "wing", [wing_le(f) for f in fs], chords, tcs, _Z, _Y)
    parts += [_mirror_x(right, "wing_left"), right]
    if kind in ("airliner", "bizjet") and rng.random() < 0.55:
        tip = wing_le(1.0)
        wh = ct * float(rng.uniform(0.7, 1.3))
        wl = lifting_surface("winglet_right", "tail", [tip + [-0.002, -0.002, 0.0], tip + [0.0, wh, 0.6 * ct]],
                             [ct, ct * 0.45], [0.09, 0.08], _Z, _X)
        parts += [_mirror_x(wl, "winglet_left"), wl]

    # Engines: nacelles under the wings (with pylons or propellers) or on the rear fuselage.
    nacelle_profile = ((0.0, 0.92), (0.06, 1.0), (0.35, 1.05), (0.75, 0.92), (1.0, 0.6))

    def nacelle(name, x, y, z, re, le):
        rings = [_ring_superellipse([x, y, z - le / 2 + fz * le], _X, _Y, re * rr, re * rr, 16)
                 for fz, rr in nacelle_profile]
        return _part(name, "engine", _loft(rings))

    if layout.startswith("wing"):
        count = 4 if layout.startswith("wing4") else 2
        prop = layout.endswith("prop")
        re = L * (float(rng.uniform(0.03, 0.045)) if count == 4 else float(rng.uniform(0.04, 0.065)))
        le = L * float(rng.uniform(0.12, 0.2))
        fr = [float(rng.uniform(0.28, 0.38))] + ([float(rng.uniform(0.58, 0.7))] if count == 4 else [])
        xs: list[float] = []
        for f in fr:
            x = max(f * semi, (xs[-1] + 2.6 * re) if xs else R + 1.6 * re)
            xs.append(min(x, 0.85 * semi))
        prop_r = min(xs[0] - R, (xs[1] - xs[0]) / 2 if len(xs) > 1 else 1.0) - 0.008 * L
        k = 0
        for x in xs:
            f = x / semi
            lep = wing_le(f)
            t_loc = wing_chord(f) * (tc_root + (tc_tip - tc_root) * f)
            zc = lep[2] - (0.5 if not prop else 0.3) * le + le / 2
            yc = lep[1] - 0.5 * t_loc - re * (1.15 if not prop else 0.2)
            for sx in (1.0, -1.0):
                parts.append(nacelle(f"engine_{k}", sx * x, yc, zc, re, le))
                if not prop:
                    parts.append(beam(f"pylon_{k}", "wing", [sx * x, yc + 0.6 * re, zc + 0.05 * le],
                                      [sx * x, lep[1] + 0.2 * t_loc, zc + 0.1 * le], 0.6 * le, 0.25 * re, _Z))
                else:
                    parts += _propeller(f"prop_{k}_", "prop", [sx * x, yc, zc - le / 2], max(prop_r, 1.5 * re),
                                        int(rng.integers(3, 5)), 0.5 * re, rng, 0.45 * re)
                k += 1
    elif layout == "rear2":
        re = L * float(rng.uniform(0.03, 0.045))
        le = L * float(rng.uniform(0.12, 0.18))
        s_e = 1.0 - tf * float(rng.uniform(0.75, 0.95))
        r_e, cy_e = profile(s_e)
        ze = -L / 2 + s_e * L
        ye = cy_e + 0.3 * r_e
        xe = r_e + 1.5 * re
        for k, sx in enumerate((1.0, -1.0)):
            parts.append(nacelle(f"engine_{k}", sx * xe, ye, ze, re, le))
            parts.append(beam(f"pylon_{k}", "wing", [0.0, ye, ze + 0.1 * le], [sx * xe, ye, ze + 0.1 * le],
                              0.5 * le, 0.2 * re, _Z))

    base = _jitter(rng, (0.95, 0.95, 0.95), 0.03) if rng.random() < 0.55 else (
        _jitter(rng, (0.78, 0.79, 0.81)) if rng.random() < 0.35 else _random_bright(rng))
    accent = _random_bright(rng)
    belly = _jitter(rng, (0.6, 0.62, 0.66), 0.1) if rng.random() < 0.5 else base
    style = ("line", "double", "tail", "plain")[int(rng.integers(4))]
    wing_col = _jitter(rng, (0.72, 0.73, 0.76), 0.06) if rng.random() < 0.7 else base
    materials = {
        "fuselage": _painter(_pat_livery, seed=_seed(rng), base=base, accent=accent, belly=belly, style=style,
                             nose=_jitter(rng, (0.2, 0.2, 0.22)) if rng.random() < 0.5 else base),
        "wing": _painter(_pat_wing, seed=_seed(rng), base=wing_col, accent=accent),
        "tail": _painter(_pat_tail, seed=_seed(rng), base=base, accent=accent,
                         logo=_random_bright(rng) if rng.random() < 0.5 else base),
        "engine": _painter(_pat_metal, seed=_seed(rng), color=accent if rng.random() < 0.3 else wing_col,
                           bands=int(rng.integers(2, 5))),
        "prop": _painter(_pat_metal, seed=_seed(rng), color=_jitter(rng, (0.15, 0.15, 0.16), 0.2), bands=3),
    }
    return parts, materials
