"""The category table, ``manifests/categories.json``, and ShapeNetCore's taxonomy (the
variant presets: ``pipeline/defaults.py``).

Categories
----------
``manifests/categories.json`` names 13 ShapeNetCore categories (name, synset, aliases, COCO
names avoided as backgrounds); their names and records never change. A category outside it is
any name: :func:`category_for` (the ``--category`` of ``--meshes`` and ``--bop``) gives it a
stable folder id, its WordNet synset when given (``mug=03797390``, or a bare synset
``03797390``; ``id_kind`` "synset") or else a slug of the name (``Coffee Mugs`` ->
``coffee_mugs``; ``id_kind`` "slug"). A ``--categories-file`` (:func:`load_categories_file`)
adds categories with aliases and COCO names, looked up before the table; a name of the table
keeps the table's synset there too, given or not.

ShapeNet's names
----------------
``manifests/shapenetcore_taxonomy.json`` is ShapeNetCore v2's taxonomy cut to its 55 top-level
synsets (the folders of a ShapeNetCore copy), in ShapeNet's own format: a JSON list of
``{"synsetId", "name"}``, ``name`` the synset's WordNet names as ShapeNet spells them, comma
separated (``"airplane,aeroplane,plane"``). :func:`resolve_category` (``--categories``, the
``CATEGORIES=`` of ``--shapenet``) takes every one of those names after the table: a synset of
the table is the table's category (``vessel`` is ``watercraft``), another one a category named
by its first name (``camera``, synset ``02942699``, ``id_kind`` "synset"). A ShapeNet root's own
``taxonomy.json`` (:func:`read_taxonomy`, same format with ``children`` and ``numInstances``;
its top-level synsets are those no entry lists as a child) is looked up before the shipped one.
``--category`` of your own meshes does not read the taxonomy: a name there stays a slug unless
the table or ``NAME=SYNSET`` says otherwise, so folders of datasets already made never move.
An unknown name is refused with the nearest known names (:func:`suggestions`).
"""

from __future__ import annotations

import difflib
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

TAXONOMY = "shapenetcore_taxonomy.json"  # ShapeNetCore v2's 55 top-level synsets, ShapeNet's format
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


@dataclass(frozen=True)
class Synset:
    """One top-level synset of a ShapeNet taxonomy: its id (the folder of its models) and its
    WordNet names, the first the one its category is named by."""

    synset: str
    names: tuple[str, ...]


def _entry_names(entry: dict, where: str) -> tuple[str, ...]:
    """The names of a taxonomy entry: its comma-separated ``name`` stripped, none empty and
    none holding '=' (which would read as NAME=SYNSET or CATEGORIES=DIR)."""
    text = entry.get("name")
    if not isinstance(text, str):
        raise CategoryError(f"{where}: 'name' must be a string of comma-separated names")
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names or any("=" in n for n in names):
        raise CategoryError(f"{where}: 'name' {text!r} must hold names without '='")
    return names


def parse_taxonomy(data, where: str) -> tuple[Synset, ...]:
    """The top-level synsets of a taxonomy in ShapeNet's format (a list of ``{"synsetId",
    "name", "children"?, "numInstances"?}``; other keys ignored): those no entry lists among
    its ``children``, in the file's order. CategoryError naming ``where`` and the entry when
    an entry is not of that form, a synset is listed twice, or every synset is a child."""
    if not isinstance(data, list) or not data:
        raise CategoryError(f"{where}: expected ShapeNet's taxonomy, a list of "
                            '{"synsetId": ..., "name": ..., "children": [...]}')
    found: dict[str, tuple[str, ...]] = {}
    children: set[str] = set()
    for number, entry in enumerate(data, 1):
        at = f"{where}: entry {number}"
        if not isinstance(entry, dict):
            raise CategoryError(f"{at} is not an object")
        synset = entry.get("synsetId")
        if not isinstance(synset, str) or not SYNSET.match(synset):
            raise CategoryError(f"{at}: 'synsetId' {synset!r} is not a synset id (8 digits)")
        if synset in found:
            raise CategoryError(f"{at}: synset {synset} is listed twice")
        kids = entry.get("children", [])
        if not isinstance(kids, list) or not all(isinstance(k, str) for k in kids):
            raise CategoryError(f"{at}: 'children' must be a list of synset ids")
        found[synset] = _entry_names(entry, at)
        children.update(kids)
    top = tuple(Synset(s, names) for s, names in found.items() if s not in children)
    if not top:
        raise CategoryError(f"{where}: no top-level synset (every one is listed as another's child)")
    return top


@lru_cache(maxsize=None)
def shapenet_taxonomy() -> tuple[Synset, ...]:
    """ShapeNetCore v2's 55 top-level synsets, from manifests/shapenetcore_taxonomy.json."""
    return parse_taxonomy(json.loads((MANIFESTS / TAXONOMY).read_text()), f"manifests/{TAXONOMY}")


def read_taxonomy(path: str | Path) -> tuple[Synset, ...]:
    """The top-level synsets of a ShapeNet root's ``taxonomy.json`` (:func:`parse_taxonomy`),
    read by the bounded reader; CategoryError naming the file otherwise."""
    return parse_taxonomy(read_json(path, CategoryError, expect=list), str(path))


def synset_named(key: str, taxonomy: Iterable[Synset]) -> Synset | None:
    """The first synset of ``taxonomy`` one of whose names is ``key`` (lower case)."""
    for entry in taxonomy:
        if key in (n.lower() for n in entry.names):
            return entry
    return None


def taxonomy_category(entry: Synset, extra: Iterable[Category] = ()) -> Category:
    """The category of a taxonomy synset: a ``--categories-file`` entry or the table's
    category with that synset (its names, aliases and COCO names, so records stay as they
    were), else one named by the synset's first name, the others its aliases."""
    owner = _find(entry.synset, extra) or _find(entry.synset, categories().values())
    if owner is not None:
        return owner
    return Category(entry.names[0], entry.synset, entry.names[1:], (), "synset", builtin=False)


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


def suggestions(name: str, extra: Iterable[Category] = (), taxonomy: Iterable[Synset] | None = None) -> str:
    """``" (did you mean camera, cap?)"``: the known names nearest to ``name`` (difflib), or ""."""
    taxonomy = shapenet_taxonomy() if taxonomy is None else taxonomy
    known = [n.lower() for c in (*extra, *categories().values()) for n in (c.name, *c.aliases)]
    known += [n.lower() for entry in taxonomy for n in entry.names]
    near = difflib.get_close_matches(name.strip().lower(), list(dict.fromkeys(known)), n=3, cutoff=0.6)
    return f" (did you mean {', '.join(near)}?)" if near else ""


def resolve_category(name: str, extra: Iterable[Category] = (), taxonomy: Iterable[Synset] | None = None
                     ) -> Category:
    """A known category by name, alias or synset: ``extra`` (a ``--categories-file``) first, then
    manifests/categories.json, then a name of ``taxonomy`` (None: ShapeNetCore's shipped one;
    :func:`taxonomy_category`); a bare synset id (8 digits) of none of them is a category of its
    own, named by it, as in datasets made before the taxonomy. A table category that an entry of
    ``extra`` gives other aliases or COCO names (same synset) is that entry, whichever name of
    the table's is used. CategoryError naming the nearest known names otherwise."""
    extra = tuple(extra)
    taxonomy = shapenet_taxonomy() if taxonomy is None else tuple(taxonomy)
    key = name.strip().lower()
    found = _find(key, extra) or _find(key, categories().values())
    if found is not None:  # a file's entry with a table synset stands for it under every name
        return (_find(found.synset, extra) if found.builtin else None) or found
    entry = synset_named(key, taxonomy)
    if entry is not None:
        return taxonomy_category(entry, extra)
    if SYNSET.match(key):
        return Category(key, key, (), (), "synset", builtin=False)
    roots = len(taxonomy) > len(shapenet_taxonomy())  # names of a --shapenet root's taxonomy.json too
    files = f"manifests/{TAXONOMY}" + (", the --shapenet roots' taxonomy.json" if roots else "")
    raise CategoryError(f"unknown category {name!r}{suggestions(name, extra, taxonomy)}; known: "
                        f"{', '.join(sorted({*categories(), *(c.name for c in extra)}))}, a ShapeNetCore "
                        f"name ({files}), or a synset id; add others with --categories-file")


def category_for(text: str, extra: Iterable[Category] = ()) -> Category:
    """The category of ``--category``: a known one (:func:`resolve_category` without ShapeNet's
    taxonomy: a name of your own meshes is no ShapeNet synset unless you say so), ``NAME=SYNSET``,
    or any other name, whose folder is the slug of the name (:func:`slug`). A known name keeps
    its synset: ``NAME=SYNSET`` with another synset, or a table synset under another name, is a
    CategoryError."""
    extra = tuple(extra)
    name, sep, synset = (part.strip() for part in str(text).partition("="))
    if not name:
        raise CategoryError(f"{text!r} names no category")
    if not sep:
        try:
            return resolve_category(name, extra, taxonomy=())
        except ValueError:
            return Category(name, slug(name), (), (), "slug", builtin=False)
    if not SYNSET.match(synset):
        raise CategoryError(f"{synset!r} after '=' is not a synset id (8 digits, e.g. {name}=03797390)")
    try:
        known = resolve_category(name, extra, taxonomy=())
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


def _file_folder(name: str, synset, table: Category | None) -> tuple[str, str]:
    """(folder, id_kind) of a ``--categories-file`` entry: its ``synset``; without one, the
    synset of the table category it names (``cars`` with other COCO names stays in
    ``02958343/``), else the slug of its name."""
    if synset is None:
        return (table.synset, "synset") if table is not None else (slug(name), "slug")
    if isinstance(synset, str) and SYNSET.match(synset.strip()):
        return synset.strip(), "synset"
    raise CategoryError(f"'synset' {synset!r} is not a synset id (8 digits)")


def load_categories_file(path: str | Path) -> tuple[Category, ...]:
    """The categories of a ``--categories-file``: JSON, ``{"categories": [...]}`` (the form of
    manifests/categories.json) or a bare list, each ``{"name", "synset"?, "aliases"?,
    "coco_names"?}`` (keys starting with ``_`` are comments). A name of the table keeps its
    synset (an entry without one takes it); names, aliases and synsets are unique in the file.
    CategoryError naming the file (and the entry) otherwise."""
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
            table = _find(name.lower(), categories().values())
            folder, kind = _file_folder(name, entry.get("synset"), table)
        except ValueError as exc:
            raise CategoryError(f"{where}: {exc}") from None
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
