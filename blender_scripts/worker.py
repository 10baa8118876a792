"""Blender worker: renders the views of one instance per job, many jobs per process.

Runs with the ``bpy`` module (Blender 5.0.1 as a Python module)::

    python blender_scripts/worker.py            # jobs read from stdin, one JSON path per line

For each job path the worker renders every view and answers on the protocol
stream (the process's original stdout; Blender's own chatter is sent to stderr)
with one JSON line: ``{"job": path, "ok": true, "timings": {...}}`` or
``{"job": path, "ok": false, "error": "..."}``.  An empty line or EOF ends the
worker.  The job format is documented in ``shapenetcoco/plan.py``; everything
random is decided there, so a job file fully determines its outputs.

Outputs, all in the job's ``raw_dir`` (uncompressed EXR, read back by
``shapenetcoco/render.py`` and turned into the dataset files):

- ``rgb_<4-digit view>.exr``: shaded Cycles render, RGBA float, premultiplied linear
  (film transparent), one per view.
- ``peel_<4-digit view>.exr``: multilayer EXR of the depth-peeling AOVs: ``hits``,
  ``nocs_k`` / ``depth_k`` for the first ``layers`` hits, ``nocs_last``,
  ``depth_last``, ``albedo_last`` (the last hit along each pixel's ray,
  whatever the number of hits).

Depth peeling (see DESIGN.md section 4): all materials become a Transparent
BSDF carrying shader AOVs; with zero light bounces and many transparent
bounces a pixel's single path visits every surface along the ray, and AOVs
sum over the visited surfaces, so each layer's AOV is gated on
Light Path "Transparent Depth" == k.  The last layer needs the hit count per
pixel, which the first peel render yields (a constant-1 AOV); the second peel
render reads that count back through an image texture in window coordinates
and gates on Transparent Depth == count - 1.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import sys
import time
import traceback


_CORE_LOCKS: list[int] = []  # fds whose flocks claim this worker's cores


def _claim_cores() -> list[int]:
    """Pin this process to ``SHAPENETCOCO_PIN_CORES`` cores of its own, before bpy starts its
    thread pools (TBB and Blender size them from the affinity mask, so a one-core worker keeps
    no idle pool thread spinning in sched_yield on other workers' cores).

    A core is claimed with an flock on ``<tmp>/shapenetcoco-<host>-cpu-<core>.lock``, held for
    the life of the process (the kernel drops it when the process dies), so the workers of one
    run, of a Ray node's actors and of two runs on one machine (same TMPDIR) get cores no other
    worker holds. Only cores of this process's affinity mask (a SLURM or cgroup cpuset) are
    tried. With fewer free cores than asked, it tries again for 2 s (a killed predecessor may
    still hold its core for a moment), then runs unpinned and says so on stderr (the worker
    log). Returns the claimed cores."""
    wanted = int(os.environ.get("SHAPENETCOCO_PIN_CORES", "0") or 0)
    if wanted < 1 or not hasattr(os, "sched_setaffinity"):  # affinity is Linux only
        return []
    import fcntl
    import socket
    import tempfile

    prefix = os.path.join(tempfile.gettempdir(), f"shapenetcoco-{socket.gethostname()}-cpu-")
    deadline = time.monotonic() + 2.0
    while True:
        held = []
        for core in sorted(os.sched_getaffinity(0)):
            fd = _open_lock(f"{prefix}{core}.lock")
            if fd is None:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            held.append((core, fd))
            if len(held) == wanted:
                _CORE_LOCKS.extend(fd for _, fd in held)
                cores = [core for core, _ in held]
                os.sched_setaffinity(0, cores)
                return cores
        for _, fd in held:
            os.close(fd)
        if time.monotonic() > deadline:
            print(f"shapenetcoco worker: fewer than {wanted} free core(s) in {sorted(os.sched_getaffinity(0))} "
                  f"(locks {prefix}*.lock held by other workers); running unpinned", file=sys.stderr)
            return []
        time.sleep(0.1)


def _open_lock(path: str) -> int | None:
    """A read-only fd on ``path``, created if missing (another user's file opens read-only even
    where fs.protected_regular refuses O_CREAT on it); None when neither works."""
    for flags in (os.O_RDONLY, os.O_RDONLY | os.O_CREAT):
        try:
            return os.open(path, flags, 0o644)
        except OSError:
            continue
    return None


PINNED_CORES = _claim_cores()
import bpy  # noqa: E402
from mathutils import Matrix  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from jobcheck import check_job  # noqa: E402
import numpy as np
import OpenEXR

COUNT_IMAGE_NAME = "__peel_count"
MAX_TRANSPARENT_BOUNCES = 1024  # Blender's upper limit for transparent bounces


# --------------------------------------------------------------------------- scene


def reset_scene() -> None:
    """Empty the file: no objects, materials, images, lights left from a previous job."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for collection in (bpy.data.meshes, bpy.data.materials, bpy.data.images,
                       bpy.data.lights, bpy.data.cameras, bpy.data.worlds):
        for block in list(collection):
            collection.remove(block)


def setup_render(scene, settings: dict) -> None:
    """Cycles on the CPU, fixed seed, exact resolution, standard colour management."""
    render = scene.render
    render.engine = "CYCLES"
    render.resolution_x = settings["width"]
    render.resolution_y = settings["height"]
    render.resolution_percentage = 100
    render.pixel_aspect_x = 1.0
    render.pixel_aspect_y = 1.0
    render.film_transparent = True
    render.use_persistent_data = True
    render.use_compositing = False
    render.use_sequencer = False
    threads = int(os.environ.get("SHAPENETCOCO_THREADS", "0") or 0)
    render.threads_mode = "FIXED" if threads > 0 else "AUTO"
    if threads > 0:
        render.threads = threads
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    cycles = scene.cycles
    cycles.seed = int(settings.get("seed", 0)) % (2**31)
    cycles.use_animated_seed = False
    cycles.use_adaptive_sampling = False
    cycles.sample_offset = 0
    cycles.use_auto_tile = False


def setup_device(scene, device: str) -> str:
    """Cycles device: "cpu", "cuda", "optix" or "auto" (OptiX, then CUDA, then the CPU).
    Returns the device used; raises when a GPU kind was asked for and none is present."""
    if device == "cpu":
        scene.cycles.device = "CPU"
        return "cpu"
    prefs = bpy.context.preferences.addons["cycles"].preferences
    for kind in (["OPTIX", "CUDA"] if device == "auto" else [device.upper()]):
        try:
            prefs.compute_device_type = kind
        except TypeError:
            continue
        prefs.get_devices()
        gpus = [d for d in prefs.devices if d.type == kind]
        if gpus:
            for d in prefs.devices:
                d.use = d.type == kind
            scene.cycles.device = "GPU"
            return kind.lower()
    if device == "auto":
        scene.cycles.device = "CPU"
        return "cpu"
    raise RuntimeError(f"--device {device}: Cycles finds no {device.upper()} device on this machine")


def set_rgb_engine(scene, settings: dict) -> None:
    """Cycles (default) or EEVEE for the shaded RGB; the maps always come from Cycles."""
    if settings.get("engine", "cycles") == "eevee":
        for name in ("BLENDER_EEVEE", "BLENDER_EEVEE_NEXT"):
            try:
                scene.render.engine = name
                break
            except TypeError:
                continue
        scene.eevee.taa_render_samples = int(settings["samples"])
    else:
        scene.render.engine = "CYCLES"


def set_shading_quality(scene, settings: dict) -> None:
    """Settings of the shaded RGB render."""
    cycles = scene.cycles
    cycles.samples = int(settings["samples"])
    cycles.max_bounces = int(settings.get("max_bounces", 4))
    cycles.diffuse_bounces = min(cycles.max_bounces, 2)
    cycles.glossy_bounces = min(cycles.max_bounces, 2)
    cycles.transmission_bounces = min(cycles.max_bounces, 4)
    cycles.transparent_max_bounces = 8
    cycles.caustics_reflective = False
    cycles.caustics_refractive = False
    cycles.pixel_filter_type = "BLACKMAN_HARRIS"
    cycles.filter_width = 1.5
    denoise = settings.get("denoise", "fast")
    cycles.use_denoising = denoise != "none"
    if cycles.use_denoising:
        cycles.denoiser = "OPENIMAGEDENOISE"
        cycles.denoising_prefilter = "FAST" if denoise == "fast" else "ACCURATE"
        cycles.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        cycles.denoising_use_gpu = False


def set_peel_quality(scene) -> None:
    """One sample through each pixel centre, no light bounces, every transparent hit."""
    cycles = scene.cycles
    cycles.samples = 1
    cycles.use_denoising = False
    cycles.max_bounces = 0
    cycles.diffuse_bounces = 0
    cycles.glossy_bounces = 0
    cycles.transmission_bounces = 0
    cycles.volume_bounces = 0
    cycles.transparent_max_bounces = MAX_TRANSPARENT_BOUNCES
    cycles.min_transparent_bounces = MAX_TRANSPARENT_BOUNCES
    cycles.pixel_filter_type = "BOX"
    cycles.filter_width = 0.01


def import_mesh(path: str) -> list:
    """Import an OBJ keeping the file's coordinates as world coordinates.

    The OBJ importer stores the file's vertex coordinates in the mesh and puts
    its axis conversion in ``matrix_world``; resetting that to identity makes
    Blender's world frame the file's frame (the frame of the NOCS transform and
    of the cameras in the job).
    """
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=path, use_split_objects=False, use_split_groups=False,
                          validate_meshes=False)
    objects = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if not objects:
        raise RuntimeError(f"the OBJ importer made no mesh object from {path}")
    faces = 0
    for obj in objects:
        obj.matrix_world = Matrix.Identity(4)
        faces += len(obj.data.polygons)
        if not obj.data.materials:
            obj.data.materials.append(default_material())
    if faces == 0:
        raise RuntimeError(f"{path} has no faces after import")
    return objects


def default_material():
    mat = bpy.data.materials.get("__default") or bpy.data.materials.new("__default")
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (0.7, 0.7, 0.7, 1.0)
    return mat


def setup_world(scene, world_spec: dict) -> None:
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    background = world.node_tree.nodes.get("Background")
    colour = world_spec.get("color", [1.0, 1.0, 1.0])
    background.inputs["Color"].default_value = (*colour, 1.0)
    background.inputs["Strength"].default_value = float(world_spec.get("strength", 0.5))
    scene.world = world


def make_camera(scene, settings: dict):
    data = bpy.data.cameras.new("camera")
    cam = bpy.data.objects.new("camera", data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    data.sensor_fit = "HORIZONTAL"
    # sensor width = image width (mm) makes lens (mm) = fx (px): Blender clamps lens below 1 mm
    data.sensor_width = float(settings["width"])
    data.clip_start = float(settings["clip_start"])
    data.clip_end = float(settings["clip_end"])
    return cam


def place_camera(cam, view: dict, width: int, height: int) -> None:
    """Exact pinhole: pixel (u, v) of OpenCV (centre at integers) is Blender's [u, u+1]."""
    K = np.asarray(view["K"], dtype=np.float64)
    fx, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    data = cam.data
    data.lens = fx * data.sensor_width / width
    data.shift_x = (width / 2.0 - (cx + 0.5)) / width
    data.shift_y = ((cy + 0.5) - height / 2.0) / width
    camera_to_world = np.linalg.inv(np.asarray(view["world_to_camera"], dtype=np.float64))
    blender = camera_to_world @ np.diag([1.0, -1.0, -1.0, 1.0])
    cam.matrix_world = Matrix(blender.tolist())  # rows; a nested list would be read as columns


def place_lights(scene, lights: list, existing: list) -> list:
    """Lights given in world coordinates by the job (decided per view in Python)."""
    while len(existing) < len(lights):
        data = bpy.data.lights.new(f"light{len(existing)}", type="AREA")
        obj = bpy.data.objects.new(data.name, data)
        scene.collection.objects.link(obj)
        existing.append(obj)
    for obj, spec in zip(existing, lights):
        obj.hide_render = False
        obj.data.energy = float(spec["energy"])
        obj.data.size = float(spec["size"])
        obj.data.color = spec.get("color", [1.0, 1.0, 1.0])
        obj.matrix_world = Matrix(np.asarray(spec["matrix_world"], dtype=np.float64).tolist())
    for obj in existing[len(lights):]:
        obj.hide_render = True
    return existing


# --------------------------------------------------------------------------- peel materials


def albedo_socket_source(material):
    """The node output feeding the Principled BSDF's Base Color, or a constant colour."""
    if material is None or not material.use_nodes or material.node_tree is None:
        colour = tuple(material.diffuse_color) if material is not None else (0.7, 0.7, 0.7, 1.0)
        return None, colour
    for node in material.node_tree.nodes:
        if node.type == "BSDF_PRINCIPLED":
            socket = node.inputs["Base Color"]
            if socket.is_linked:
                return socket.links[0].from_socket, None
            return None, tuple(socket.default_value)
    return None, (0.7, 0.7, 0.7, 1.0)


def build_peel_material(material, nocs: dict, layers: int, count_image):
    """Copy of ``material`` whose surface is fully transparent and writes the peel AOVs.

    The albedo chain (the Base Color input and what feeds it, typically an
    Image Texture on a UV map) is kept by copying the material, so
    ``albedo_last`` is the unlit surface colour.
    """
    peel = material.copy() if material is not None else bpy.data.materials.new("peel")
    peel.name = f"__peel_{material.name if material else 'none'}"
    peel.use_nodes = True
    tree = peel.node_tree
    nodes, links = tree.nodes, tree.links
    albedo_socket, albedo_const = albedo_socket_source(peel)

    output = next((n for n in nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output), None)
    if output is None:
        output = nodes.new("ShaderNodeOutputMaterial")
    for link in list(output.inputs["Surface"].links) + list(output.inputs["Displacement"].links):
        links.remove(link)
    transparent = nodes.new("ShaderNodeBsdfTransparent")
    transparent.inputs["Color"].default_value = (1, 1, 1, 1)
    links.new(transparent.outputs["BSDF"], output.inputs["Surface"])

    def math_node(op, a, b=None, vector=False):
        node = nodes.new("ShaderNodeVectorMath" if vector else "ShaderNodeMath")
        node.operation = op
        for i, value in enumerate((a, b)):
            if value is None:
                continue
            if hasattr(value, "is_linked") or hasattr(value, "links"):
                links.new(value, node.inputs[i])
            else:
                node.inputs[i].default_value = value
        return node.outputs[0]

    def aov(name, socket, kind):
        node = nodes.new("ShaderNodeOutputAOV")
        node.aov_name = name
        links.new(socket, node.inputs["Color" if kind == "COLOR" else "Value"])

    texcoord = nodes.new("ShaderNodeTexCoord")
    lightpath = nodes.new("ShaderNodeLightPath")
    camdata = nodes.new("ShaderNodeCameraData")
    depth_in_layer = lightpath.outputs["Transparent Depth"]
    centre = nocs["centre"]
    inv_diag = 1.0 / float(nocs["diagonal"])
    shifted = math_node("SUBTRACT", texcoord.outputs["Object"], tuple(centre), vector=True)
    scaled = math_node("SCALE", shifted, None, vector=True)
    scaled.node.inputs["Scale"].default_value = inv_diag
    nocs_vec = math_node("ADD", scaled, (0.5, 0.5, 0.5), vector=True)
    view_z = camdata.outputs["View Z Depth"]

    def gated(gate, vec_socket=None, value_socket=None):
        if vec_socket is not None:
            node = nodes.new("ShaderNodeVectorMath")
            node.operation = "SCALE"
            links.new(vec_socket, node.inputs[0])
            links.new(gate, node.inputs["Scale"])
            return node.outputs[0]
        return math_node("MULTIPLY", value_socket, gate)

    one = nodes.new("ShaderNodeValue")
    one.outputs[0].default_value = 1.0
    aov("hits", one.outputs[0], "VALUE")
    for k in range(layers):
        gate = math_node("COMPARE", depth_in_layer, float(k))
        gate.node.inputs[2].default_value = 0.5
        aov(f"nocs_{k}", gated(gate, vec_socket=nocs_vec), "COLOR")
        aov(f"depth_{k}", gated(gate, value_socket=view_z), "VALUE")

    count_tex = nodes.new("ShaderNodeTexImage")
    count_tex.image = count_image
    count_tex.interpolation = "Closest"
    count_tex.extension = "EXTEND"
    links.new(texcoord.outputs["Window"], count_tex.inputs["Vector"])
    last_index = math_node("SUBTRACT", count_tex.outputs["Color"], 1.0)
    gate_last = math_node("COMPARE", depth_in_layer, last_index)
    gate_last.node.inputs[2].default_value = 0.5
    aov("nocs_last", gated(gate_last, vec_socket=nocs_vec), "COLOR")
    aov("depth_last", gated(gate_last, value_socket=view_z), "VALUE")
    if albedo_socket is not None:
        albedo = albedo_socket
    else:
        rgb = nodes.new("ShaderNodeRGB")
        rgb.outputs[0].default_value = albedo_const
        albedo = rgb.outputs[0]
    aov("albedo_last", gated(gate_last, vec_socket=albedo), "COLOR")
    return peel


def write_count_exr(path: str, hits: np.ndarray) -> None:
    """(H, W) float32 hit counts as an RGB EXR that Blender loads as data."""
    h = hits.astype(np.float32)
    channels = {"R": h, "G": h, "B": h}
    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(path)


def read_hits(path: str) -> np.ndarray:
    """(H, W) float32 ``hits`` AOV of a multilayer (multi-part) EXR written by Cycles."""
    with OpenEXR.File(path, separate_channels=True) as f:
        for part in f.parts:
            for name, channel in part.channels.items():
                if name.rsplit(".", 2)[-2:-1] == ["hits"]:
                    return np.asarray(channel.pixels, dtype=np.float32)
    raise RuntimeError(f"no hits channel in {path}")


# --------------------------------------------------------------------------- job


def read_passes(path: str) -> dict:
    """``pass.channel`` -> (H, W) float32 of a Cycles multilayer EXR."""
    out = {}
    with OpenEXR.File(path, separate_channels=True) as f:
        for part in f.parts:
            for name, channel in part.channels.items():
                out[name.split(".", 1)[1]] = np.asarray(channel.pixels, dtype=np.float32)
    return out


def peel_per_layer(scene, cam, views, raw, width, height, count_image) -> float:
    """Naive baseline (benchmarks only): one render per peel layer until a layer is empty.

    Layer k is selected by a constant count image of k + 1 (so the "last" AOVs
    gate on Transparent Depth == k); the layers are then combined in numpy
    into the same outputs as the two-render path.
    """
    seconds = 0.0
    for view in views:
        place_camera(cam, view, width, height)
        layers = []
        while True:
            k = len(layers)
            path = os.path.join(raw, f"count_k{k:04d}_{view['index']:04d}.exr")
            write_count_exr(path, np.full((height, width), k + 1, np.float32))
            count_image.filepath = path
            count_image.reload()
            out = os.path.join(raw, f"layer_{view['index']:04d}_{k:04d}.exr")
            seconds += render_to(scene, out, True)
            passes = read_passes(out)
            os.remove(out)
            hit = passes["depth_last.X"] > 0
            if not hit.any() or k >= MAX_TRANSPARENT_BOUNCES:
                break
            layers.append((hit, passes))
        hits = np.zeros((height, width), np.float32)
        combined = {f"ViewLayer.{name}": np.zeros((height, width), np.float32) for name in
                    ("nocs_last.R", "nocs_last.G", "nocs_last.B", "depth_last.X", "albedo_last.R",
                     "albedo_last.G", "albedo_last.B", "nocs_0.R", "nocs_0.G", "nocs_0.B", "depth_0.X")}
        for k, (hit, passes) in enumerate(layers):
            hits += hit
            for name in ("nocs_last.R", "nocs_last.G", "nocs_last.B", "depth_last.X", "albedo_last.R",
                         "albedo_last.G", "albedo_last.B"):
                combined[f"ViewLayer.{name}"][hit] = passes[name][hit]
                if k == 0 and not name.startswith("albedo"):
                    first = name.replace("last", "0")
                    combined[f"ViewLayer.{first}"][hit] = passes[name][hit]
        combined["ViewLayer.hits.X"] = hits
        header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, combined) as f:
            f.write(os.path.join(raw, f"peel_{view['index']:04d}.exr"))
    return seconds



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


def run_job(job: dict) -> dict:
    timings = {"setup": 0.0, "rgb": 0.0, "peel": 0.0, "peel_last": 0.0}
    per_view: dict[str, list[float]] = {"rgb": [], "peel": [], "peel_last": []}  # seconds, in view order
    t0 = time.perf_counter()
    cpu0 = os.times()
    reset_scene()
    scene = bpy.context.scene
    settings = job["render"]
    width, height = settings["width"], settings["height"]
    setup_render(scene, settings)
    device = setup_device(scene, settings.get("device", "cpu"))
    setup_world(scene, job.get("world", {}))
    objects = import_mesh(job["mesh"]["path"])
    cam = make_camera(scene, settings)
    raw = job["raw_dir"]
    os.makedirs(raw, exist_ok=True)
    timings["setup"] = time.perf_counter() - t0
    views = job["views"]

    if settings.get("rgb", True):
        set_rgb_engine(scene, settings)
        set_shading_quality(scene, settings)
        lights: list = []
        for view in views:
            place_camera(cam, view, width, height)
            lights = place_lights(scene, view.get("lights", []), lights)
            per_view["rgb"].append(render_to(scene, os.path.join(raw, f"rgb_{view['index']:04d}.exr"), False))
            timings["rgb"] += per_view["rgb"][-1]
        for obj in lights:
            obj.hide_render = True
        scene.render.engine = "CYCLES"

    t1 = time.perf_counter()
    layers = int(settings.get("layers", 1))
    count_path = os.path.join(raw, "count.exr")
    write_count_exr(count_path, np.ones((height, width), np.float32))
    count_image = bpy.data.images.load(count_path)
    count_image.name = COUNT_IMAGE_NAME
    count_image.colorspace_settings.name = "Non-Color"
    view_layer = scene.view_layers[0]
    for name, kind in [("hits", "VALUE"), ("nocs_last", "COLOR"), ("depth_last", "VALUE"),
                       ("albedo_last", "COLOR")] + [
            (f"{p}_{k}", t) for k in range(layers) for p, t in (("nocs", "COLOR"), ("depth", "VALUE"))]:
        aov = view_layer.aovs.add()
        aov.name, aov.type = name, kind
    view_layer.use_pass_combined = False
    view_layer.use_pass_z = False
    peel_cache: dict = {}
    for obj in objects:
        for slot in obj.material_slots:
            original = slot.material
            key = original.name if original else None
            if key not in peel_cache:
                peel_cache[key] = build_peel_material(original, job["nocs"], layers, count_image)
            slot.material = peel_cache[key]
    set_peel_quality(scene)
    timings["setup"] += time.perf_counter() - t1

    if settings.get("peel_mode", "two_pass") == "per_layer":
        timings["peel"] += peel_per_layer(scene, cam, views, raw, width, height, count_image)
        views = []
    for view in views:
        place_camera(cam, view, width, height)
        first = os.path.join(raw, f"peel0_{view['index']:04d}.exr")
        per_view["peel"].append(render_to(scene, first, True))
        timings["peel"] += per_view["peel"][-1]
        t2 = time.perf_counter()
        # a new file name per view: a reload of the same path does not reach Cycles'
        # persistent data, a changed filepath does
        view_count = os.path.join(raw, f"count_{view['index']:04d}.exr")
        write_count_exr(view_count, read_hits(first))
        count_image.filepath = view_count
        count_image.reload()
        last = time.perf_counter() - t2 + render_to(scene, os.path.join(raw, f"peel_{view['index']:04d}.exr"), True)
        per_view["peel_last"].append(last)
        timings["peel_last"] += last
        os.remove(first)
    bpy.data.images.remove(count_image)
    for name in os.listdir(raw):
        if name.startswith("count"):
            os.remove(os.path.join(raw, name))
    timings["total"] = time.perf_counter() - t0
    timings["per_view"] = per_view  # the first view's renders also build the BVH; later ones reuse it
    timings["device"] = device
    timings["rss_mb"] = rss_mb()
    cpu1 = os.times()
    timings["cpu_s"] = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)  # this process, all threads
    timings["cpus"] = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    timings["pid"] = os.getpid()
    return timings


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


def main() -> int:
    watch_parent()
    limit_memory()
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # Blender's C-level output goes to stderr, keeping the protocol clean
    for line in sys.stdin:
        path = line.strip()
        if not path:
            break
        try:
            with open(path) as f:
                job = json.load(f)
            check_job(job)
            timings = run_job(job)
            answer = {"job": path, "ok": True, "timings": timings}
        except Exception as exc:  # reported to the parent, which records the failure
            traceback.print_exc(file=sys.stderr)
            answer = {"job": path, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        protocol.write(json.dumps(answer) + "\n")
        protocol.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
