"""ShapeNetCore v1 and v2 discovery.

v1: ``<root>/<synset>/<model_id>/model.obj``;
v2: ``<root>/<synset>/<model_id>/models/model_normalized.obj``.
The layout is detected per model, so a mixed or partial copy works too. The id is the model
folder's name; folders whose name is not a plain id, symlinked model folders and folders that
cannot be read are skipped with a warning. A ``model.obj`` (or ``model_normalized.obj``) that
is a broken or looping link, a device or a FIFO is still listed (a regular file of the other
layout is preferred), so the mesh check reports it as one failure; listing never raises for
an entry that cannot be read.
"""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path

from ..errors import UserError
from .catalog import Category
from .items import MeshItem, safe_id

LAYOUTS = {"v2": ("models", "model_normalized.obj"), "v1": ("model.obj",)}


class ShapeNetError(UserError, ValueError):
    pass


def _mode(path: Path, follow: bool) -> int | None:
    try:
        return os.stat(path, follow_symlinks=follow).st_mode
    except (OSError, ValueError):
        return None


def model_file(model_dir: Path) -> tuple[str, Path] | None:
    """(layout, mesh path) of one model folder, or None when it holds no known mesh: a regular
    file first (v2, then v1), else any entry of that name that is not a folder (a broken
    link, a device...), which the mesh check then refuses."""
    candidates = [(layout, model_dir.joinpath(*parts)) for layout, parts in LAYOUTS.items()]
    for layout, candidate in candidates:
        mode = _mode(candidate, follow=True)
        if mode is not None and stat.S_ISREG(mode):
            return layout, candidate
    for layout, candidate in candidates:
        mode = _mode(candidate, follow=False)
        if mode is not None and not stat.S_ISDIR(mode):
            return layout, candidate
    return None


def _model_dirs(folder: Path) -> list[os.DirEntry]:
    """The entries of a synset folder that are folders (not links), by name; unreadable: []."""
    try:
        with os.scandir(folder) as it:
            entries = sorted(it, key=lambda e: e.name)
    except OSError as exc:
        warnings.warn(f"cannot read ShapeNet folder {str(folder)!r} ({exc.strerror or exc}); skipped")
        return []
    dirs = []
    for entry in entries:
        try:
            if entry.is_dir(follow_symlinks=False):
                dirs.append(entry)
            elif entry.is_symlink() and entry.is_dir():
                warnings.warn(f"skipping model folder {entry.path!r}: a symlinked folder is not followed")
        except OSError:
            continue
    return dirs


def _is_dir(path: Path) -> bool:
    mode = _mode(path, follow=True)
    return mode is not None and stat.S_ISDIR(mode)


def detect_version(root: Path, synsets: list[str]) -> str:
    """"v1", "v2" or "mixed" from the first models found."""
    seen = set()
    for synset in synsets:
        folder = root / synset
        if not _is_dir(folder):
            continue
        with warnings.catch_warnings():  # list_models warns about these
            warnings.simplefilter("ignore")
            entries = _model_dirs(folder)[:20]
        for entry in entries:
            found = model_file(Path(entry.path))
            if found:
                seen.add(found[0])
    if not seen:
        raise ShapeNetError(f"no ShapeNetCore models under {root} (expected <synset>/<id>/model.obj "
                            "or <synset>/<id>/models/model_normalized.obj)")
    return seen.pop() if len(seen) == 1 else "mixed"


def list_models(root: Path, category: Category, limit: int | None = None) -> list[MeshItem]:
    """Models of one category, sorted by id; ``limit`` keeps the first N."""
    folder = Path(root) / category.synset
    if not _is_dir(folder):
        return []
    items = []
    for entry in _model_dirs(folder):
        found = model_file(Path(entry.path))
        if found is None:
            if not os.access(entry.path, os.R_OK | os.X_OK):
                warnings.warn(f"skipping model folder {entry.path!r}: cannot read it (permission denied)")
            continue
        if safe_id(entry.name) != entry.name:  # spaces, newlines...: not a ShapeNet id
            warnings.warn(f"skipping model folder {entry.path!r}: not a plain model id")
            continue
        items.append(MeshItem(category.name, category.synset, entry.name, path=found[1],
                              asset_root=Path(entry.path), root=Path(root).resolve(), version=found[0]))
        if limit is not None and len(items) >= limit:
            break
    return items
