"""Blender worker: renders the views of one instance per job, many jobs per process.

Runs with the ``bpy`` module (Blender 5.0.1 as a Python module)::

    python blender_scripts/worker.py            # jobs read from stdin, one JSON path per line

For each job path the worker renders every view and answers on the protocol
stream with one JSON line: ``{"job": path, "ok": true, "timings": {...}}`` or
``{"job": path, "ok": false, "error": "..."}``.  An empty line or EOF ends the
worker. Started by the driver (``shapenetcoco/pipeline/blender.py``), the protocol has
pipes of its own (``SHAPENETCOCO_PROTOCOL_FDS``), opened by a ``{"ready": true}`` line
once ``bpy`` is imported, and everything Blender prints goes to the log; run by hand, job
paths come on stdin and answers on the process's original stdout (Blender's own output
is sent to stderr).  The job format is documented and checked in ``shapenetcoco/pipeline/job.py``;
everything random is decided by the driver (``shapenetcoco/pipeline/plan.py``), so a job
file fully determines its outputs.

Outputs, all in the job's ``raw_dir`` (uncompressed EXR, read back by
``shapenetcoco/pipeline/composite.py`` and turned into the dataset files; always full size):

- ``rgb_<4-digit view>.exr``: shaded Cycles render, RGBA float, premultiplied linear
  (film transparent), one per view.
- ``peel_<4-digit view>.exr``: the depth-peeling AOVs: ``hits``, ``nocs_k`` /
  ``depth_k`` for the first ``layers`` hits, ``nocs_last``, ``depth_last``,
  ``albedo_last`` (the last hit along each pixel's ray, whatever the number of hits).

With ``render.crop`` (the presets) both renders cover only the box that the mesh's
projected vertices span (grown by ``crop_margin`` pixels for the shaded render, whose
pixel filter and denoiser look beyond a pixel, and by one pixel for the peel, which
traces one ray through each pixel centre): Blender renders that border, cropped, and the
worker pastes it into a full-size image, zero outside, before writing the raw EXR.
Cycles draws the same samples for a pixel whatever the border, so the pixels are those
of the whole image (the denoised RGB differs only by the denoiser's missing context
beyond the margin).

Depth peeling (docs/design.md, "Depth peeling in Cycles"; ``peel.py``): all materials
become transparent surfaces carrying shader AOVs; with zero light bounces and many
transparent bounces a pixel's single path visits every surface along the ray, and AOVs
sum over the visited surfaces, so each layer's AOV is gated on Light Path "Transparent
Depth" == k, and a constant-1 AOV sums to the hit count. The last hit (``peel_mode``):

- ``portal`` (default): one render per view. A sphere around the scene sends each ray
  that met the mesh back along itself (Ray Portal BSDF); on the way back the first
  surface is the last hit, where a holdout ends the path. Rays whose returning copy,
  a float rounding off the outgoing ray, misses a grazing silhouette take the deepest
  first layer (``peel_misses`` in the timings).
- ``two_pass``: the first render's hit count is read back through an image texture in
  window coordinates by a second render, gated on Transparent Depth == count - 1.

The shaded peeled colour (``peel_colour: "shaded"``, ``shade.py``): after the peel, one
more render per view with the RGB's lights, world, samples and denoiser, in which every
material is transparent (to every ray, so to shadow rays too) where the shading point lies
in front of the pixel's last hit (``peel.build_shaded_material``: its camera depth below a
threshold map made from the peel's ``depth_last``, read back in Window coordinates) and
shades as before elsewhere; its colour, un-premultiplied, replaces ``albedo_last`` in the
peel EXR (the mask's pixels; zero elsewhere).

Only the camera and the border change between the peel renders of a job, so Cycles
builds the peel BVH once. The shaded renders change the lighting per view; a panorama
is chosen by values in the world shader (``scene_setup.setup_world``), not by assigning
an image, which would rebuild the BVH.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import sys
import time
import traceback


HERE = os.path.dirname(os.path.abspath(__file__))
# this folder (pinning, scene_setup, baseline_peel); run from a source checkout, also the
# checkout, so that the worker uses the shapenetcoco package beside it. Installed, this
# folder is shapenetcoco/blender_scripts/ and the package is importable as it is (its parent
# need not go on sys.path).
sys.path.insert(0, HERE)
_CHECKOUT = os.path.dirname(HERE)
if os.path.isfile(os.path.join(_CHECKOUT, "shapenetcoco", "__init__.py")):
    sys.path.insert(1, _CHECKOUT)
from pinning import claim_cores  # noqa: E402

# before import bpy: TBB and Blender size their thread pools from the affinity mask (see pinning.py)
PINNED_CORES = claim_cores()
import bpy  # noqa: E402

import numpy as np  # noqa: E402
from mathutils import Matrix  # noqa: E402

from shapenetcoco.dataset.exr import read_channels, write_channels, write_grey_rgb  # noqa: E402
from shapenetcoco.pipeline.job import (  # noqa: E402,F401
    PASS_ALBEDO_LAST, PASS_DEPTH_LAST, PASS_HITS, PASS_NOCS_LAST, RAW_BOX_SUFFIX, RAW_PEEL, RAW_RGB, check_job, layer_pass,
    peel_passes,
    raw_name, with_defaults,
)
from peel import build_peel_material, build_portal_material, make_catcher  # noqa: E402
from scene_setup import (  # noqa: E402
    reset_scene,
    setup_render,
    setup_device,
    set_rgb_engine,
    set_shading_quality,
    set_peel_quality,
    import_mesh,
    setup_world,
    set_environment,
    change,
    make_camera,
    place_camera,
    place_view,
    turns_scene,
    mesh_vertices,
    object_box,
    set_border,
)

COUNT_IMAGE_NAME = "__peel_count"


# --------------------------------------------------------------------------- job

PEEL_MARGIN = 1  # pixels around the projected mesh in the peel renders (pixel-centre rays only)


def render_to(scene, path: str, multilayer: bool) -> float:
    settings = scene.render.image_settings
    settings.media_type = "MULTI_LAYER_IMAGE" if multilayer else "IMAGE"
    settings.file_format = "OPEN_EXR_MULTILAYER" if multilayer else "OPEN_EXR"
    settings.color_mode = "RGBA"
    settings.color_depth = "32"
    settings.exr_codec = "NONE"
    scene.render.filepath = path
    start = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    seconds = time.perf_counter() - start
    # Blender leaves a truncated file without an error when the disk fills up
    if shutil.disk_usage(os.path.dirname(path)).free < 256 * 1024 or not os.path.getsize(path):
        raise OSError(errno.ENOSPC, f"No space left on device while writing {path}")
    return seconds


def rgb_channel(name: str) -> bool:
    return name in ("R", "G", "B", "A")


def peel_channel(name: str) -> bool:
    """The AOVs ``composite.read_view`` reads: not Combined, not the alpha of colour AOVs."""
    return not name.startswith("Combined.") and not name.endswith(".A")


def render_box(scene, path: str, multilayer: bool, box: tuple, width: int, height: int, keep,
               fix=None, box_only: bool = False) -> tuple[float, float]:
    """Render only the pixels of ``box`` and write a full-size, exactly aligned EXR at ``path``
    (zero outside the box) holding the channels ``keep`` accepts; ``fix(channels)`` may
    amend them first. With ``box_only`` the EXR holds the box alone, placed by its box file
    (:func:`write_box`). Returns (render seconds, seconds to read back, paste and write)."""
    scratch = path[:-len(".exr")] + "_crop.exr"
    set_border(scene, box, width, height)
    seconds = render_to(scene, scratch, multilayer)
    start = time.perf_counter()
    x0, y0, x1, y1 = box
    channels = {}
    for name, array in read_channels(scratch).items():
        if not keep(name):
            continue
        if array.shape != (y1 - y0, x1 - x0):
            raise RuntimeError(f"border render of {path} is {array.shape[1]}x{array.shape[0]} pixels, "
                               f"expected the box {x1 - x0}x{y1 - y0}")
        if box_only:
            channels[name] = array
            continue
        full = np.zeros((height, width), np.float32)
        full[y0:y1, x0:x1] = array
        channels[name] = full
    if fix is not None:
        fix(channels)
    write_channels(path, channels, compression="none")
    if box_only:
        write_box(path, box, width, height)
    os.remove(scratch)
    return seconds, time.perf_counter() - start


def write_box(path: str, box: tuple, width: int, height: int) -> None:
    """The box file beside a raw render of the object's box only (``<path>.box``): where its
    pixels lie in the ``width`` x ``height`` image (``composite.read_raw`` places them)."""
    with open(path + RAW_BOX_SUFFIX, "w") as f:
        json.dump({"box": [int(v) for v in box], "size": [int(width), int(height)]}, f)


def render_crop(scene, path: str, box: tuple, width: int, height: int) -> float:
    """Render only the pixels of ``box`` into ``path`` as Cycles writes them (box-sized RGBA),
    with its box file (:func:`write_box`). Returns the render's seconds."""
    set_border(scene, box, width, height)
    seconds = render_to(scene, path, False)
    write_box(path, box, width, height)
    return seconds


def fill_misses(channels: dict, layers: int) -> int:
    """Pixels with hits whose ray, sent back, found no surface (a grazing silhouette, the
    returning ray a float rounding away from the outgoing one): take the last hit from the
    deepest first layer known (exact where hits <= layers). Returns their number."""
    hits = np.rint(channels[f"{PASS_HITS}.X"]).astype(np.int64)
    miss = (hits >= 1) & ~(channels[f"{PASS_DEPTH_LAST}.X"] > 0)
    if miss.any():
        deepest = np.minimum(hits - 1, layers - 1)
        for k in range(layers):
            sel = miss & (deepest == k)
            channels[f"{PASS_DEPTH_LAST}.X"][sel] = channels[f"{layer_pass('depth', k)}.X"][sel]
            for c in "RGB":
                channels[f"{PASS_NOCS_LAST}.{c}"][sel] = channels[f"{layer_pass('nocs', k)}.{c}"][sel]
                channels[f"{PASS_ALBEDO_LAST}.{c}"][sel] = channels[f"{layer_pass('albedo', k)}.{c}"][sel]
    for k in range(layers):  # needed only here
        for c in "RGB":
            channels.pop(f"{layer_pass('albedo', k)}.{c}")
    return int(miss.sum())


def camera_centre(view: dict) -> np.ndarray:
    w2c = np.asarray(view["world_to_camera"], dtype=np.float64)
    return -w2c[:3, :3].T @ w2c[:3, 3]


def add_aovs(scene, layers: int, albedo_layers: bool) -> None:
    view_layer = scene.view_layers[0]
    for name, kind in peel_passes(layers, albedo_layers):
        aov = view_layer.aovs.add()
        aov.name, aov.type = name, kind
    view_layer.use_pass_combined = False
    view_layer.use_pass_z = False


def swap_materials(objects, make) -> None:
    cache: dict = {}
    for obj in objects:
        for slot in obj.material_slots:
            original = slot.material
            key = original.name if original else None
            if key not in cache:
                cache[key] = make(original)
            slot.material = cache[key]


def run_job(job: dict) -> dict:
    timings = {"setup": 0.0, "rgb": 0.0, "peel": 0.0, "peel_last": 0.0, "peel_misses": 0}
    # seconds, in view order; with the portal peel "peel" is its one render and "peel_last"
    # the writing of the maps (read back, paste into the full image, write)
    per_view: dict[str, list[float]] = {"rgb": [], "peel": [], "peel_last": []}
    per_view_cpu: dict[str, list[float]] = {"rgb": [], "peel": []}  # CPU seconds of this process, all threads
    t0 = time.perf_counter()
    cpu0 = os.times()
    reset_scene()
    scene = bpy.context.scene
    settings = job["render"]
    width, height = settings["width"], settings["height"]
    crop = bool(settings["crop"])
    setup_render(scene, settings)
    device = setup_device(scene, settings["device"])
    panoramas = [v["environment"]["path"] for v in job["views"] if v.get("environment")]
    world = setup_world(scene, job["world"], panoramas, int(settings["environment_map"]))
    objects = import_mesh(job["mesh"]["path"])
    vertices = mesh_vertices(objects) if crop else None
    cam = make_camera(scene, settings)
    raw = job["raw_dir"]
    os.makedirs(raw, exist_ok=True)
    timings["setup"] = time.perf_counter() - t0
    views = job["views"]
    lights: list = []
    shaded = settings["peel"] and settings["peel_colour"] == "shaded"
    if shaded:
        timings["shade"] = 0.0
        per_view["shade"], per_view_cpu["shade"] = [], []

    if settings["rgb"]:
        set_rgb_engine(scene, settings)
        set_shading_quality(scene, settings)
        margin = int(settings["crop_margin"])
        rgb_seconds: dict[int, float] = {}
        rgb_cpu: dict[int, float] = {}
        small = turns_scene(objects)
        samples = {False: int(settings["samples"]), True: int(settings["environment_samples"] or settings["samples"])}
        # views that share a panorama in a row: Cycles keeps the panorama it last used loaded
        # and, with the scene turned, its importance map
        for view in sorted(views, key=lambda v: (v.get("environment") or {}).get("path", "")):
            cpu = time.process_time()
            # moving lights rebuild the BVH as a moved mesh does: then turning costs nothing more
            turned = bool(settings["turn_scene"]) and (small or bool(view["lights"]))
            lights = place_view(scene, cam, objects, lights, world, view, width, height, turned)
            # the fewer samples hold the RGB's PSNR only with the turned scene's importance map
            change(scene.cycles, "samples", samples[turned and view.get("environment") is not None])
            path = os.path.join(raw, raw_name(RAW_RGB, view["index"]))
            if crop:
                box = object_box(vertices, view, width, height, margin)
                seconds = render_crop(scene, path, box, width, height)
            else:
                seconds = render_to(scene, path, False)
            rgb_seconds[view["index"]] = seconds
            rgb_cpu[view["index"]] = time.process_time() - cpu
            timings["rgb"] += seconds
        per_view["rgb"] = [rgb_seconds[view["index"]] for view in views]
        per_view_cpu["rgb"] = [rgb_cpu[view["index"]] for view in views]
        for obj in lights:
            obj.hide_render = True
        for obj in objects:  # the peel renders in world coordinates
            obj.matrix_world = Matrix.Identity(4)
        set_environment(world, None)  # the peel renders see no light
        scene.render.engine = "CYCLES"
    originals = [[slot.material for slot in obj.material_slots] for obj in objects]
    if settings["peel"]:
        peel_views(job, scene, world, objects, vertices, cam, timings, per_view, per_view_cpu)
    if shaded:
        from shade import shade_views

        shade_views(job, scene, world, objects, originals, vertices, cam, lights, timings, per_view, per_view_cpu,
                    render_box=render_box, render_to=render_to, keep=rgb_channel, margin=PEEL_MARGIN)
    timings["total"] = time.perf_counter() - t0
    timings["per_view"] = per_view  # the first view's renders also build the BVH; later ones reuse it
    timings["per_view_cpu"] = per_view_cpu
    timings["device"] = device
    timings["rss_mb"] = rss_mb()
    cpu1 = os.times()
    timings["cpu_s"] = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)  # this process, all threads
    timings["cpus"] = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    timings["pid"] = os.getpid()
    return timings


def peel_views(job, scene, world, objects, vertices, cam, timings: dict, per_view: dict,
               per_view_cpu: dict) -> None:
    """The peel renders of every view: materials swapped for the peel's, the lights off."""
    settings = job["render"]
    width, height = settings["width"], settings["height"]
    full = (0, 0, width, height)
    crop = vertices is not None
    raw = job["raw_dir"]
    views = job["views"]
    t1 = time.perf_counter()
    layers = int(settings["layers"])
    mode = settings["peel_mode"]
    if mode == "portal":
        add_aovs(scene, layers, albedo_layers=True)
        swap_materials(objects, lambda m: build_portal_material(m, job["nocs"], layers))
        centre = np.asarray(job["nocs"]["centre"], dtype=np.float64)
        far = max(float(np.linalg.norm(camera_centre(v) - centre)) for v in job["views"])
        # the sphere's exit point lies beyond every surface: radius - far > far + diagonal / 2,
        # with room for the polygons' inscribed radius (above 0.96 radius for 24 x 12 segments)
        radius = 3.0 * far + float(job["nocs"]["diagonal"])
        make_catcher(scene, centre, radius)
        cam.data.clip_end = max(cam.data.clip_end, 2.0 * (radius + far))  # camera rays reach the sphere
        world["background"].inputs["Strength"].default_value = 0.0
    else:
        add_aovs(scene, layers, albedo_layers=False)
        count_path = os.path.join(raw, "count.exr")
        write_grey_rgb(count_path, np.ones((height, width), np.float32))
        count_image = bpy.data.images.load(count_path)
        count_image.name = COUNT_IMAGE_NAME
        count_image.colorspace_settings.name = "Non-Color"
        swap_materials(objects, lambda m: build_peel_material(m, job["nocs"], layers, count_image))
    set_peel_quality(scene)
    timings["setup"] += time.perf_counter() - t1

    if views and mode == "per_layer":
        from baseline_peel import peel_per_layer  # benchmark-only baseline, never loaded in production

        set_border(scene, full, width, height)
        timings["peel"] += peel_per_layer(scene, cam, views, raw, width, height, count_image,
                                          place_camera=place_camera, render_to=render_to)
        views = []
    # the box alone, placed by the driver; the shaded peel colour (shade.py) rewrites whole images
    box_only = crop and settings["peel_colour"] != "shaded"
    for view in views:
        cpu = time.process_time()
        place_camera(cam, view, width, height)
        box = object_box(vertices, view, width, height, PEEL_MARGIN) if crop else full
        out = os.path.join(raw, raw_name(RAW_PEEL, view["index"]))
        if mode == "portal":
            misses = []
            first, last = render_box(scene, out, True, box, width, height, peel_channel,
                                     fix=lambda channels: misses.append(fill_misses(channels, layers)),
                                     box_only=box_only)
            timings["peel_misses"] += sum(misses)
        else:
            first, last = two_pass_view(scene, view, raw, out, box, width, height, count_image)
        per_view["peel"].append(first)
        per_view["peel_last"].append(last)
        per_view_cpu["peel"].append(time.process_time() - cpu)
        timings["peel"] += first
        timings["peel_last"] += last
    if mode != "portal":
        bpy.data.images.remove(count_image)
    for name in os.listdir(raw):
        if name.startswith("count"):
            os.remove(os.path.join(raw, name))


def two_pass_view(scene, view, raw, out, box, width, height, count_image) -> tuple[float, float]:
    """The two-render peel of one view: hit count and first layers, then the last hit with the
    count read back through ``count_image``. Returns the seconds of each render (the second
    with the count's round trip)."""
    first = os.path.join(raw, f"peel0_{view['index']:04d}.exr")
    set_border(scene, box, width, height)
    seconds = render_to(scene, first, True)
    start = time.perf_counter()
    x0, y0, x1, y1 = box
    count = np.zeros((height, width), np.float32)
    count[y0:y1, x0:x1] = read_channels(first)[f"{PASS_HITS}.X"]
    # a new file name per view: a reload of the same path does not reach Cycles'
    # persistent data, a changed filepath does
    view_count = os.path.join(raw, f"count_{view['index']:04d}.exr")
    write_grey_rgb(view_count, count)
    count_image.filepath = view_count
    count_image.reload()
    round_trip = time.perf_counter() - start
    if box == (0, 0, width, height):
        last = render_to(scene, out, True)
    else:
        last = sum(render_box(scene, out, True, box, width, height, peel_channel))
    os.remove(first)
    return seconds, round_trip + last


def rss_mb() -> float:
    """Resident memory of this worker in MB (Linux)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def watch_parent() -> None:
    """Exit at once when the parent dies (SIGKILL included): no orphan keeps writing."""
    import threading

    parent = os.getppid()

    def poll():
        while True:
            time.sleep(0.2)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=poll, daemon=True).start()


def limit_memory() -> None:
    megabytes = int(os.environ.get("SHAPENETCOCO_MEMORY_MB", "0") or 0)
    if megabytes > 0:
        import resource

        cap = megabytes * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


def protocol_streams():
    """(jobs, answers): the pipes the driver passed (``SHAPENETCOCO_PROTOCOL_FDS``), or, run by
    hand, stdin and a copy of stdout whose fd 1 then goes to stderr (Blender's C-level output
    must not reach the answers)."""
    fds = os.environ.get("SHAPENETCOCO_PROTOCOL_FDS")
    if fds:
        jobs_fd, answers_fd = (int(x) for x in fds.split(","))
        return os.fdopen(jobs_fd, "r"), os.fdopen(answers_fd, "w", buffering=1)
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    return sys.stdin, answers


def main() -> int:
    watch_parent()
    limit_memory()
    jobs, protocol = protocol_streams()
    if os.environ.get("SHAPENETCOCO_PROTOCOL_FDS"):  # the driver waits for this before any job
        protocol.write(json.dumps({"ready": True, "bpy": bpy.app.version_string, "pid": os.getpid()}) + "\n")
    for line in jobs:
        path = line.strip()
        if not path:
            break
        try:
            with open(path) as f:
                job = json.load(f)
            check_job(job)
            timings = run_job(with_defaults(job))
            answer = {"job": path, "ok": True, "timings": timings}
        except Exception as exc:  # reported to the parent, which records the failure
            traceback.print_exc(file=sys.stderr)
            answer = {"job": path, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        protocol.write(json.dumps(answer) + "\n")
        protocol.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
