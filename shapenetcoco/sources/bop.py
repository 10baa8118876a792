"""A BOP dataset's object models as a source (``--bop DIR``).

Layout read (the BOP toolkit's, https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    DIR/                   e.g. ycbv/; its name is the dataset's (the default category)
      models/              read first: the models with colour (per-vertex, or a texture)
        models_info.json   {"1": {"diameter": 172.06, "min_x": -51.2, ..., "size_z": 86.4}, ...}
        obj_000001.ply     object 1, in millimetres
      models_eval/         read when there is no models/ (uniformly resampled, no colour)

``DIR`` may also be the models folder itself (``--bop ycbv/models_eval``): the dataset is then
named by its parent. Object ids are the keys of ``models_info.json`` (positive integers); the
model id of object 1 is ``obj_000001``, its file ``obj_000001.ply``. Every object listed must
have its file; files not listed are not read. BOP models are in millimetres: the cameras,
clip range and lights of a job are in bounding-box diagonals, so nothing is rescaled, and
the unit is recorded (:data:`UNITS`) in dataset.json's and every manifest line's ``source``.
Each model's size in ``models_info.json`` travels with its item (:func:`declared_size`), and
preparing the mesh warns when the file disagrees (``meshes.prepare.size_mismatch``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..errors import UserError
from .catalog import Category
from ..dataset.jsonfile import read_json
from .items import MeshItem

MODEL_FOLDERS = ("models", "models_eval")  # in the order they are looked for
INFO = "models_info.json"
UNITS = "mm"
BOUNDS = ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


class BopError(UserError, ValueError):
    """A BOP tree that cannot be read: the message names the path and what is wrong."""


@dataclass(frozen=True)
class BopModels:
    """The models folder of a BOP dataset and what its ``models_info.json`` lists."""

    models: Path                 # the folder of obj_*.ply and models_info.json
    dataset: str                 # the dataset's name (its folder's)
    info: dict[int, dict]        # object id -> its models_info entry

    def model_id(self, obj_id: int) -> str:
        return f"obj_{obj_id:06d}"

    def path(self, obj_id: int) -> Path:
        return self.models / f"{self.model_id(obj_id)}.ply"


def locate(root: Path) -> tuple[Path, str]:
    """(models folder, dataset name) of ``--bop root``; BopError naming what is missing."""
    root = Path(root)
    if not root.is_dir():
        raise BopError(f"{root} is not a folder")
    if (root / INFO).exists():
        name_of = root.resolve()
        dataset = name_of.parent.name if name_of.name.lower().startswith("models") else name_of.name
        return root, dataset or "bop"
    for folder in MODEL_FOLDERS:
        if (root / folder).is_dir():
            if not (root / folder / INFO).exists():
                raise BopError(f"{root / folder / INFO} is missing (a BOP models folder lists its objects there)")
            return root / folder, root.resolve().name or "bop"
    raise BopError(f"{root} holds no {' or '.join(f'{m}/' for m in MODEL_FOLDERS)} folder and no {INFO} "
                   "(give the BOP dataset's folder, e.g. ycbv, or its models folder)")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def read_info(path: Path) -> dict[int, dict]:
    """object id -> entry of a ``models_info.json``; BopError naming the file and the entry."""
    data = read_json(path, BopError)
    if not isinstance(data, dict) or not data:
        raise BopError(f"{path}: expected an object of object ids, e.g. {{\"1\": {{\"diameter\": 172.1, ...}}}}")
    info: dict[int, dict] = {}
    for key, entry in data.items():
        if not (isinstance(key, str) and key.isascii() and key.isdigit() and int(key) > 0):
            raise BopError(f"{path}: key {key!r} is not an object id (a positive integer)")
        if not isinstance(entry, dict):
            raise BopError(f"{path}: object {key} is not an object")
        if not (_number(entry.get("diameter")) and entry["diameter"] > 0):
            raise BopError(f"{path}: object {key} has no positive 'diameter' (millimetres)")
        bad = [k for k in BOUNDS if k in entry and not _number(entry[k])]
        if bad:
            raise BopError(f"{path}: object {key}: {bad[0]!r} is not a number")
        if int(key) in info:
            raise BopError(f"{path}: object {int(key)} is listed twice")
        info[int(key)] = entry
    return dict(sorted(info.items()))


def open_models(root: Path) -> BopModels:
    """The models of ``--bop root``, each listed file checked to exist."""
    models, dataset = locate(root)
    info = read_info(models / INFO)
    found = BopModels(models, dataset, info)
    for obj_id in info:
        if not found.path(obj_id).exists() and not found.path(obj_id).is_symlink():
            raise BopError(f"{found.path(obj_id)} is missing (object {obj_id} of {models / INFO})")
    return found


def list_models(found: BopModels, category_of: Callable[[int], Category], limit: int | None = None
                ) -> list[MeshItem]:
    """One item per object, in id order: ``category_of(obj_id)`` gives its category; ``limit``
    keeps the first N of each category."""
    items, per_category = [], {}
    for obj_id in found.info:
        cat = category_of(obj_id)
        count = per_category.get(cat.synset, 0)
        if limit is not None and count >= limit:
            continue
        per_category[cat.synset] = count + 1
        items.append(MeshItem(cat.name, cat.synset, found.model_id(obj_id), path=found.path(obj_id),
                              asset_root=found.models,
                              source_extra=(("kind", "bop"), ("object_id", obj_id), ("units", UNITS)),
                              declared_size=declared_size(found, obj_id)))
    return items


def declared_size(found: BopModels, obj_id: int) -> tuple[float, tuple[float, float, float] | None, str]:
    """What ``models_info.json`` says of an object's size (MeshItem.declared_size)."""
    entry = found.info[obj_id]
    sizes = tuple(float(entry[f"size_{a}"]) for a in "xyz") if all(f"size_{a}" in entry for a in "xyz") else None
    return float(entry["diameter"]), sizes, f"{found.models / INFO} (object {obj_id}, {UNITS})"
