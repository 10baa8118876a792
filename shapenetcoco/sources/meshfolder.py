"""Any folder tree of meshes (OBJ, PLY, GLB/GLTF, OFF, STL) as one category.

Model ids
---------
A model's id is a function of its own path below the root alone, never of the other files
found, so adding a mesh never renames another one (and a resumed run lists the same keys):

1. take the path relative to the root without its suffix;
2. drop the folders named ``models`` or ``meshes`` (:data:`GENERIC_FOLDERS`, any case);
3. drop the file name when a folder remains and the name is a generic one (``model``,
   ``model_normalized``, ``mesh``, ``textured``, ``scene``: :data:`GENERIC_STEMS`, any case)
   or equals the name of the folder it is left in (any case);
4. join what is left with ``_`` and make it filesystem-safe (:func:`items.safe_id`).

So ``chair.obj``, ``chair/model.obj``, ``chair/models/model_normalized.obj``,
``chair/meshes/model.obj``, ``chair/mesh.ply`` and ``chair/chair.obj`` are all ``chair``;
``a/b/chair.obj`` is ``a_b_chair``; ``model.obj`` at the root is ``model``.
Two files with the same id (``a/chair.obj`` and ``a/chair.ply``; ``a_b/x.obj`` and
``a/b_x.obj``; ``a b.obj`` and ``a_b.obj``; ids differing only in case) are refused with a
:class:`MeshFolderError` naming both.

Discovery
---------
Every entry whose name ends in a mesh suffix and that is not a folder is an item: symlinks
(followed or broken), device files and FIFOs too; the mesh check refuses those that are not
regular files, so each becomes one failure, never an exception while listing. Symlinked
folders are not followed (no loops; a warning names them); a folder that cannot be read is
a warning and the walk goes on. A folder that is a shapenetcoco dataset (its
``dataset.json`` says so, or it holds ``.partial`` or ``.lock``) is never walked: output
is not read back as input.
"""

from __future__ import annotations

import json
import os
import re
import stat
import warnings
from pathlib import Path, PurePath

from ..errors import UserError
from ..dataset import contract
from .catalog import Category
from .items import MeshItem, safe_id

MESH_SUFFIXES = {".obj", ".ply", ".glb", ".gltf", ".off", ".stl"}
GENERIC_STEMS = frozenset({"model", "model_normalized", "mesh", "textured", "scene"})
GENERIC_FOLDERS = frozenset({"models", "meshes"})
_FORMAT = re.compile(r'"format"\s*:\s*"shapenetcoco')
_DATASET_JSON_READ = 4 << 20  # bytes of dataset.json looked at


class MeshFolderError(UserError, ValueError):
    """Two mesh files of a ``--meshes`` tree map to one model id."""


def model_id_of(rel: PurePath) -> str:
    """The model id of a mesh file at ``rel`` below the root (the rule of the module docstring)."""
    folders = [p for p in rel.parent.parts if p.casefold() not in GENERIC_FOLDERS]
    stem = rel.stem
    if folders and (stem.casefold() in GENERIC_STEMS or stem.casefold() == folders[-1].casefold()):
        parts = folders
    else:
        parts = [*folders, stem]
    return safe_id("_".join(parts))


def is_dataset(folder: Path) -> bool:
    """Whether ``folder`` is a shapenetcoco dataset (finished, in progress or killed)."""
    for name in (contract.PARTIAL_DIR, contract.LOCK):
        try:
            os.lstat(folder / name)
            return True
        except OSError:
            pass
    meta = folder / contract.DATASET_JSON
    try:
        if not stat.S_ISREG(os.lstat(meta).st_mode):  # never open a FIFO or a device
            return False
        with open(meta, "rb") as f:
            head = f.read(_DATASET_JSON_READ)
    except OSError:
        return False
    text = head.decode("utf-8", "replace")
    try:
        value = json.loads(text)
        return isinstance(value, dict) and str(value.get("format", "")).startswith("shapenetcoco")
    except ValueError:  # truncated or larger than what was read
        return bool(_FORMAT.search(text))


def _show(rel: PurePath) -> str:
    text = rel.as_posix()
    return text if text.isprintable() else ascii(text)


def _entries(folder: Path) -> list[os.DirEntry] | None:
    try:
        with os.scandir(folder) as it:
            return sorted(it, key=lambda e: e.name)
    except OSError as exc:
        warnings.warn(f"cannot read mesh folder {str(folder)!r} ({exc.strerror or exc}); skipped")
        return None


def _is_real_dir(entry: os.DirEntry) -> bool | None:
    """True for a folder, None for a symlink to a folder, False otherwise (or unknown)."""
    try:
        if entry.is_dir(follow_symlinks=False):
            return True
        if entry.is_symlink() and entry.is_dir():
            return None
    except OSError:
        pass
    return False


def find_meshes(root: Path) -> list[Path]:
    """Mesh entries under ``root`` (files, and links or special files with a mesh suffix),
    depth first in name order; never raises for an entry or folder that cannot be read."""
    root = Path(root)
    found: list[Path] = []
    stack = [root]
    while stack:
        folder = stack.pop()
        entries = _entries(folder)
        if entries is None:
            continue
        subfolders = []
        for entry in entries:
            path = folder / entry.name
            kind = _is_real_dir(entry)
            if kind is True:
                if is_dataset(path):
                    warnings.warn(f"not reading {str(path)!r}: it is a shapenetcoco dataset, not input meshes")
                else:
                    subfolders.append(path)
            elif Path(entry.name).suffix.lower() in MESH_SUFFIXES:
                found.append(path)  # a file, a link (good, broken or looping), a device...: checked when prepared
            elif kind is None:
                warnings.warn(f"not following symlinked folder {str(path)!r}")
        stack.extend(reversed(subfolders))
    return found


def list_models(root: Path, category: Category, limit: int | None = None) -> list[MeshItem]:
    """The models of a ``--meshes`` tree, sorted by id; ``limit`` keeps the first N.

    Raises :class:`MeshFolderError` when two files map to one id (see the module docstring).
    """
    root = Path(root)
    by_id: dict[str, tuple[str, PurePath]] = {}  # casefolded id -> (id, relative path)
    items = []
    for path in find_meshes(root):
        rel = path.relative_to(root)
        model_id = model_id_of(rel)
        seen = by_id.get(model_id.casefold())
        if seen is not None:
            other_id, other = seen
            same = (f"the model id {model_id!r}" if other_id == model_id
                    else f"the model ids {other_id!r} and {model_id!r}, which differ only in case")
            raise MeshFolderError(
                f"{_show(other)} and {_show(rel)} (in {_show(root)}) both give {same}; rename or remove "
                "one (an id is the path below DIR without suffix, '/' as '_', generic file and folder "
                "names dropped)")
        by_id[model_id.casefold()] = (model_id, rel)
        items.append(MeshItem(category.name, category.synset, model_id, path=path, asset_root=root))
    items.sort(key=lambda i: i.model_id)
    return items[:limit] if limit is not None else items
