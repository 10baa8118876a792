"""Declarative data in ``manifests/``: the category table and the variant presets."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

# the repository's manifests/ folder, shipped inside the package (pyproject: package-dir)
MANIFESTS = resources.files("shapenetcoco.manifests")


@dataclass(frozen=True)
class Category:
    name: str                 # plural name used on the command line, e.g. "cars"
    synset: str               # ShapeNetCore folder name, e.g. "02958343"
    aliases: tuple[str, ...]
    coco_names: tuple[str, ...]  # COCO categories whose photos are avoided as backgrounds


@lru_cache(maxsize=None)
def categories() -> dict[str, Category]:
    """name -> Category, from manifests/categories.json."""
    data = json.loads((MANIFESTS / "categories.json").read_text())
    return {c["name"]: Category(c["name"], c["synset"], tuple(c.get("aliases", ())),
                                tuple(c.get("coco_names", ()))) for c in data["categories"]}


def procedural_names() -> tuple[str, ...]:
    return tuple(json.loads((MANIFESTS / "categories.json").read_text())["procedural"])


def resolve_category(name: str) -> Category:
    """A category by name, alias or synset; ValueError listing the known names otherwise."""
    key = name.strip().lower()
    for cat in categories().values():
        if key in (cat.name, cat.synset) or key in cat.aliases:
            return cat
    known = ", ".join(sorted(categories()))
    raise ValueError(f"unknown category {name!r} (known: {known}, or a synset id)")


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in (MANIFESTS / "variants").iterdir() if p.name.endswith(".json"))


def load_preset(variant: str) -> dict:
    """The preset dict of a variant (manifests/variants/<variant>.json), comments dropped."""
    path = MANIFESTS / "variants" / f"{variant}.json"
    if variant not in preset_names():
        raise ValueError(f"unknown variant {variant!r} (known: {', '.join(preset_names())})")
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if not k.startswith("_")}
