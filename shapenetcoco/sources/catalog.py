"""The category table, ``manifests/categories.json`` (the variant presets: ``pipeline/defaults.py``).

Categories
----------
``manifests/categories.json`` names 13 ShapeNetCore categories (name, synset, aliases, COCO
names avoided as backgrounds). A category outside it is any name: :func:`category_for` (the
``--category`` of ``--meshes`` and ``--bop``) gives it a stable folder id, its WordNet synset
when given (``mug=03797390``, or a bare synset ``03797390``; ``id_kind`` "synset") or else a
slug of the name (``Coffee Mugs`` -> ``coffee_mugs``; ``id_kind`` "slug"). A
``--categories-file`` (:func:`load_categories_file`) adds categories with aliases and COCO names,
looked up before the table; a name of the table keeps the table's synset there too.
"""

from __future__ import annotations

import json
import re
import unicodedata
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Iterable

from ..dataset.jsonfile import read_json
from ..errors import UserError


class CategoryError(UserError, ValueError):
    """A category name, synset or --categories-file entry that cannot be used."""


# the repository's manifests/ folder, shipped inside the package (pyproject: package-dir)
MANIFESTS = resources.files("shapenetcoco.manifests")

SYNSET = re.compile(r"^\d{8}$")   # a WordNet offset, as ShapeNetCore names its category folders
SLUG_MAX = 64
ID_KINDS = ("synset", "slug")


@dataclass(frozen=True)
class Category:
    name: str                 # plural name used on the command line, e.g. "cars"
    synset: str               # the folder name: ShapeNetCore synset ("02958343"), or a slug of the name
    aliases: tuple[str, ...]
    coco_names: tuple[str, ...]  # COCO categories whose photos are avoided as backgrounds
    id_kind: str = "synset"   # what ``synset`` is: "synset" (a WordNet offset) or "slug" (of the name)
    builtin: bool = True      # from manifests/categories.json (records then carry no id_kind)


@lru_cache(maxsize=None)
def categories() -> dict[str, Category]:
    """name -> Category, from manifests/categories.json."""
    data = json.loads((MANIFESTS / "categories.json").read_text())
    return {c["name"]: Category(c["name"], c["synset"], tuple(c.get("aliases", ())),
                                tuple(c.get("coco_names", ()))) for c in data["categories"]}


PROCEDURAL_INSTANCES = 4  # instances per category of the embedded default without --limit


def procedural_names() -> tuple[str, ...]:
    return tuple(json.loads((MANIFESTS / "categories.json").read_text())["procedural"])


def slug(name: str) -> str:
    """A folder id of a category name: accents dropped, lower case, runs of anything but
    ``[a-z0-9_-]`` as one ``_``, no ``_`` or ``-`` at either end, at most 64 characters;
    CategoryError when nothing is left."""
    text = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode().lower()
    text = re.sub(r"[^a-z0-9_-]+", "_", text).strip("_-")[:SLUG_MAX].strip("_-")
    if not text:
        raise CategoryError(f"{name!r} has no letter or digit to name its folder; give NAME=SYNSET "
                            "(e.g. mugs=03797390)")
    return text


def _find(key: str, pool: Iterable[Category]) -> Category | None:
    for cat in pool:
        if key in (cat.name.lower(), cat.synset) or key in (a.lower() for a in cat.aliases):
            return cat
    return None


def resolve_category(name: str, extra: Iterable[Category] = ()) -> Category:
    """A known category by name, alias or synset: ``extra`` (a ``--categories-file``) first, then
    manifests/categories.json; a bare synset id (8 digits) of neither is a category of its own
    (named by it). CategoryError listing the known names otherwise."""
    key = name.strip().lower()
    found = _find(key, extra) or _find(key, categories().values())
    if found is not None:
        return found
    if SYNSET.match(key):
        return Category(key, key, (), (), "synset", builtin=False)
    known = ", ".join(sorted({*categories(), *(c.name for c in extra)}))
    raise CategoryError(f"unknown category {name!r} (known: {known}, or a synset id; add others with "
                        "--categories-file)")


def category_for(text: str, extra: Iterable[Category] = ()) -> Category:
    """The category of ``--category``: a known one (:func:`resolve_category`), ``NAME=SYNSET``, or
    any other name, whose folder is the slug of the name (:func:`slug`). A known name keeps its
    synset: ``NAME=SYNSET`` with another synset, or a table synset under another name, is a
    CategoryError."""
    extra = tuple(extra)
    name, sep, synset = (part.strip() for part in str(text).partition("="))
    if not name:
        raise CategoryError(f"{text!r} names no category")
    if not sep:
        try:
            return resolve_category(name, extra)
        except ValueError:
            return Category(name, slug(name), (), (), "slug", builtin=False)
    if not SYNSET.match(synset):
        raise CategoryError(f"{synset!r} after '=' is not a synset id (8 digits, e.g. {name}=03797390)")
    try:
        known = resolve_category(name, extra)
    except ValueError:
        known = None
    if known is not None and known.id_kind == "synset" and known.synset != synset:
        raise CategoryError(f"{known.name} has the synset {known.synset}, not {synset}")
    owner = _find(synset, extra) or _find(synset, categories().values())
    if owner is not None and (known is None or owner.name != known.name):
        raise CategoryError(f"{synset} is the synset of {owner.name}; use --category {owner.name} "
                            "or another synset")
    if known is not None and known.synset == synset:
        return known
    return Category(known.name if known else name, synset, known.aliases if known else (),
                    known.coco_names if known else (), "synset", builtin=False)


def _strings(value, what: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
        raise CategoryError(f"{what} must be a list of non-empty strings")
    return tuple(v.strip() for v in value)


FILE_KEYS = ("name", "synset", "aliases", "coco_names")


def load_categories_file(path: str | Path) -> tuple[Category, ...]:
    """The categories of a ``--categories-file``: JSON, ``{"categories": [...]}`` (the form of
    manifests/categories.json) or a bare list, each ``{"name", "synset"?, "aliases"?,
    "coco_names"?}`` (keys starting with ``_`` are comments). A name of the table keeps its
    synset; names, aliases and synsets are unique in the file. CategoryError naming the file
    (and the entry) otherwise."""
    path = Path(path)
    data = read_json(path, CategoryError)
    entries = data.get("categories") if isinstance(data, dict) else data
    if not isinstance(entries, list) or not entries:
        raise CategoryError(f"{path}: expected {{\"categories\": [{{\"name\": ..., \"synset\": ...}}, ...]}} "
                            "or a list of such entries")
    found: list[Category] = []
    seen: dict[str, str] = {}  # lower-cased name, alias or synset -> the entry's name
    for number, entry in enumerate(entries, 1):
        where = f"{path}: entry {number}"
        if not isinstance(entry, dict):
            raise CategoryError(f"{where} is not an object")
        unknown = sorted(k for k in entry if k not in FILE_KEYS and not str(k).startswith("_"))
        if unknown:
            raise CategoryError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(FILE_KEYS)})")
        name = entry.get("name")
        if not isinstance(name, str) or not name.strip() or "=" in name:
            raise CategoryError(f"{where}: 'name' must be a non-empty string without '='")
        name = name.strip()
        where = f"{path}: {name!r}"
        try:
            aliases = _strings(entry.get("aliases", []), "'aliases'")
            coco_names = _strings(entry.get("coco_names", []), "'coco_names'")
            synset = entry.get("synset")
            if synset is None:
                folder, kind = slug(name), "slug"
            elif isinstance(synset, str) and SYNSET.match(synset.strip()):
                folder, kind = synset.strip(), "synset"
            else:
                raise CategoryError(f"'synset' {synset!r} is not a synset id (8 digits)")
        except ValueError as exc:
            raise CategoryError(f"{where}: {exc}") from None
        table = _find(name.lower(), categories().values())
        if table is not None and folder != table.synset:
            raise CategoryError(f"{where}: {table.name} has the synset {table.synset} in manifests/categories.json")
        owner = _find(folder, categories().values()) if kind == "synset" else None
        if owner is not None and owner.name.lower() != name.lower() and table is None:
            raise CategoryError(f"{where}: {folder} is the synset of {owner.name} in manifests/categories.json; "
                                f"name the entry {owner.name} to give it other aliases or COCO names")
        for key in {name.lower(), folder, *(a.lower() for a in aliases)}:
            if key in seen:
                raise CategoryError(f"{where}: {key!r} is also used by {seen[key]!r}")
            seen[key] = name
        found.append(Category(name, folder, aliases, coco_names, kind, builtin=False))
    return tuple(found)


def record_fields(category: Category) -> dict:
    """What a record adds for a category outside manifests/categories.json: ``{"id_kind": ...}``
    (the folder id ``synset`` is a WordNet synset or a slug of the name); nothing for the table's."""
    return {} if category.builtin else {"id_kind": category.id_kind}
