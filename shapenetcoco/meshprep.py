"""Make a mesh ready for the Blender worker: validate it, compute its NOCS transform,
convert formats Blender's OBJ importer does not read, write procedural models.

The NOCS transform (docs/design.md, "NOCS transform"): ``nocs = (p - centre) / diagonal + 0.5``
with ``centre`` and ``diagonal`` of the tight axis-aligned bounding box of the
vertices used by faces, in the file's own axes.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .sources.items import MeshItem


class MeshError(ValueError):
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


def load_checked(path: Path) -> trimesh.Trimesh:
    """Load with trimesh without merging or reordering; MeshError on anything unusable."""
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
    except IndexError as exc:
        raise MeshError(f"mesh {path} has faces that name missing vertices (truncated file?)") from exc
    except Exception as exc:  # trimesh raises many types on bad files
        raise MeshError(f"cannot read mesh {path}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"mesh {path} has no faces")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        raise MeshError(f"mesh {path} has NaN or infinite vertex coordinates")
    return loaded


def prepare(item: MeshItem, work: Path, source_dir: Path | None) -> PreparedMesh:
    """Validate and stage one instance's mesh.

    Procedural models are written (OBJ+MTL+texture) into ``source_dir``, the
    folder that becomes ``OUT/sources/<synset>/<model_id>/``. Non-OBJ files are
    converted to OBJ in ``work/mesh``; OBJ files are imported where they are.
    """
    if item.procedural is not None:
        from .sources import procedural

        category, index, seed = item.procedural
        model = procedural.generate(category, index, seed)
        assert source_dir is not None
        obj = procedural.write_obj(model, source_dir)
        centre, diagonal = nocs_transform(model.vertices, model.faces)
        return PreparedMesh(obj, centre, diagonal, len(model.faces), len(model.vertices), ())
    path = Path(item.path)
    mesh = load_checked(path)
    centre, diagonal = nocs_transform(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    if not diagonal > 0:
        raise MeshError(f"mesh {path} has a zero-size bounding box (all vertices at one point)")
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if f.max() >= len(v) or f.min() < 0:
        raise MeshError(f"mesh {path} has faces that name missing vertices (truncated file?)")
    areas = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not (areas > 1e-12 * diagonal ** 2).any():
        raise MeshError(f"mesh {path} has only zero-area (degenerate) faces: nothing to render")
    warnings: list[str] = []
    if path.suffix.lower() == ".obj":
        from .textures import sanitise

        obj, warnings = sanitise(path, Path(item.asset_root or path.parent), work)
    else:
        out = work / "mesh"
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        try:
            full = trimesh.load(str(path), force="mesh", process=False)
            obj = out / "model.obj"
            full.export(str(obj), file_type="obj", include_texture=True)
        except Exception as exc:
            raise MeshError(f"cannot convert {path} to OBJ: {type(exc).__name__}: {exc}") from exc
    return PreparedMesh(obj, centre, diagonal, len(mesh.faces), len(mesh.vertices), tuple(warnings))
