"""ShapeNetCore v1 and v2 discovery.

v1: ``<root>/<synset>/<model_id>/model.obj``;
v2: ``<root>/<synset>/<model_id>/models/model_normalized.obj``.
The layout is detected per model, so a mixed or partial copy works too.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from ..catalog import Category
from .items import MeshItem, safe_id

LAYOUTS = {"v2": ("models", "model_normalized.obj"), "v1": ("model.obj",)}


class ShapeNetError(ValueError):
    pass


def model_file(model_dir: Path) -> tuple[str, Path] | None:
    """(layout, mesh path) of one model folder, or None when it holds no known mesh."""
    for layout, parts in LAYOUTS.items():
        candidate = model_dir.joinpath(*parts)
        if candidate.is_file():
            return layout, candidate
    return None


def detect_version(root: Path, synsets: list[str]) -> str:
    """"v1", "v2" or "mixed" from the first models found."""
    seen = set()
    for synset in synsets:
        folder = root / synset
        if not folder.is_dir():
            continue
        for entry in sorted(os.scandir(folder), key=lambda e: e.name)[:20]:
            found = model_file(Path(entry.path)) if entry.is_dir() else None
            if found:
                seen.add(found[0])
    if not seen:
        raise ShapeNetError(f"no ShapeNetCore models under {root} (expected <synset>/<id>/model.obj "
                            "or <synset>/<id>/models/model_normalized.obj)")
    return seen.pop() if len(seen) == 1 else "mixed"


def list_models(root: Path, category: Category, limit: int | None = None) -> list[MeshItem]:
    """Models of one category, sorted by id; ``limit`` keeps the first N."""
    folder = Path(root) / category.synset
    if not folder.is_dir():
        return []
    items = []
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        if not entry.is_dir(follow_symlinks=False):
            continue
        found = model_file(Path(entry.path))
        if found is None:
            continue
        if safe_id(entry.name) != entry.name:  # spaces, newlines...: not a ShapeNet id
            warnings.warn(f"skipping model folder {entry.path!r}: not a plain model id")
            continue
        items.append(MeshItem(category.name, category.synset, entry.name, path=found[1],
                              asset_root=Path(entry.path), root=Path(root).resolve(), version=found[0]))
        if limit is not None and len(items) >= limit:
            break
    return items
