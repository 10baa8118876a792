"""Jobs: everything random about an instance is decided here, so a job file fully
determines its images.

The job is the JSON contract read by ``blender_scripts/worker.py``; its schema, with
every key and unit, is ``shapenetcoco/pipeline/job.py``, and a job is checked against it
here, when planned, as well as in the worker. Render threads are not part of a job
(they change speed, not images): the worker takes them from the environment.

Random streams are separate per purpose (cameras, lights, backgrounds) and
seeded from (seed, instance key), so the result of an instance does not
depend on which other instances are in the run, on their order or on the
number of workers.
"""

from __future__ import annotations

import hashlib

import numpy as np

from ..geometry import cameras
from .job import DEFAULTS, JOB_VERSION, check_job
from ..meshes.prepare import PreparedMesh
from .settings import RenderSettings
from ..sources.items import MeshItem


def stream(seed: int, key: str, purpose: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}/{key}/{purpose}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "big"))


def lighting_mode(settings: RenderSettings) -> str:
    """``"environment"`` (the panorama lights the object) or ``"camera"`` (the preset's
    camera-relative lights); ``auto`` picks the panorama when the backgrounds are panoramas."""
    mode = settings.lighting
    if mode == "auto":
        return "environment" if (settings.background or {}).get("kind") == "panoramas" else "camera"
    return mode


def environment(background, spec: dict, world_to_camera: np.ndarray) -> dict:
    """The job's ``environment`` of a view whose background is the panorama view ``spec``.

    The background shows the panorama in direction ``C @ d_cam`` for a camera direction
    ``d_cam`` (``C``: the spec's camera-to-panorama rotation); a world direction ``d`` is
    ``R_w2c @ d`` in the camera, so Blender's world must look the panorama up in direction
    ``C @ R_w2c @ d``: the object is lit by the panorama the camera sees behind it.
    """
    from ..sources.backgrounds.projection import camera_to_panorama

    rotation = camera_to_panorama(spec["yaw_deg"], spec["pitch_deg"], spec["roll_deg"]) @ world_to_camera[:3, :3]
    return {"path": str(background.root / spec["path"]), "rotation": rotation.tolist(),
            "strength": float(spec["exposure"])}


def planned_views(settings: RenderSettings, key: str, centre, diagonal: float) -> list[dict]:
    """What the seed decides about each view of instance ``key`` apart from its background:
    ``{"K", "world_to_camera", "lights", "azimuth", "elevation", "distance",
    "distance_normalised"}`` per view (``K`` (3, 3) and ``world_to_camera`` (4, 4) as nested
    lists; angles in degrees, distance in the mesh's units). ``centre`` (3,) and ``diagonal``
    are the mesh's NOCS box. verify calls it again to check a dataset's jobs and cameras
    against its dataset.json."""
    seed = int(settings.seed)
    intr = settings.intrinsics
    cam_rng = stream(seed, key, "cameras")
    light_rng = stream(seed, key, "lights")
    out = []
    for _ in range(int(settings.views)):
        cam = cameras.sample_view(cam_rng, intr, settings, diagonal, centre)
        lights = cameras.lights_for_view(light_rng, cam["world_to_camera"], cam["distance"], diagonal, settings)
        out.append({"K": intr.K.tolist(), "world_to_camera": cam["world_to_camera"].tolist(), "lights": lights,
                    **{k: cam[k] for k in ("azimuth", "elevation", "distance", "distance_normalised")}})
    return out


def render_section(settings: RenderSettings, key: str, distances: list[float], diagonal: float,
                   device: str) -> dict:
    """The job's ``render`` object of instance ``key`` whose views lie at ``distances``."""
    intr = settings.intrinsics
    render_seed = int.from_bytes(hashlib.sha256(f"{int(settings.seed)}/{key}/render".encode()).digest()[:4], "big")
    render = {"width": intr.width, "height": intr.height, "samples": int(settings.samples),
            "denoise": settings.denoise, "max_bounces": int(settings.max_bounces),
            "denoise_quality": settings.denoise_quality, "denoise_passes": settings.denoise_passes,
            "adaptive_threshold": float(settings.adaptive_threshold), "crop": bool(settings.crop),
            "sampling_pattern": settings.sampling_pattern, "light_tree": bool(settings.light_tree),
            "environment_map": int(settings.environment_map),
            "environment_samples": int(settings.environment_samples),
            "layers": int(settings.layers), "seed": render_seed, "rgb": True,
            "engine": settings.engine, "device": device,
            # every surface point lies within half a diagonal of the box centre
            "clip_start": max(min(distances) - 0.6 * diagonal, 1e-4 * diagonal),
            "clip_end": max(distances) + 0.6 * diagonal}
    if settings.peel_colour != DEFAULTS["render.peel_colour"]:  # the default's jobs as before the option
        render["peel_colour"] = settings.peel_colour
    return render


def build_job(item: MeshItem, mesh: PreparedMesh, settings: RenderSettings, raw_dir: str,
              background=None, *, device: str = DEFAULTS["render.device"]) -> tuple[dict, list[dict], list]:
    """The job of one instance, per-view metadata, and per-view background images.

    Returns (job, views_meta, backgrounds) where views_meta[i] holds the
    sampled azimuth/elevation/distance, the background spec ({"kind": "white"} for
    white) and the view's warnings (a list, empty when none), all JSON-able,
    and backgrounds[i] is the view's background (a ``DeferredBackground``: made at the
    composite, where the object leaves it uncovered) or None (white).
    """
    intr = settings.intrinsics
    bg_rng = stream(int(settings.seed), item.key, "backgrounds")
    views, meta, images = [], [], []
    mode = lighting_mode(settings)
    planned = planned_views(settings, item.key, mesh.centre, mesh.diagonal)
    for index, cam in enumerate(planned):
        views.append({"index": index, "K": cam["K"], "world_to_camera": cam["world_to_camera"],
                      "lights": cam["lights"]})
        view_meta = {k: cam[k] for k in ("azimuth", "elevation", "distance", "distance_normalised")}
        image, view_meta["background"], view_meta["warnings"] = None, {"kind": "white"}, []
        if background is not None:
            spec, image, warnings = background.choose_loaded(bg_rng, intr.width, intr.height, intrinsics=intr,
                                                                 defer=True)
            view_meta["background"] = spec
            view_meta["warnings"] = list(warnings)
        view_meta["lighting"] = {"mode": "camera", "lights": len(cam["lights"])}
        if mode == "environment":
            env = environment(background, view_meta["background"], np.array(cam["world_to_camera"]))
            views[-1]["environment"], views[-1]["lights"] = env, []
            view_meta["lighting"] = {"mode": "environment", "panorama": view_meta["background"]["path"],
                                     "world_to_panorama": env["rotation"], "strength": env["strength"]}
        meta.append(view_meta)
        images.append(image)
    job = {
        "version": JOB_VERSION,
        "key": item.key,
        "mesh": {"path": str(mesh.obj_path)},
        "nocs": {"centre": [float(x) for x in mesh.centre], "diagonal": float(mesh.diagonal)},
        "render": render_section(settings, item.key, [c["distance"] for c in planned], mesh.diagonal, device),
        "world": dict(settings.world),
        "views": views,
        "raw_dir": str(raw_dir),
    }
    check_job(job)
    return job, meta, images
