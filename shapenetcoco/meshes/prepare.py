"""Make a mesh ready for the Blender worker: check the input file, read it, write the
canonical OBJ + MTL Blender imports, compute its NOCS transform; write procedural models.

The NOCS transform (docs/design.md, "NOCS transform"): ``nocs = (p - centre) / diagonal + 0.5``
with ``centre`` and ``diagonal`` of the tight axis-aligned bounding box of the
vertices used by faces, in the file's own axes; a ``--meshes`` file with other axes
(``--up``/``--front``) is first rotated into ShapeNet's frame (+Y up, front -Z), so that
cameras, NOCS and everything downstream treat it as a ShapeNet model.

Blender never reads a user's mesh, MTL or texture path: every non-procedural input (OBJ,
PLY, GLB/GLTF, OFF, STL) is parsed here (``meshes/canonical.py``, ``meshes/mtl.py``; trimesh for all but
OBJ: ``meshes/convert.py``) and written again into ``work/mesh/`` as ``model.obj`` +
``model.mtl`` with checked copies of its textures (``meshes/textures.py``). The NOCS transform
comes from the same parsed vertices and faces, so it is the transform of what is rendered.
The input itself must be a regular file (a symlink to one is followed) of at most
``convert.MAX_MESH_BYTES``; anything else is a :class:`MeshError` saying what it is.
"""

from __future__ import annotations

import errno
import os
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError
from . import convert, mtl, canonical
from ..sources.items import MeshItem, shown_path, utf8_name
from .textures import Rejected, TextureStage, describe_mode


class MeshError(UserError, ValueError):
    """A mesh that cannot be rendered; the message says why."""


@dataclass(frozen=True)
class PreparedMesh:
    obj_path: Path          # OBJ file the worker imports
    centre: np.ndarray      # (3,) float64 bounding-box centre, file units
    diagonal: float         # bounding-box diagonal, file units
    faces: int
    vertices: int
    warnings: tuple[str, ...] = ()  # textures dropped and why


def nocs_transform(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre (3,), diagonal) of the tight bounding box of the face vertices (n, 3)."""
    used = vertices[np.unique(faces)] if len(faces) else vertices
    lo, hi = used.min(axis=0), used.max(axis=0)
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo))


SHAPENET_FRAME = ("y", "-z")  # ShapeNet v2: +Y up, the front faces -Z (cameras.spherical_eye's azimuth 0)


def _axis(name: str) -> np.ndarray:
    """The unit vector of an axis name: "x", "+y", "-z", ..."""
    name = name.strip().lower()
    sign = -1.0 if name.startswith("-") else 1.0
    vector = np.zeros(3)
    vector["xyz".index(name.lstrip("+-"))] = sign
    return vector


def frame_rotation(up: str, front: str) -> np.ndarray:
    """(3, 3) rotation taking a file whose ``up`` axis is up and whose front faces ``front`` into
    ShapeNet's frame (+Y up, front -Z): rows ``-(u x f)``, ``u``, ``-f``; a signed permutation with
    determinant +1 (faces keep their winding). ValueError when the two are not perpendicular."""
    u, f = _axis(up), _axis(front)
    if abs(float(u @ f)) > 0.5:
        raise ValueError(f"front {front} is not perpendicular to up {up}")
    return np.stack([-np.cross(u, f), u, -f])


def to_shapenet_frame(points: np.ndarray, up: str, front: str) -> np.ndarray:
    """(n, 3) ``points`` (or normals) of a file with axes ``up``/``front`` in ShapeNet's frame;
    exact (each coordinate is one input coordinate, maybe negated)."""
    R = frame_rotation(up, front)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    axis, sign = np.abs(R).argmax(axis=1), R[np.arange(3), np.abs(R).argmax(axis=1)]
    return points[:, axis] * sign


def read_mesh_file(path: Path) -> bytes:
    """The bytes of the mesh file ``path``; MeshError unless it is a regular file within the limit."""
    limit = convert.MAX_MESH_BYTES
    try:
        st = os.stat(path)
    except FileNotFoundError:
        broken = " (a broken link)" if os.path.islink(path) else ""
        raise MeshError(f"mesh {path} does not exist{broken}") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise MeshError(f"mesh {path} is a symlink loop, not a mesh") from None
        raise MeshError(f"cannot read mesh {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise MeshError(f"mesh {path} {describe_mode(st.st_mode)}, not a mesh")
    if st.st_size > limit:
        raise MeshError(f"mesh {path} is {st.st_size >> 20} MiB, over the {limit >> 20} MiB limit for one file")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise MeshError(f"cannot read mesh {path}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise MeshError(f"mesh {path} is not a regular file, not a mesh")
        # read what the file holds (plus one byte, to see it grow), not a buffer of the whole limit
        data = f.read(min(st.st_size, limit) + 1)
    if len(data) > limit:
        raise MeshError(f"mesh {path} is over the {limit >> 20} MiB limit for one file")
    if len(data) > st.st_size:
        raise MeshError(f"mesh {path} grew while it was read; run again once it is written")
    return data


def read_canon(path: Path, root: Path, out: Path | None) -> tuple[canonical.Canon, list[str]]:
    """Parse the mesh file ``path`` into a triangulated Canon whose textures are staged into
    ``out``, and the warnings and notes on what was dropped or repaired; with ``out`` None,
    the geometry alone (no material, MTL or texture is read), exactly as generate reads it:
    the reader of :func:`read_geometry`."""
    data = read_mesh_file(path)
    stage = TextureStage(root, out) if out is not None else None
    notes: list[str] = []
    if path.suffix.lower() == ".obj":
        try:
            parsed = canonical.parse_obj(data)
        except canonical.ObjParseError as exc:
            if "missing vertices" in str(exc):
                raise MeshError(f"mesh {path} has faces that name missing vertices (truncated file?)") from None
            raise MeshError(f"cannot read mesh {path}: {exc}") from None
        canon = parsed.canon
        if parsed.material_names and stage is not None:
            canon.materials = mtl.obj_materials(path, parsed, stage)
        notes += parsed.notes
    else:
        try:
            canon, notes = convert.load(path, data, stage, root=root)
        except (Rejected, convert.MeshFormatError) as exc:
            raise MeshError(f"cannot read mesh {path}: {exc}") from None
        except IndexError as exc:
            raise MeshError(f"mesh {path} has faces that name missing vertices (truncated file?)") from exc
        except Exception as exc:  # trimesh raises many types on bad files
            text = str(exc).strip() or "the file's data does not match its header"
            raise MeshError(f"cannot read mesh {path}: {type(exc).__name__}: {text}") from exc
    if stage is not None:
        notes += canonical.merge_materials(canon)
    # split here, in the file's own axes, once: generate, verify and every reader get these triangles
    return canon.triangulated(), [*(stage.warnings if stage is not None else []), *notes]


def read_geometry(path: Path, axes: tuple[str, str] | None = None, root: Path | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, triangles (T, 3) int64) of the mesh file ``path`` as generate
    renders it: the same parser, the same checks (:func:`check`, MeshError), the same
    triangles, rotated from the file's ``axes`` (up, front; None: ShapeNet's) into ShapeNet's frame.
    ``root``: the folder the files a mesh names (a glTF's buffers) must lie in, as generate's
    ``--meshes`` DIR bounds them (default: the mesh's own folder)."""
    canon, _ = read_canon(path, Path(root) if root is not None else path.parent, None)
    if axes is not None and tuple(axes) != SHAPENET_FRAME:
        canon.vertices = to_shapenet_frame(canon.vertices, *axes)
    tri, _, _ = check(canon, path)
    return canon.vertices, tri


def check(canon: canonical.Canon, path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(triangles, centre, diagonal) of a renderable Canon; MeshError naming what is wrong."""
    v = canon.vertices
    if len(canon.sizes) == 0:
        raise MeshError(f"mesh {path} has no faces")
    if not np.isfinite(v).all():
        raise MeshError(f"mesh {path} has NaN or infinite vertex coordinates")
    if np.abs(v).max() > 3e38:
        raise MeshError(f"mesh {path} has vertex coordinates beyond single precision (over 3e38)")
    if canon.v.min() < 0 or canon.v.max() >= len(v):
        raise MeshError(f"mesh {path} has faces that name missing vertices (truncated file?)")
    tri = canon.triangles()
    centre, diagonal = nocs_transform(v, tri)
    if not diagonal > 0:
        raise MeshError(f"mesh {path} has a zero-size bounding box (all vertices at one point)")
    areas = np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    if not (areas > 1e-12 * diagonal ** 2).any():
        raise MeshError(f"mesh {path} has only zero-area (degenerate) faces: nothing to render")
    return tri, centre, diagonal


#: Written into every staged mesh folder: the record that lets a later prepare remove it.
MESH_MARK = ".shapenetcoco-staged-mesh"


def fresh_mesh_folder(out: Path) -> Path:
    """An empty folder ``out`` for a staged mesh. One that a former prepare staged (it holds
    :data:`MESH_MARK`) is removed first; anything else in the way is an error, never deleted."""
    if out.is_symlink() or out.exists():
        if out.is_symlink() or not out.is_dir() or not (out / MESH_MARK).is_file():
            raise FileExistsError(f"{out} exists and was not staged by shapenetcoco; move it away "
                                  "or pass another work folder")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MESH_MARK).write_text("a mesh staged by shapenetcoco for Blender; rewritten by each prepare\n")
    return out


def prepare(item: MeshItem, work: Path, source_dir: Path | None) -> PreparedMesh:
    """Validate and stage one instance's mesh.

    Procedural models are written (OBJ+MTL+texture) into ``source_dir``, the
    folder that becomes ``OUT/sources/<synset>/<model_id>/``. Every other mesh is parsed
    and written as the canonical OBJ + MTL (``meshes/canonical.py``) with its checked textures
    into ``work/mesh``, which is what the worker imports.
    """
    if item.procedural is not None:
        from ..sources import procedural

        category, index, seed = item.procedural
        model = procedural.generate(category, index, seed)
        assert source_dir is not None
        obj = procedural.write_obj(model, source_dir)
        centre, diagonal = nocs_transform(model.vertices, model.faces)
        return PreparedMesh(obj, centre, diagonal, len(model.faces), len(model.vertices), ())
    path = Path(item.path)
    if not utf8_name(str(path)):
        raise MeshError(f"mesh {shown_path(str(path))} has a file name that is not UTF-8: rename it (the "
                        "dataset's records name every mesh in UTF-8)")
    out = fresh_mesh_folder(work / "mesh")
    canon, warnings = read_canon(path, Path(item.asset_root or path.parent), out)
    file_vertices = canon.vertices  # in the file's own axes (to_shapenet_frame makes a new array)
    if item.orientation is not None and tuple(item.orientation) != SHAPENET_FRAME:
        canon.vertices = to_shapenet_frame(canon.vertices, *item.orientation)
        if len(canon.normals):
            canon.normals = to_shapenet_frame(canon.normals, *item.orientation)
    tri, centre, diagonal = check(canon, path)
    if item.declared_size is not None:
        mismatch = size_mismatch(file_vertices[np.unique(tri)], *item.declared_size)
        warnings = [*warnings, *([mismatch] if mismatch else [])]
    obj = canonical.write(canon, out)
    return PreparedMesh(obj, centre, diagonal, len(tri), len(canon.vertices), tuple(warnings))


#: How far a mesh's extents may stray from those its dataset declares, as a fraction of the
#: declared diameter (BOP's sizes are rounded; its diameter is the largest vertex distance).
SIZE_TOLERANCE = 0.02


def size_mismatch(vertices: np.ndarray, diameter: float, sizes: tuple[float, float, float] | None,
                  declared_by: str) -> str | None:
    """None when the ``(n, 3)`` face vertices, in the file's axes, span what ``declared_by``
    says (``sizes``: the bounding box's sides along x, y, z; without them the box diagonal must
    lie in ``[diameter, sqrt(3) diameter]``, the bounds of any shape's); else the warning naming
    both sizes and their ratio."""
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    tol = SIZE_TOLERANCE * diameter
    if sizes is not None:
        if np.all(np.abs(extent - np.asarray(sizes)) <= tol):
            return None
        ratio = float(max(sizes) / max(extent.max(), 1e-300))
        declared = " x ".join(f"{s:.4g}" for s in sizes)
    else:
        diag = float(np.linalg.norm(extent))
        if diameter - tol <= diag <= 3 ** 0.5 * diameter + tol:
            return None
        ratio = diameter / max(diag, 1e-300)
        declared = f"diameter {diameter:.4g}"
    spans = " x ".join(f"{e:.4g}" for e in extent)
    if abs(ratio - 1.0) <= SIZE_TOLERANCE:  # the same size, another shape: not a unit
        return (f"the mesh spans {spans} but {declared_by} declares {declared}: the sides differ (axes "
                "swapped, or another model than the one listed?)")
    return (f"the mesh spans {spans} but {declared_by} declares {declared} ({ratio:.4g} times the mesh): "
            "the records give the declared units; check the file's units")
