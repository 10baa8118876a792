"""Source selection: which instances a run renders, on which backgrounds, in which split.

``select(SourceOptions(...), ...)`` turns the source options of ``generate`` into a
:class:`Selection`; every error is an ``errors.ArgError`` naming the option.
"""

from __future__ import annotations

import dataclasses
import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

from ..dataset import splits
from ..errors import ArgError, UserError
from . import catalog, meshfolder, shapenet
from .items import MeshItem, orientation

BUILTIN_BACKGROUNDS = ("panoramas", "skimage", "white")


@dataclass(frozen=True)
class SourceOptions:
    """Where ``generate`` takes its meshes from, as given on the command line."""

    shapenet: object = None           # --shapenet: None, one path, or its [CATEGORIES=]DIR values
    meshes: str | Path | None = None  # --meshes DIR
    bop: str | Path | None = None     # --bop DIR
    per_object: bool = False          # --per-object (with --bop)
    category: str | None = None       # --category of --meshes / --bop
    categories: str = ""              # --categories (names, aliases or synsets, comma-separated)
    categories_file: str | Path | None = None  # --categories-file
    limit: int | None = None          # --limit per category
    seed: int = 0                     # --seed (the embedded default's model ids)
    up: str | None = None             # --up, --front: the --meshes / --bop files' axes
    front: str | None = None


@dataclass
class Selection:
    """What a run renders: ``items``, their ``split_of`` (key -> split), the opened background
    source(s) (None: white; a dict: one per category), and how each was chosen (recorded
    in dataset.json: ``source``, ``split``)."""

    items: list[MeshItem]
    categories: list[catalog.Category]
    split_of: dict[str, str]
    background: object
    source: dict
    split: dict
    warnings: list[str]


def parse_shapenet(values, cats: list[catalog.Category], extra: tuple[catalog.Category, ...] = (),
                   taxonomy: tuple[catalog.Synset, ...] | None = None) -> list[tuple[list[catalog.Category], Path]]:
    """``--shapenet`` values (each ``DIR`` or ``CATEGORIES=DIR``) -> [(categories, root)], in the
    order of ``cats``' first category of each root; every category of ``cats`` has exactly one root.

    ``X=DIR`` is a mapping only when a name of X is a category (of ``extra``, the table or
    ``taxonomy``: see ``shapenet.names_of_roots``), so a path holding '=' stays a path; a plain DIR
    serves the categories no mapping names; at most one plain DIR.
    """
    plain: list[str] = []
    root_of: dict[str, tuple[str, str]] = {}  # synset -> (root, the value that mapped it)
    for value in map(str, values):
        names, sep, folder = value.partition("=")
        names = [n.strip() for n in names.split(",") if n.strip()] if sep else []
        found, unknown = [], []
        for name in names:
            try:
                found.append(catalog.resolve_category(name, extra, taxonomy))
            except ValueError as exc:
                unknown.append(exc)
        if not found:
            plain.append(value)
            continue
        if unknown:
            raise ArgError("--shapenet", f"in {value!r}: {unknown[0]}")
        if not folder:
            raise ArgError("--shapenet", f"{value!r} names no folder after '='")
        for cat in {c.synset: c for c in found}.values():  # "cars,car=DIR" maps cars once
            if cat.synset in root_of:
                raise ArgError("--shapenet", f"{cat.name} is mapped twice ({root_of[cat.synset][1]!r} "
                               f"and {value!r})")
            root_of[cat.synset] = (folder, value)
    if len(plain) > 1:
        raise ArgError("--shapenet", f"at most one plain DIR (got {plain[0]!r} and {plain[1]!r}); "
                       "map the others with CATEGORIES=DIR")
    requested = {c.synset for c in cats}
    outside = [catalog.resolve_category(s, extra, taxonomy).name for s in root_of if s not in requested]
    if outside:
        raise ArgError("--shapenet", f"{outside[0]} is mapped but not in --categories "
                       f"({', '.join(c.name for c in cats)})")
    roots: dict[Path, tuple[str, list[catalog.Category]]] = {}  # one entry per folder, however spelled
    unmapped = [c for c in cats if c.synset not in root_of]
    for cat in cats:
        if cat.synset in root_of:
            folder = root_of[cat.synset][0]
        elif plain:
            folder = plain[0]
        else:
            raise ArgError("--shapenet", f"no root for {cat.name}: add it to a CATEGORIES=DIR mapping "
                           "or give a plain DIR")
        roots.setdefault(Path(folder).resolve(), (folder, []))[1].append(cat)
    if plain and not unmapped:
        raise ArgError("--shapenet", f"{plain[0]} serves no category: every one of --categories is mapped")
    for folder, group in roots.values():
        if not Path(folder).is_dir():
            name = folder.partition("=")[0]
            if folder != (plain[0] if plain else None):
                hint = f" (the root of {', '.join(c.name for c in group)})"
            elif "=" in folder and not any(c in name for c in "/\\:"):
                hint = f" (nor CATEGORIES=DIR: {name!r} is not a category)"
            else:
                hint = ""
            raise ArgError("--shapenet", f"{folder} is not a folder{hint}")
    return [(group, Path(folder)) for folder, group in roots.values()]


def shapenet_source(roots: list[tuple[list[catalog.Category], Path]], cats: list[catalog.Category],
                    limit) -> tuple[list, dict]:
    """(items, source description) of parsed ``--shapenet`` roots, each root's version detected;
    items in the order of ``cats``, ids sorted within a category."""
    described, root_of = [], {}
    for group, root in roots:
        try:
            version = shapenet.detect_version(root, [c.synset for c in group])
        except ValueError as exc:
            looked = ", ".join(f"{c.name} ({c.synset})" for c in group)
            raise ArgError("--shapenet", f"{exc}; looked for {looked}") from None
        described.append({"categories": [c.name for c in group], "root": str(root), "version": version})
        root_of.update({c.synset: root for c in group})
    items = []
    for cat in cats:
        found = shapenet.list_models(root_of[cat.synset], cat, limit)
        if not found:
            shapenet.warn_no_models(root_of[cat.synset], cat)
        items += [portable(item, root_of[cat.synset]) for item in found]
    if len(described) == 1:  # one root: the form datasets made before several roots resume with
        return items, {"kind": "shapenet", "root": described[0]["root"], "version": described[0]["version"]}
    return items, {"kind": "shapenet", "roots": described}


def portable(item: MeshItem, root: Path, orient: tuple[str, str] | None = None) -> MeshItem:
    """``item`` of the source root ``root`` as given on the command line: read through absolute
    paths (a Ray actor or a worker may run in another folder), recorded as ``root`` as given and
    the path below it (``MeshItem.given``), so that no record names this machine's folders."""
    base = Path(root).absolute()
    rel = Path(item.path).relative_to(root)  # the item's path is root / rel, as listed
    asset = None if item.asset_root is None else base / Path(item.asset_root).relative_to(root)
    return dataclasses.replace(item, path=base / rel, asset_root=asset, given=(str(root), rel.as_posix()),
                               orientation=orient)


def tagged(items: list[MeshItem], cats: list[catalog.Category]) -> list[MeshItem]:
    """``items`` with the ``id_kind`` of their category (None for the table's categories)."""
    kind = {c.synset: None if c.builtin else c.id_kind for c in cats}
    return [dataclasses.replace(i, id_kind=kind.get(i.synset)) for i in items]


def category_source(cat: catalog.Category) -> dict:
    """What dataset.json's ``source`` says of the one category of a ``--meshes`` or ``--bop`` run:
    its name, and for a category outside manifests/categories.json its folder id and what that is."""
    fields = {"category": cat.name}
    if not cat.builtin:
        fields.update(synset=cat.synset, id_kind=cat.id_kind)
    return fields


def read_categories_file(categories_file) -> tuple[catalog.Category, ...]:
    """The categories a ``--categories-file`` adds (none without one)."""
    if categories_file is None:
        return ()
    if not Path(categories_file).is_file():
        raise ArgError("--categories-file", f"{categories_file} is not a file")
    try:
        return catalog.load_categories_file(categories_file)
    except ValueError as exc:
        raise ArgError("--categories-file", str(exc)) from None


def the_category(category, extra, option: str, example: str) -> catalog.Category:
    """The category of ``--category`` (any name, ``NAME=SYNSET``, or one of the table or of
    ``--categories-file``), required by ``option``."""
    if not category:
        raise ArgError("--category", f"required with {option} (e.g. --category {example})")
    try:
        return catalog.category_for(category, extra)
    except ValueError as exc:
        raise ArgError("--category", str(exc)) from None


def bop_source(bop_dir, category, extra, per_object: bool, limit, orient) -> tuple[list, list, dict]:
    """(items, categories, source description) of ``--bop DIR`` (sources/bop.py): one category
    for the dataset (``--category``, default: the dataset's folder name), or one per object."""
    from . import bop

    try:
        found = bop.open_models(Path(bop_dir))
    except bop.BopError as exc:
        raise ArgError("--bop", str(exc)) from None
    if per_object:
        if category:
            raise ArgError("--category", "not with --per-object (each object is its own category, "
                           f"{found.dataset}_obj_NNNNNN)")
        prefix = found.dataset.replace("=", "_")
        try:
            cats = {i: catalog.category_for(f"{prefix}_{found.model_id(i)}", extra) for i in found.info}
        except ValueError as exc:
            raise ArgError("--bop", f"dataset name {found.dataset!r}: {exc}") from None
        if len({c.synset for c in cats.values()}) != len(cats):
            raise ArgError("--categories-file", "gives two objects of the --bop dataset one category")
        items = bop.list_models(found, cats.__getitem__, limit)
        fields = {"per_object": True}
    else:
        cat = the_category(category or found.dataset.replace("=", "_"), extra, "--bop", found.dataset)
        cats = {i: cat for i in found.info}
        items = bop.list_models(found, lambda _: cat, limit)
        fields = category_source(cat)
    root = Path(bop_dir)
    items = [portable(item, root, orient) for item in items]
    categories = list({c.synset: c for c in cats.values()}.values())
    models = found.models.relative_to(root).as_posix() if found.models != root else "."
    return items, categories, {"kind": "bop", "root": str(root), "models": models, "dataset": found.dataset,
                               "units": bop.UNITS, **fields, "up": orient[0], "front": orient[1]}


def find_items(source: SourceOptions) -> tuple[list, list, dict]:
    """(items, categories, source description) of ``--shapenet``, ``--meshes``, ``--bop`` or the
    embedded default.

    ``source.shapenet``: None, one path, or the values of ``--shapenet`` (see
    :func:`parse_shapenet`); ``up``/``front``: the ``--meshes``/``--bop`` axes
    (``items.orientation``); ``categories_file``: a ``--categories-file`` adding categories.
    Roots are recorded as given.
    """
    shapenet_dir, mesh_dir, bop_dir = source.shapenet, source.meshes, source.bop
    category, categories, limit, seed = source.category, source.categories, source.limit, source.seed
    up, front, categories_file, per_object = source.up, source.front, source.categories_file, source.per_object
    if limit is not None and limit < 1:
        raise ArgError("--limit", f"must be >= 1, got {limit}")
    if isinstance(shapenet_dir, (str, Path)):
        shapenet_dir = [shapenet_dir]
    shapenet_dir = list(shapenet_dir) if shapenet_dir else None
    if shapenet_dir is not None and mesh_dir is not None:
        raise ArgError("--shapenet", "give either --shapenet or --meshes, not both")
    if bop_dir is not None and (shapenet_dir is not None or mesh_dir is not None):
        raise ArgError("--bop", f"give only one of --bop, --meshes and --shapenet (got --bop and "
                       f"{'--meshes' if mesh_dir is not None else '--shapenet'})")
    if per_object and bop_dir is None:
        raise ArgError("--per-object", "only with --bop")
    if category is not None and mesh_dir is None and bop_dir is None:
        raise ArgError("--category", f"only with --meshes or --bop (got {category!r}); "
                       "name the categories of --shapenet and the embedded default with --categories")
    orient = orientation(up, front, mesh_dir is not None or bop_dir is not None)
    extra = read_categories_file(categories_file)
    items: list[MeshItem] = []
    if bop_dir is not None:
        items, cats, source = bop_source(bop_dir, category, extra, per_object, limit, orient)
        return tagged(items, cats), cats, source
    if mesh_dir is not None:
        try:
            is_dir = Path(mesh_dir).is_dir()
        except OSError as exc:
            raise ArgError("--meshes", f"{mesh_dir} cannot be read ({exc.strerror or exc})") from None
        if not is_dir:
            raise ArgError("--meshes", f"{mesh_dir} is not a folder")
        if meshfolder.is_dataset(Path(mesh_dir)):
            raise ArgError("--meshes", f"{mesh_dir} is a shapenetcoco dataset (output), not a folder of meshes")
        cat = the_category(category, extra, "--meshes", "chairs")
        root = Path(mesh_dir)
        try:
            items = meshfolder.list_models(root, cat, limit)
        except meshfolder.MeshFolderError as exc:
            raise ArgError("--meshes", str(exc)) from None
        if not items:
            raise ArgError("--meshes", f"no mesh files ({', '.join(sorted(meshfolder.MESH_SUFFIXES))}) in {mesh_dir}")
        items = tagged([portable(item, root, orient) for item in items], [cat])
        return items, [cat], {"kind": "meshes", "root": str(root), **category_source(cat),
                              "up": orient[0], "front": orient[1]}
    taxonomy = shapenet.names_of_roots(shapenet_dir)
    try:
        cats = [catalog.resolve_category(c, extra, taxonomy) for c in categories.split(",") if c.strip()]
    except ValueError as exc:
        raise ArgError("--categories", str(exc)) from None
    cats = list({c.synset: c for c in cats}.values())  # "cars,car" is one category
    if not cats:
        raise ArgError("--categories", "no category given")
    if shapenet_dir is not None:
        items, source = shapenet_source(parse_shapenet(shapenet_dir, cats, extra, taxonomy), cats, limit)
        return tagged(items, cats), cats, source
    known = catalog.procedural_names()
    for cat in cats:
        if cat.name not in known or cat.synset != catalog.categories()[cat.name].synset:
            raise ArgError("--categories", f"the embedded default has only {', '.join(known)}; "
                           f"use --shapenet or --meshes for {cat.name}")
    from . import procedural

    n = limit if limit is not None else catalog.PROCEDURAL_INSTANCES
    for cat in cats:
        for index in range(n):
            items.append(MeshItem(cat.name, cat.synset, procedural.model_id(cat.name, index, seed),
                                  procedural=(cat.name, index, seed)))
    return tagged(items, cats), cats, {"kind": "procedural"}


def open_backgrounds(kind: str, coco_annotations, cats: list) -> object:
    """The background source of ``--backgrounds`` (None for white; with COCO annotations one
    source per category, each avoiding the photos that show it)."""
    from . import backgrounds as bgmod

    if coco_annotations is not None and not Path(coco_annotations).is_file():
        raise ArgError("--coco-annotations", f"{coco_annotations} is not a file")
    if kind not in BUILTIN_BACKGROUNDS and not Path(kind).is_dir():
        raise ArgError("--backgrounds", f"{kind} is not a folder (or panoramas, skimage, white)")
    if coco_annotations is not None and kind in BUILTIN_BACKGROUNDS:
        raise ArgError("--coco-annotations", "needs --backgrounds with a COCO images folder")
    try:
        if coco_annotations is not None:  # one source per set of names avoided (BOP: many categories)
            opened: dict[tuple[str, ...], object] = {}
            for c in cats:
                if c.coco_names not in opened:
                    opened[c.coco_names] = bgmod.open_source(kind, coco_annotations=coco_annotations,
                                                             exclude_names=c.coco_names)
            return {c.name: opened[c.coco_names] for c in cats}
        return None if kind == "white" else bgmod.open_source(kind)
    except bgmod.BackgroundError as exc:
        raise ArgError("--backgrounds", str(exc)) from None


def parse_fractions(split_text: str) -> tuple[float, float, float]:
    try:
        return splits.parse_fractions(split_text)
    except splits.SplitError as exc:
        raise ArgError("--split", str(exc).split(": ", 1)[-1]) from None


def describe_background(background, given: str | None = None, coco_annotations=None) -> dict:
    """How an opened background (None, a source, or one source per category) is recorded.

    With ``given`` (``--backgrounds`` as given) a photo folder is recorded as given, not as this
    machine's absolute path, and so is ``coco_annotations``; without, as the source describes
    itself (what a build in another process reopens)."""
    if background is None:
        return {"kind": "white"}

    def one(source) -> dict:
        d = source.describe()
        if given is not None and d.get("kind") == "photos" and given not in BUILTIN_BACKGROUNDS:
            d["root"] = str(Path(given))
            if coco_annotations is not None and "coco_annotations" in d:
                d["coco_annotations"] = str(Path(coco_annotations))
        return d

    if isinstance(background, dict):
        return {"per_category": {name: one(b) for name, b in sorted(background.items())}}
    return one(background)


def read_split_mapping(split_file) -> tuple[dict[str, str], str]:
    """(id -> split, sha256 of the file) of a ``--split-file`` (``dataset/splits.py``
    :func:`read_split_file`); ArgError naming the file and what is wrong with it."""
    if not Path(split_file).is_file():
        raise ArgError("--split-file", f"{split_file} is not a file")
    try:
        mapping = splits.read_split_file(Path(split_file))
        return mapping, hashlib.sha256(Path(split_file).read_bytes()).hexdigest()
    except splits.SplitError as exc:
        raise ArgError("--split-file", str(exc)) from None
    except UnicodeDecodeError:
        raise ArgError("--split-file", f"{split_file} is not UTF-8 text") from None
    except OSError as exc:
        raise ArgError("--split-file", f"{split_file} cannot be read ({exc.strerror or exc})") from None


def ids_of(ids, keys) -> list[str]:
    """The ids of a split file (full keys or bare model ids) that name one of ``keys``, sorted."""
    known = set(keys) | {k.split("/", 1)[1] for k in keys}
    return sorted(k for k in ids if k in known)


def split_file_notes(items: list[MeshItem], kept: list[MeshItem], absent: list[str], cut: list[str],
                     limit) -> list[str]:
    """The warning lines of a ``--split-file`` that does not match the instances found one to one,
    so nothing is left out without a word: instances it lists in no split (not rendered), ids
    only ``--limit`` cut, ids of no instance found."""
    notes = []
    found = f"{len(items)} instances found" + (f" (--limit {limit})" if limit is not None else "")
    listed = {i.key for i in kept}
    unlisted = [i.key for i in items if i.key not in listed]
    if unlisted:
        notes.append(f"warning: --split-file lists {len(kept)} of the {found}; the other {len(unlisted)} are in "
                     f"none of its splits and are not rendered (first: {unlisted[0]}); add them to the file to "
                     "render them")
    if cut:
        notes.append(f"warning: --split-file names {len(cut)} id(s) that --limit {limit} cut (first: {cut[0]}); "
                     "they are not rendered: raise --limit to render them")
    if absent:
        notes.append(f"warning: --split-file names {len(absent)} id(s) not among the instances found "
                     f"(first: {absent[0]}); they are ignored")
    return notes


def assign_splits(items: list[MeshItem], split_text: str, split_file, *, limit=None, unlimited=None
                  ) -> tuple[list, dict, dict, list[str]]:
    """(items kept, key -> split, split description, warnings) of ``--split`` or ``--split-file``.

    With a split file, the instances it lists are kept; the others, and the ids it names of no
    instance, are each a warning line (:func:`split_file_notes`). ``unlimited``: with ``--limit``
    (``limit``), a function giving every instance key without it (None when that listing fails),
    so that an id the limit cut is said to be cut, not unknown. None kept is an ArgError."""
    fractions = parse_fractions(split_text)
    keys = [i.key for i in items]
    if split_file is None:
        return (items, splits.assign_by_hash(keys, fractions),
                {"fractions": list(fractions), "method": "sha256 of <synset>/<model_id>"}, [])
    mapping, digest = read_split_mapping(split_file)
    split_of = splits.assign_from_file(keys, mapping)
    kept = [i for i in items if i.key in split_of]
    unknown = sorted(set(mapping) - set(ids_of(mapping, keys)))
    every = unlimited() if unknown and unlimited is not None else None
    cut = ids_of(unknown, every) if every else []
    absent = [k for k in unknown if k not in set(cut)]
    if not kept:
        why = (f" (--limit {limit}); {len(cut)} of its ids name instances that --limit cut (first: {cut[0]}): "
               "raise --limit" if cut else "")
        raise ArgError("--split-file", f"names none of the {len(keys)} instances found{why}")
    desc = {"file": str(Path(split_file)),  # as given: no path of this machine
            "sha256": digest}
    return kept, split_of, desc, split_file_notes(items, kept, absent, cut, limit)


def unlimited_keys(source: SourceOptions):
    """A function giving the keys of every instance of ``source`` without ``--limit`` (its
    listing's warnings are said once, by the listing with the limit); None when it fails."""
    def listing() -> list[str] | None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                return [i.key for i in find_items(dataclasses.replace(source, limit=None))[0]]
            except UserError:
                return None
    return listing


def select(source: SourceOptions, *, backgrounds: str, coco_annotations=None, split_text: str,
           split_file=None) -> Selection:
    """Everything ``generate`` renders, checked, in the order of the options' errors:
    ``source``'s items, the ``backgrounds`` kind or folder (photos showing the categories of
    ``coco_annotations`` left out), the ``--split`` fractions or the ``--split-file``."""
    parse_fractions(split_text)  # before scanning a large source tree
    items, cats, found = find_items(source)
    background = open_backgrounds(backgrounds, coco_annotations, cats)
    unlimited = unlimited_keys(source) if source.limit is not None else None
    items, split_of, split, notes = assign_splits(items, split_text, split_file, limit=source.limit,
                                                  unlimited=unlimited)
    return Selection(items, cats, split_of, background, found, split, notes)
