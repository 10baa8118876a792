"""COCO ``instances_*.json`` parsing, used to filter a :class:`~.photos.PhotoFolder`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from ...dataset.jsonfile import read_json
from .base import BackgroundError


def _load_coco(path: Path, exclude_names: Sequence[str]) -> tuple[set[str], set[str]]:
    """Read a COCO ``instances_*.json``.

    Returns ``(listed, excluded)``: the ``file_name`` of every image, and of
    every image with at least one annotation whose category ``name`` is in
    ``exclude_names``.  Raises :class:`BackgroundError` naming ``path`` and
    the problem when the file is unreadable or malformed, or when an
    excluded name is not one of its categories.
    """

    def bad(what: str) -> BackgroundError:
        return BackgroundError(f"malformed COCO annotation file {path}: {what}")

    if not Path(path).exists():
        raise BackgroundError(f"COCO annotation file {path} does not exist")
    data = read_json(path, BackgroundError, limit="annotations")
    if not isinstance(data, dict):
        raise bad(f"top level is a JSON {type(data).__name__}, expected an object with "
                  "'images', 'annotations' and 'categories'")
    for key in ("images", "annotations", "categories"):
        if key not in data:
            raise bad(f"missing top-level key {key!r}")
        if not isinstance(data[key], list):
            raise bad(f"{key!r} is a JSON {type(data[key]).__name__}, expected a list")

    cat_names: dict[Any, str] = {}
    for i, c in enumerate(data["categories"]):
        if not isinstance(c, dict) or "id" not in c or not isinstance(c.get("name"), str):
            raise bad(f"categories[{i}] is not an object with 'id' and a string 'name': {c!r:.200}")
        cat_names[c["id"]] = c["name"]
    excluded_cats = {cid for cid, name in cat_names.items() if name in set(exclude_names)}

    files: dict[Any, str] = {}
    for i, im in enumerate(data["images"]):
        if not isinstance(im, dict) or "id" not in im or not isinstance(im.get("file_name"), str):
            raise bad(f"images[{i}] is not an object with 'id' and a string 'file_name': {im!r:.200}")
        files[im["id"]] = im["file_name"]

    excluded: set[str] = set()
    for i, a in enumerate(data["annotations"]):
        if not isinstance(a, dict) or "image_id" not in a or "category_id" not in a:
            raise bad(f"annotations[{i}] is not an object with 'image_id' and 'category_id': {a!r:.200}")
        cid, iid = a["category_id"], a["image_id"]
        if cid not in cat_names:
            raise bad(f"annotations[{i}] has category_id {cid!r}, which is not in 'categories'")
        if iid not in files:
            raise bad(f"annotations[{i}] has image_id {iid!r}, which is not in 'images'")
        if cid in excluded_cats:
            excluded.add(files[iid])
    known = set(cat_names.values())
    unknown = sorted(set(exclude_names) - known)
    if unknown:
        raise BackgroundError(
            f"COCO annotation file {path} has no categories named {unknown} "
            f"(its categories: {sorted(known)})"
        )
    return set(files.values()), excluded
