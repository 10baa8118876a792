"""The job: the JSON contract between the driver and ``blender_scripts/worker.py``.

Pure Python, standard library only: the worker imports this module before it
touches a job, the driver (``shapenetcoco/pipeline/plan.py``) writes jobs of this
schema, and tests check both against it. One job describes one instance (one
mesh, all its views); everything random is decided by the driver, so a job
file fully determines the worker's outputs.

Schema (version 1). "Mesh units" are the coordinates of the OBJ file, which
are also Blender's world coordinates (the worker resets the importer's axis
conversion). Keys marked *optional* may be left out; the worker then uses the
default given, from :data:`DEFAULTS` (the one table of them: :func:`with_defaults` fills a
job with it before the worker reads it).

``version`` (int, required)
    ``JOB_VERSION``; any other value is refused.
``key`` (str, optional)
    ``"<synset>/<model_id>"`` of the instance. Written by the driver for
    people reading a job; the worker does not read it and it is not checked.
``mesh`` (object, required)
    ``path`` (str): absolute path of the prepared OBJ (must be a file). The copy kept in
    ``OUT/jobs/`` names the mesh portably instead (``build.portable_mesh_path``): for a mesh
    the dataset carries, its OBJ below ``sources/`` (relative to OUT); else the input file the
    OBJ was prepared from, as read (a PLY or GLB, before ``--up``/``--front``), named as the
    manifest's ``source`` names it (its root as given on the command line, relative to where
    the command ran, and the file below it).
``nocs`` (object, required): the NOCS frame, ``nocs = (p - centre) / diagonal + 0.5``.
    ``centre`` (3 numbers, mesh units): centre of the mesh's bounding box.
    ``diagonal`` (number > 0, mesh units): length of the bounding box's diagonal.
``render`` (object, required)
    ``width``, ``height`` (int, 1..16384, pixels): image size.
    ``samples`` (int, 1..65536): Cycles samples of the shaded RGB render
    (EEVEE: TAA render samples). The peel renders always take one sample.
    ``layers`` (int, 1..64): number of depth-peel layers written as
    ``nocs_k`` / ``depth_k`` (the last hit is written in any case).
    ``seed`` (int, 0..2**32-1): Cycles seed (the worker uses ``seed % 2**31``).
    ``max_bounces`` (int, 0..1024, optional, default 4): Cycles total
    bounces of the shaded render (diffuse and glossy are capped at 2,
    transmission at 4).
    ``denoise`` (``"fast"`` | ``"accurate"`` | ``"none"``, optional, default
    "fast"): OpenImageDenoise prefilter of the shaded render, or none.
    ``denoise_quality`` (``"high"`` | ``"balanced"`` | ``"fast"``, optional, default
    "high"): OpenImageDenoise's quality mode.
    ``denoise_passes`` (``"albedo_normal"`` | ``"albedo"`` | ``"none"``, optional,
    default "albedo_normal"): the guide passes the denoiser reads besides the colour.
    ``adaptive_threshold`` (number in [0, 1], optional, default 0.0): Cycles adaptive
    sampling's noise threshold (0: off, every pixel gets ``samples``);
    ``adaptive_min_samples`` (int, 0..65536, optional, default 0, Cycles' automatic).
    ``light_tree`` (bool, optional, default true): Cycles' light tree.
    ``sampling_pattern`` (``"tabulated_sobol"`` | ``"blue_noise"`` | ``"automatic"``,
    optional, default "tabulated_sobol"): Cycles' sampling pattern.
    ``environment_map`` (int, 16..8192, optional, default 512): width of the importance
    map of a panorama that lights the object (``views[].environment``).
    ``environment_samples`` (int, 0..65536, optional, default 0): Cycles samples of a
    view a panorama lights, where the scene turns (``turn_scene``; 0: ``samples``).
    ``turn_scene`` (bool, optional, default true): a view a panorama lights draws the
    mesh, camera and lights in the panorama's frame, so that the world and its importance
    map stay the same across the views sharing a panorama (a view without lights: meshes
    of up to 250,000 triangles; false: the world's look-up turns instead, as before the
    option).
    ``crop`` (bool, optional, default false): render (and denoise) only the pixels of
    the box the mesh's projected vertices span, grown by ``crop_margin`` (int pixels,
    0..4096, optional, default 8) for the shaded render and by 1 for the peel renders;
    the raw EXRs stay full size, zero outside the box.
    ``engine`` (``"cycles"`` | ``"eevee"``, optional, default "cycles"):
    engine of the shaded RGB; the peel maps always come from Cycles.
    ``device`` (``"cpu"`` | ``"cuda"`` | ``"optix"`` | ``"auto"``, optional,
    default "cpu"): Cycles device; ``auto`` tries OptiX, then CUDA, then
    the CPU; a named GPU kind that is absent fails the job.
    ``rgb`` (bool, optional, default true): render the shaded RGB
    (``rgb_<view>.exr``); false writes only the peel maps.
    ``peel`` (bool, optional, default true): render the peel maps
    (``peel_<view>.exr``); false writes only the shaded RGB (benchmarks).
    ``peel_mode`` (``"portal"`` | ``"two_pass"`` | ``"per_layer"``, optional, default
    "portal"): ``portal`` is the production peel (one render per view, the last
    hit found by sending each ray back from a sphere around the scene,
    ``blender_scripts/peel.py``); ``two_pass`` the earlier one (a second render reads
    the hit count back through an image); ``per_layer`` the naive
    one-render-per-layer baseline of ``benchmarks/view_phases.py``
    (``blender_scripts/baseline_peel.py``), same maps, much slower.
    ``peel_colour`` (``"albedo"`` | ``"shaded"``, optional, default "albedo"): what the
    ``albedo_last`` channels of ``peel_<view>.exr`` hold: the albedo at the last hit (the
    material's Base Color), or its shaded colour: a Cycles render of the view with its own
    lights and world, the samples and denoiser of the RGB, in which every surface whose
    camera depth lies in front of the pixel's last hit is transparent to every ray (shadow
    rays included), written un-premultiplied (``blender_scripts/shade.py``).
    Needs ``peel`` and the ``portal`` peel.
    ``clip_start`` (number > 0, mesh units): camera near clip.
    ``clip_end`` (number > clip_start, mesh units): camera far clip.
``world`` (object, optional, default {}): the constant world background.
    ``color`` (3 numbers, linear RGB, optional, default [1.0, 1.0, 1.0]).
    ``strength`` (number >= 0, optional, default 0.5).
``views`` (non-empty list of objects, required), each:
    ``index`` (int, 0..10**8): view number; names the outputs
    (``rgb_<4-digit index>.exr``, ``peel_<4-digit index>.exr``).
    ``K`` (3x3 numbers, pixels): OpenCV intrinsics, pixel centres at
    integers; ``fx = fy >= 1``, no skew, last row ``0 0 1``, principal point
    within ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.
    ``world_to_camera`` (4x4 numbers, mesh units): rigid transform from the
    world to the OpenCV camera (x right, y down, z forward), last row
    ``0 0 0 1``.
    ``lights`` (list, optional, default []): area lights of this view's
    shaded render, each ``matrix_world`` (4x4 numbers: the Blender light
    object's transform in world coordinates, emitting along its local -z),
    ``energy`` (number >= 0, watts), ``size`` (number >= 0, mesh units: side of
    the square area light), ``color`` (3 numbers, linear RGB, optional,
    default [1.0, 1.0, 1.0]).
    ``environment`` (object, optional): light this view's shaded render with an
    equirectangular HDR panorama instead of the world colour: ``path`` (str: an EXR
    file, Blender's equirectangular convention), ``rotation`` (3x3 numbers: the
    panorama is looked up in direction ``rotation @ d`` for a world direction ``d``)
    and ``strength`` (number >= 0: linear multiplier of the panorama's radiance).
``raw_dir`` (str, required): folder (created if missing) where the worker
    writes ``rgb_*.exr`` and ``peel_*.exr`` (see ``blender_scripts/worker.py``).

Render threads, core pinning and memory limits are not part of a job (they
change speed, not images): the worker takes them from the environment
(``SHAPENETCOCO_THREADS``, ``SHAPENETCOCO_PIN_CORES``, ``SHAPENETCOCO_MEMORY_MB``).

``check_job(job)`` raises ``JobError`` naming the first field that is missing,
of the wrong type or out of range, so a hand-edited or corrupted job fails
with a clear message instead of a Blender traceback or a silent wrong render.
Unknown keys are ignored.
"""

from __future__ import annotations

import json
import math
import os

from ..errors import UserError

JOB_VERSION = 1

DEVICES = ("cpu", "cuda", "optix", "auto")
ENGINES = ("cycles", "eevee")
DENOISERS = ("fast", "accurate", "none")
PEEL_MODES = ("portal", "two_pass", "per_layer")
PEEL_COLOURS = ("albedo", "shaded")  # generate --peel-colour: what Color_01 / peel_01 hold
DENOISE_QUALITIES = ("high", "balanced", "fast")
DENOISE_PASSES = ("albedo_normal", "albedo", "none")
SAMPLING_PATTERNS = ("tabulated_sobol", "blue_noise", "automatic")


# ---------------------------------------------------------------- defaults
#
# The value of each optional key when a job leaves it out, as a JSON value: "render.<key>",
# "world.<key>", "views[].<key>", "views[].lights[].<key>". The worker reads a job only
# after :func:`with_defaults`; the driver's settings (``settings.RenderSettings``) take
# their defaults for these keys from here too.

DEFAULTS = {
    "render.max_bounces": 4,
    "render.denoise": "fast",
    "render.denoise_quality": "high",
    "render.denoise_passes": "albedo_normal",
    "render.adaptive_threshold": 0.0,
    "render.adaptive_min_samples": 0,
    "render.light_tree": True,
    "render.sampling_pattern": "tabulated_sobol",
    "render.environment_map": 512,
    "render.environment_samples": 0,
    "render.turn_scene": True,
    "render.crop": False,
    "render.crop_margin": 8,
    "render.engine": "cycles",
    "render.device": "cpu",
    "render.rgb": True,
    "render.peel": True,
    "render.peel_mode": "portal",
    "render.peel_colour": "albedo",
    "world": {},
    "world.color": [1.0, 1.0, 1.0],
    "world.strength": 0.5,
    "views[].lights": [],
    "views[].lights[].color": [1.0, 1.0, 1.0],
}


def default(key: str):
    """A fresh copy of :data:`DEFAULTS` ``[key]`` (lists and dicts are not shared)."""
    return json.loads(json.dumps(DEFAULTS[key]))


def with_defaults(job: dict) -> dict:
    """A copy of a checked job with every optional key present (:data:`DEFAULTS`)."""
    job = json.loads(json.dumps(job))
    render = job["render"]
    for key in DEFAULTS:
        if key.startswith("render."):
            render.setdefault(key[len("render."):], default(key))
    world = job.setdefault("world", default("world"))
    for key in ("color", "strength"):
        world.setdefault(key, default(f"world.{key}"))
    for view in job["views"]:
        for light in view.setdefault("lights", default("views[].lights")):
            light.setdefault("color", default("views[].lights[].color"))
    return job


# ---------------------------------------------------------------- raw outputs
#
# What the worker writes into ``raw_dir`` and ``pipeline/composite.py`` reads back: per view
# ``rgb_<4-digit index>.exr`` (RGBA, premultiplied linear, film transparent) and
# ``peel_<4-digit index>.exr``, whose channel groups are the peel render's AOVs: a "VALUE"
# AOV is one channel ``<name>.X``, a "COLOR" AOV three, ``<name>.R/G/B``.

RAW_RGB = "rgb"
RAW_PEEL = "peel"
RAW_BOX_SUFFIX = ".box"  # beside a raw render of the object's box only: "[x0, y0, x1, y1]"
PASS_HITS = "hits"                # number of surfaces along the pixel's ray
PASS_NOCS_LAST = "nocs_last"      # NOCS, view depth and albedo of the last hit
PASS_DEPTH_LAST = "depth_last"
PASS_ALBEDO_LAST = "albedo_last"  # with render.peel_colour "shaded": the shaded colour of the last hit


def raw_name(kind: str, index: int) -> str:
    """File name of view ``index``'s raw render of ``kind`` (:data:`RAW_RGB`, :data:`RAW_PEEL`)."""
    return f"{kind}_{index:04d}.exr"


def layer_pass(what: str, k: int) -> str:
    """AOV name of peel layer ``k`` (0 = the first hit) of ``what``: nocs, depth or albedo."""
    return f"{what}_{k}"


def peel_passes(layers: int, albedo_layers: bool = False) -> list[tuple[str, str]]:
    """(AOV name, "VALUE" | "COLOR") of a peel render with ``layers`` layers; ``albedo_layers``
    adds each layer's albedo (the one-render peel fills the last hit from them where needed)."""
    names = [(PASS_HITS, "VALUE"), (PASS_NOCS_LAST, "COLOR"), (PASS_DEPTH_LAST, "VALUE"), (PASS_ALBEDO_LAST, "COLOR")]
    for k in range(layers):
        names += [(layer_pass("nocs", k), "COLOR"), (layer_pass("depth", k), "VALUE")]
        if albedo_layers:
            names.append((layer_pass("albedo", k), "COLOR"))
    return names


class JobError(UserError, ValueError):
    """A job file that breaks the schema: the message names the field."""


def _number(job_field: str, value, lo=-math.inf, hi=math.inf, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise JobError(f"{job_field}: expected a number, got {value!r}")
    if not math.isfinite(value) or not lo <= value <= hi:
        raise JobError(f"{job_field}: {value!r} is outside [{lo}, {hi}]")
    if integer and int(value) != value:  # finite here: int() cannot fail
        raise JobError(f"{job_field}: expected an integer, got {value!r}")
    return value


def _matrix(job_field: str, value, rows: int, cols: int):
    if not isinstance(value, list) or len(value) != rows or any(
            not isinstance(r, list) or len(r) != cols for r in value):
        raise JobError(f"{job_field}: expected a {rows}x{cols} list of lists")
    for i, row in enumerate(value):
        for j, x in enumerate(row):
            _number(f"{job_field}[{i}][{j}]", x)
    return value


def _vector3(job_field: str, value):
    if not isinstance(value, list) or len(value) != 3:
        raise JobError(f"{job_field}: expected 3 numbers")
    for i, x in enumerate(value):
        _number(f"{job_field}[{i}]", x)
    return value


def _get(mapping, key, where):
    if not isinstance(mapping, dict) or key not in mapping:
        raise JobError(f"{where}{key}: missing")
    return mapping[key]


def _environment(where: str, env) -> None:
    if not isinstance(env, dict):
        raise JobError(f"{where[:-1]}: expected a JSON object")
    path = _get(env, "path", where)
    if not isinstance(path, str) or not os.path.isfile(path):
        raise JobError(f"{where}path: {path!r} is not a file")
    R = _matrix(where + "rotation", _get(env, "rotation", where), 3, 3)
    for i in range(3):
        for j in range(3):
            if abs(sum(R[i][k] * R[j][k] for k in range(3)) - (1.0 if i == j else 0.0)) > 1e-6:
                raise JobError(f"{where}rotation: not a rotation matrix")
    _number(where + "strength", _get(env, "strength", where), 0)


def _optional(render: dict, key: str):
    """``render[key]``, or its default when the job leaves it out."""
    return render.get(key, DEFAULTS[f"render.{key}"])


def check_job(job) -> None:
    if not isinstance(job, dict):
        raise JobError("job: expected a JSON object")
    if _get(job, "version", "") != JOB_VERSION:
        raise JobError(f"version: unsupported job version {job.get('version')!r} (expected {JOB_VERSION})")
    path = _get(_get(job, "mesh", ""), "path", "mesh.")
    if not isinstance(path, str) or not os.path.isfile(path):
        raise JobError(f"mesh.path: {path!r} is not a file")
    nocs = _get(job, "nocs", "")
    _vector3("nocs.centre", _get(nocs, "centre", "nocs."))
    _number("nocs.diagonal", _get(nocs, "diagonal", "nocs."), lo=1e-12)
    render = _get(job, "render", "")
    width = _number("render.width", _get(render, "width", "render."), 1, 16384, integer=True)
    height = _number("render.height", _get(render, "height", "render."), 1, 16384, integer=True)
    _number("render.samples", _get(render, "samples", "render."), 1, 65536, integer=True)
    _number("render.layers", _get(render, "layers", "render."), 1, 64, integer=True)
    _number("render.seed", _get(render, "seed", "render."), 0, 2**32 - 1, integer=True)
    _number("render.max_bounces", _optional(render, "max_bounces"), 0, 1024, integer=True)
    if _optional(render, "device") not in DEVICES:
        raise JobError(f"render.device: {render.get('device')!r} is not cpu, cuda, optix or auto")
    if _optional(render, "engine") not in ENGINES:
        raise JobError(f"render.engine: {render.get('engine')!r} is not cycles or eevee")
    if _optional(render, "denoise") not in DENOISERS:
        raise JobError(f"render.denoise: {render.get('denoise')!r} is not fast, accurate or none")
    for key in ("rgb", "peel", "crop", "light_tree", "turn_scene"):
        if not isinstance(_optional(render, key), bool):
            raise JobError(f"render.{key}: expected true or false, got {render.get(key)!r}")
    for key, choices in (("peel_mode", PEEL_MODES), ("peel_colour", PEEL_COLOURS),
                         ("denoise_quality", DENOISE_QUALITIES), ("denoise_passes", DENOISE_PASSES),
                         ("sampling_pattern", SAMPLING_PATTERNS)):
        if _optional(render, key) not in choices:
            raise JobError(f"render.{key}: {render.get(key)!r} is not {', '.join(choices[:-1])} or {choices[-1]}")
    if _optional(render, "peel_colour") == "shaded" and _optional(render, "peel_mode") != "portal":
        raise JobError(f"render.peel_colour: shaded needs peel_mode portal, not {render.get('peel_mode')!r}")
    _number("render.crop_margin", _optional(render, "crop_margin"), 0, 4096, integer=True)
    _number("render.environment_map", _optional(render, "environment_map"), 16, 8192, integer=True)
    _number("render.environment_samples", _optional(render, "environment_samples"), 0, 65536, integer=True)
    _number("render.adaptive_threshold", _optional(render, "adaptive_threshold"), 0, 1)
    _number("render.adaptive_min_samples", _optional(render, "adaptive_min_samples"), 0, 65536, integer=True)
    near = _number("render.clip_start", _get(render, "clip_start", "render."), 1e-12)
    _number("render.clip_end", _get(render, "clip_end", "render."), near * (1 + 1e-9))
    world = job.get("world", DEFAULTS["world"])
    if not isinstance(world, dict):
        raise JobError("world: expected a JSON object")
    if "color" in world:
        _vector3("world.color", world["color"])
    if "strength" in world:
        _number("world.strength", world["strength"], 0)
    views = _get(job, "views", "")
    if not isinstance(views, list) or not views:
        raise JobError("views: expected a non-empty list")
    for n, view in enumerate(views):
        where = f"views[{n}]."
        _number(where + "index", _get(view, "index", where), 0, 10**8, integer=True)
        K = _matrix(where + "K", _get(view, "K", where), 3, 3)
        if K[0][0] < 1 or abs(K[0][0] - K[1][1]) > 1e-9 * K[0][0] or K[0][1] != 0 or K[2] != [0, 0, 1]:
            raise JobError(f"{where}K: expected fx = fy >= 1, no skew, last row 0 0 1")
        if not (-0.5 <= K[0][2] <= width - 0.5 and -0.5 <= K[1][2] <= height - 0.5):
            raise JobError(f"{where}K: principal point outside the image")
        T = _matrix(where + "world_to_camera", _get(view, "world_to_camera", where), 4, 4)
        R = [row[:3] for row in T[:3]]
        for i in range(3):
            for j in range(3):
                dot = sum(R[i][k] * R[j][k] for k in range(3))
                if abs(dot - (1.0 if i == j else 0.0)) > 1e-6:
                    raise JobError(f"{where}world_to_camera: not a rigid transform")
        if T[3] != [0, 0, 0, 1]:
            raise JobError(f"{where}world_to_camera: last row must be 0 0 0 1")
        lights = view.get("lights", DEFAULTS["views[].lights"])
        if not isinstance(lights, list):
            raise JobError(f"{where}lights: expected a list")
        for m, light in enumerate(lights):
            lw = f"{where}lights[{m}]."
            _matrix(lw + "matrix_world", _get(light, "matrix_world", lw), 4, 4)
            _number(lw + "energy", _get(light, "energy", lw), 0)
            _number(lw + "size", _get(light, "size", lw), 0)
            if "color" in light:
                _vector3(lw + "color", light["color"])
        if "environment" in view:
            _environment(where + "environment.", view["environment"])
    raw = _get(job, "raw_dir", "")
    if not isinstance(raw, str) or not raw:
        raise JobError("raw_dir: expected a folder path")
