"""The variant presets: ``manifests/variants/<variant>.json``."""

from __future__ import annotations

import json

from ..errors import UserError
from ..sources.catalog import MANIFESTS


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in (MANIFESTS / "variants").iterdir() if p.name.endswith(".json"))


def load_preset(variant: str) -> dict:
    """The preset dict of a variant (manifests/variants/<variant>.json), comments dropped."""
    path = MANIFESTS / "variants" / f"{variant}.json"
    if variant not in preset_names():
        raise UserError(f"unknown variant {variant!r} (known: {', '.join(preset_names())})")
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if not k.startswith("_")}
