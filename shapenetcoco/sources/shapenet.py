"""ShapeNetCore v1 and v2 discovery.

v1: ``<root>/<synset>/<model_id>/model.obj``;
v2: ``<root>/<synset>/<model_id>/models/model_normalized.obj``.
The layout is detected per model, so a mixed or partial copy works too. The id is the model
folder's name; folders whose name is not a plain id, symlinked model folders and folders that
cannot be read are skipped with a warning. A ``model.obj`` (or ``model_normalized.obj``) that
is a broken or looping link, a device or a FIFO is still listed (a regular file of the other
layout is preferred), so the mesh check reports it as one failure; listing never raises for
an entry that cannot be read.

A root's own ``taxonomy.json`` (ShapeNet's list of ``{"synsetId", "name", "children",
"numInstances"}``, at the top of ShapeNetCore v1 and v2) names its synsets:
:func:`root_taxonomy` reads it through the bounded reader; one that cannot be used is a
warning naming it, and the names shipped in manifests/shapenetcore_taxonomy.json serve;
:func:`names_of_roots` puts the roots' names before the shipped ones. A category a root has no
model of is a warning too (:func:`warn_no_models`), not an empty category without a word.
"""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path

from ..errors import UserError
from .catalog import Category, CategoryError, Synset, read_taxonomy, shapenet_taxonomy, synset_named
from .items import MeshItem, safe_id

LAYOUTS = {"v2": ("models", "model_normalized.obj"), "v1": ("model.obj",)}
TAXONOMY_FILE = "taxonomy.json"  # a ShapeNet root's own names of its synsets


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


def root_taxonomy(root: Path) -> tuple[Synset, ...]:
    """The top-level synsets of ``root``'s own ``taxonomy.json``; () when it has none, and ()
    with a warning naming the file and its fault when it cannot be used (too large, not JSON,
    not ShapeNet's format): the root's models are still listed."""
    path = Path(root) / TAXONOMY_FILE
    if _mode(path, follow=False) is None:
        return ()
    try:
        return read_taxonomy(path)
    except CategoryError as exc:
        warnings.warn(f"{exc}; its names are not used (ShapeNetCore v2's, shipped, are)")
        return ()


def names_of_roots(values) -> tuple[Synset, ...]:
    """The ShapeNet synsets the names of ``--categories`` and ``CATEGORIES=`` are looked up in:
    each ``--shapenet`` root's own ``taxonomy.json`` (a value as a folder, or the DIR after its
    first '='), in the order given, then ShapeNetCore v2's shipped taxonomy. A name two files
    give is the first one's."""
    found: list[Synset] = []
    seen: set[Path] = set()
    for value in map(str, values or ()):
        for folder in dict.fromkeys((value, value.partition("=")[2])):
            try:
                path = Path(folder).resolve() if folder and Path(folder).is_dir() else None
            except OSError:
                path = None
            if path is not None and path not in seen:
                seen.add(path)
                found += root_taxonomy(Path(folder))
    return (*found, *shapenet_taxonomy())


def warn_no_models(root: Path, cat: Category) -> None:
    """A warning for a category ``root`` has no model of (its folder missing or empty), so
    that it is not left out without a word; a slug folder that names a ShapeNet synset says
    which synset to give its ``--categories-file`` entry."""
    folder = Path(root) / cat.synset
    what = "holds no model" if _is_dir(folder) else "is missing"
    hint = ""
    if cat.id_kind == "slug":
        entry = synset_named(cat.name.lower(), shapenet_taxonomy())
        if entry is not None:
            hint = (f"; its --categories-file entry has no synset: give it \"synset\": \"{entry.synset}\" "
                    "for ShapeNet's folder")
    warnings.warn(f"--shapenet: {folder} {what}: {cat.name} has no instances{hint}")
