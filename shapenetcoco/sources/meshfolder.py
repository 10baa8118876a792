"""Any folder tree of meshes (OBJ, PLY, GLB/GLTF, OFF, STL) as one category.

A model's id is its file name without extension, or its folder's name where
several models share a file name (``a/model.obj``, ``b/model.obj``).
Symlinked folders are not followed (no loops); ids are made filesystem-safe.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

from ..catalog import Category
from .items import MeshItem, safe_id

MESH_SUFFIXES = {".obj", ".ply", ".glb", ".gltf", ".off", ".stl"}


def find_meshes(root: Path) -> list[Path]:
    """Mesh files under ``root``, sorted, without following symlinked directories."""
    found = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        dirnames.sort()
        for name in sorted(filenames):
            if Path(name).suffix.lower() in MESH_SUFFIXES:
                found.append(Path(dirpath) / name)
    return found


def list_models(root: Path, category: Category, limit: int | None = None) -> list[MeshItem]:
    paths = find_meshes(Path(root))
    stems = Counter(p.stem for p in paths)
    items, used = [], set()
    for path in paths:
        if stems[path.stem] > 1:
            rel = path.parent.relative_to(root)
            base = "_".join(rel.parts) if rel.parts else path.stem
        else:
            base = path.stem
        model_id, n = safe_id(base), 1
        while model_id in used:
            n += 1
            model_id = f"{safe_id(base)}-{n}"
        used.add(model_id)
        items.append(MeshItem(category.name, category.synset, model_id, path=path, asset_root=Path(root)))
    items.sort(key=lambda i: i.model_id)
    return items[:limit] if limit is not None else items
