"""The defaults of a run, in one place: the variant presets and the command line's own.

- **Presets** (``manifests/variants/<variant>.json``): every value that shapes a variant's data
  (views, camera, sampling ranges, render quality, lights); :func:`load_preset`. A
  ``--quality`` level goes over a preset (``settings.QUALITY``).
- **Job keys** a preset leaves out (denoiser quality, sampling pattern, ...): ``job.DEFAULTS``,
  which the worker and ``settings.RenderSettings`` both read.
- **Command-line defaults** of ``generate`` that are not part of a preset: :data:`GENERATE`.
  The click options and ``settings.RunSettings`` read them (the embedded default's
  instance count is ``sources.catalog``'s); docs/cli.md
  is generated from the click options, and tests/test_defaults.py checks each entry against
  the value each of them uses.
"""

from __future__ import annotations

import json

from ..errors import UserError
from ..sources.catalog import MANIFESTS, PROCEDURAL_INSTANCES
from .job import DEFAULTS as JOB_DEFAULTS

GENERATE = {
    "variant": "coco",                       # --variant: the preset
    "categories": "cars,chairs,airplanes",   # --categories, for --shapenet and the embedded default
    "limit": PROCEDURAL_INSTANCES,           # --limit of the embedded default: instances per category
    "quality": "default",                    # --quality: the preset as it is
    "lighting": "auto",                      # --lighting
    "split": "0.8,0.1,0.1",                  # --split: train, val, test fractions by hash
    "workers": "auto",                       # --workers
    "seed": 0,                               # --seed of every random choice
    "timeout": 900.0,                        # --timeout, seconds per phase of an instance
    "device": JOB_DEFAULTS["render.device"],  # --device
    "engine": JOB_DEFAULTS["render.engine"],  # --engine of the RGB images
    "peel_colour": JOB_DEFAULTS["render.peel_colour"],  # --peel-colour: what Color_01 holds
    "executor": "local",                     # --executor
}


def preset_names() -> list[str]:
    """The variants of ``manifests/variants/``, sorted."""
    return sorted(p.name[:-5] for p in (MANIFESTS / "variants").iterdir() if p.name.endswith(".json"))


def load_preset(variant: str) -> dict:
    """The preset dict of a variant (manifests/variants/<variant>.json), comments dropped."""
    path = MANIFESTS / "variants" / f"{variant}.json"
    if variant not in preset_names():
        raise UserError(f"unknown variant {variant!r} (known: {', '.join(preset_names())})")
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if not k.startswith("_")}
