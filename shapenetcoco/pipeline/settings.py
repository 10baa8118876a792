"""Typed settings of a run, split by what they change.

- :class:`RenderSettings`: everything that shapes the data. It is recorded as the
  ``"config"`` of ``dataset.json`` (:meth:`RenderSettings.record`), a resumed run must
  match it, and it alone (with the instance key) decides every job.
- :class:`RunSettings`: how a run goes (workers, threads, pinning, timeout, device,
  executor, shard). It may change between runs of one dataset and is never recorded
  in the dataset, only in ``.logs/runs.jsonl``.

Both are frozen: built once from the command line (``options.py``), then only read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..geometry.cameras import Intrinsics
from .defaults import GENERATE
from .job import DEFAULTS

Range = tuple[float, float]
LIGHTING = ("auto", "camera", "environment")  # --lighting; environment needs panorama backgrounds
# --quality: render-quality keys put over the variant's preset ("default": the preset as it is);
# PSNR on the object's pixels against a 1024-sample render: benchmarks/README.md, "RGB quality"
QUALITY: dict[str, dict[str, Any]] = {
    "draft": {"samples": 8, "environment_samples": 0, "sampling_pattern": "tabulated_sobol"},  # blue noise loses at 8
    "default": {},
    "high": {"samples": 32, "environment_samples": 0, "denoise": "accurate", "environment_map": 1024,
             "sampling_pattern": "blue_noise"},
}
QUALITY_HELP = ("RGB render quality over the preset: draft 8 samples; default the preset (coco 14 samples with "
                "blue-noise sampling, 12 where the panorama lights the view; plain 16); high 32 samples, the "
                "accurate denoiser prefilter, blue-noise sampling, a finer panorama importance map. PSNR of the "
                "object's pixels against 1024 samples, 640x480: coco draft 33.0 dB, high 37.4 dB; plain 33.0, 37.2, "
                "41.4 dB; coco default 33.4 dB against 512 samples, 0.13 dB below the 16 samples it replaced. "
                "RGB time about 0.65x and 3x the default's (benchmarks/README.md). --samples and --denoise go "
                "over it.")


@dataclass(frozen=True)
class RenderSettings:
    """What shapes the data. Units: pixels for the camera, degrees for angles, bounding-box
    diagonals for ``distance``; every field is recorded in ``dataset.json``."""

    variant: str                 # preset name (manifests/variants/<variant>.json)
    views: int                   # views per instance
    width: int                   # image size, pixels
    height: int
    fx: float                    # pinhole intrinsics, pixels; OpenCV: pixel centres at integers
    fy: float
    cx: float
    cy: float
    azimuth: Range               # camera azimuth [lo, hi), degrees
    elevation: Range             # camera elevation [lo, hi), degrees
    distance: Range              # camera distance [lo, hi), bounding-box diagonals (lo == hi: fixed)
    jitter: float                # look-at offset, fraction of the room the bounding sphere leaves
    samples: int                 # Cycles samples of the shaded RGB render
    denoise: str                 # OpenImageDenoise prefilter: fast | accurate | none
    max_bounces: int             # Cycles light bounces of the RGB render
    layers: int                  # peeling layers written besides the first and last hit
    world: dict                  # {"color": [r, g, b], "strength": s} of the world shader
    light_variation: float       # sigma of the lights' random direction and log-energy
    lights: tuple[dict, ...]     # camera-relative area lights: direction, energy, size, distance
    denoise_quality: str = DEFAULTS["render.denoise_quality"]  # OpenImageDenoise quality: high | balanced | fast
    denoise_passes: str = DEFAULTS["render.denoise_passes"]  # denoiser guides: albedo_normal | albedo | none
    adaptive_threshold: float = DEFAULTS["render.adaptive_threshold"]  # Cycles adaptive sampling noise threshold (0: off)
    crop: bool = DEFAULTS["render.crop"]  # render only the object's projected box (+ margin), full-size output
    sampling_pattern: str = DEFAULTS["render.sampling_pattern"]  # Cycles sampling pattern: tabulated_sobol | blue_noise
    light_tree: bool = DEFAULTS["render.light_tree"]  # Cycles light tree (one panorama alone gains nothing from it)
    environment_map: int = DEFAULTS["render.environment_map"]  # importance map width of a panorama that lights the object
    environment_samples: int = DEFAULTS["render.environment_samples"]  # samples of a view the panorama lights (0: samples)
    quality: str = GENERATE["quality"]  # --quality level applied over the preset (QUALITY)
    background: dict = field(default_factory=lambda: {"kind": "white"})  # the source, described
    seed: int = GENERATE["seed"]  # seed of every random choice
    half: bool = False           # half floats in Layers.exr
    engine: str = DEFAULTS["render.engine"]  # renderer of the RGB images: cycles | eevee
    peel_colour: str = DEFAULTS["render.peel_colour"]  # Color_01 / peel_01: albedo | shaded (the last hit as lit)
    lighting: str = GENERATE["lighting"]  # auto | camera (the camera-relative lights) | environment (the panorama)
    source: dict = field(default_factory=lambda: {"kind": "procedural"})  # where the meshes come from
    split: dict = field(default_factory=dict)   # how instances were assigned to splits

    @classmethod
    def from_preset(cls, preset: dict, **overrides: Any) -> "RenderSettings":
        """Settings from a preset dict (``defaults.load_preset``) with fields replaced."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(preset) - known)
        if unknown:
            raise ValueError(f"preset {preset.get('variant')!r} has unknown keys: {', '.join(unknown)}")
        values = dict(preset, **overrides)
        for key in ("azimuth", "elevation", "distance"):
            values[key] = tuple(values[key])
        values["lights"] = tuple(dict(light) for light in values.get("lights", ()))
        if isinstance(values.get("background"), str):  # a preset names its default source
            values["background"] = {"kind": values["background"]}
        return cls(**values)

    @classmethod
    def from_record(cls, record: dict) -> "RenderSettings":
        """The settings recorded in a dataset.json's ``"config"``."""
        return cls.from_preset(record)

    def replace(self, **changes: Any) -> "RenderSettings":
        return dataclasses.replace(self, **changes)

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(int(self.width), int(self.height), float(self.fx), float(self.fy),
                          float(self.cx), float(self.cy))

    def record(self) -> dict:
        """JSON-able dict: ``dataset.json``'s ``"config"``. ``peel_colour`` is recorded where it is
        not the default (albedo): a config without it, as every dataset made before the option,
        is albedo."""
        out = dataclasses.asdict(self)
        for key in ("azimuth", "elevation", "distance", "lights"):
            out[key] = list(out[key])
        if out["peel_colour"] == DEFAULTS["render.peel_colour"]:
            del out["peel_colour"]
        return out


@dataclass(frozen=True)
class RunSettings:
    """How a run goes; nothing here changes a file of the dataset."""

    out: Path
    workers: int = 1                  # Blender processes (local) or actors (Ray; 0: one per cluster CPU)
    threads: int = 1                  # Cycles threads per worker
    pin: bool = True                  # pin local workers to cores of their own when they fit
    timeout: float = GENERATE["timeout"]  # seconds per phase of an instance (mesh preparation, render)
    memory_limit_mb: int | None = None  # address-space cap per worker and mesh helper
    device: str = GENERATE["device"]  # cpu | cuda | optix | auto
    gpus: tuple = ()                  # GPU names/indices, one per local worker in turn
    executor: str = GENERATE["executor"]  # local | ray
    ray_address: str | None = None
    shard: tuple[int, int] | None = None  # (index, count) of --shard I/N
    progress: bool = True

    def replace(self, **changes: Any) -> "RunSettings":
        return dataclasses.replace(self, **changes)

    def log_record(self) -> dict:
        """What ``.logs/runs.jsonl`` keeps of a run."""
        return {"workers": self.workers, "threads": self.threads, "pin": self.pin, "executor": self.executor,
                "device": self.device}
