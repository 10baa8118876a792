"""Shared by the benchmarks: the render settings before the speed work, and test instances.

``BEFORE`` is what every coco / plain job asked for before the speed work (the presets'
16 samples, OpenImageDenoise with its fast prefilter at high quality and both guides, the
whole image rendered, the two-render peel, every view at ``samples``, the world's look-up
turned); a benchmark applies it to a job to time
"before" against "now" in the same run.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from shapenetcoco.meshes import prepare  # noqa: E402
from shapenetcoco import options  # noqa: E402
from shapenetcoco.pipeline import plan  # noqa: E402
from shapenetcoco.pipeline.job import DEFAULTS as job_defaults  # noqa: E402
from shapenetcoco.pipeline.settings import RenderSettings  # noqa: E402
from shapenetcoco.sources.items import MeshItem  # noqa: E402

BEFORE = {"samples": 16, "denoise": "fast", "denoise_quality": "high", "denoise_passes": "albedo_normal",
          "max_bounces": 3, "adaptive_threshold": 0.0, "light_tree": True, "crop": False,
          "sampling_pattern": "tabulated_sobol", "environment_map": 512, "peel_mode": "two_pass",
          "environment_samples": 0, "turn_scene": False}  # the last two: unknown to older workers, which ignore them
# the worker's value of a render key the job leaves out
WORKER_DEFAULTS = {k[len("render."):]: v for k, v in job_defaults.items() if k.startswith("render.")}
CATEGORIES = ("cars", "chairs", "airplanes")
SYNSETS = {"cars": "02958343", "chairs": "03001627", "airplanes": "02691156"}


def procedural_items(per_category: int = 1, categories=CATEGORIES) -> list[MeshItem]:
    """The embedded default's first instances (what ``generate --limit N`` renders)."""
    from shapenetcoco.sources import procedural

    items = []
    for category in categories:
        for index in range(per_category):
            items.append(MeshItem(category, SYNSETS[category], procedural.model_id(category, index, 0),
                                  procedural=(category, index, 0)))
    return items


def preset(variant: str, views: int, width: int = 640, height: int = 480, seed: int = 0) -> RenderSettings:
    """The variant's preset (intrinsics scaled as ``generate`` does), with its default background."""
    config = options.render_settings(variant, views=views, width=width, height=height, seed=seed)
    return config


def background_of(config: RenderSettings):
    from shapenetcoco.sources.backgrounds import open_source

    kind = (config.background or {}).get("kind", "white")
    return None if kind == "white" else open_source(kind)


def prepared(items, work: Path) -> list:
    """(item, PreparedMesh) for each item, prepared into ``work``."""
    out = []
    for item in items:
        src = work / "sources" / item.model_id
        out.append((item, prepare.prepare(item, work / "meshes" / item.model_id, src if item.procedural else None)))
    return out


def build(item, mesh, config: RenderSettings, raw: Path, background, overrides: dict | None = None):
    """(job, views meta, backgrounds) with ``overrides`` applied to ``job["render"]``."""
    job, meta, backgrounds = plan.build_job(item, mesh, config, str(raw), background)
    job["render"].update(overrides or {})
    return job, meta, backgrounds


def pin_to_one_core() -> int | None:
    """Pin this process (and the workers it starts afterwards) to its last allowed core;
    returns it. Timings of one-thread work then count one core's work, not the scheduler's."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def checkout(rev: str, folder: Path) -> Path:
    """Git revision ``rev`` of the package, its Blender scripts and manifests, extracted below
    ``folder`` (once) and laid out as the wheel installs them, so ``python -m
    shapenetcoco.cli`` run there, or its ``blender_scripts/worker.py``, uses only that
    revision's code. The repository's git state is not touched."""
    import subprocess
    import tarfile

    target = folder / f"checkout_{rev}"
    if not target.exists():
        archive = folder / f"{rev}.tar"
        subprocess.run(["git", "archive", "-o", str(archive), rev, "shapenetcoco", "blender_scripts", "manifests"],
                       cwd=ROOT, check=True)
        with tarfile.open(archive) as tar:
            tar.extractall(target)
        for sub in ("blender_scripts", "manifests"):  # subpackages in the wheel (pyproject package-dir)
            if (target / sub).is_dir():
                (target / "shapenetcoco" / sub).symlink_to(target / sub, target_is_directory=True)
    return target
