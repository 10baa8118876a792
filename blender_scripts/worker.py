"""Blender worker: renders the views of one instance per job, many jobs per process.

Runs with the ``bpy`` module (Blender 5.0.1 as a Python module)::

    python blender_scripts/worker.py            # jobs read from stdin, one JSON path per line

For each job path the worker renders every view and answers on the protocol
stream (the process's original stdout; Blender's own chatter is sent to stderr)
with one JSON line: ``{"job": path, "ok": true, "timings": {...}}`` or
``{"job": path, "ok": false, "error": "..."}``.  An empty line or EOF ends the
worker.  The job format is documented and checked in ``shapenetcoco/jobschema.py``;
everything random is decided by the driver (``shapenetcoco/plan.py``), so a job
file fully determines its outputs.

Outputs, all in the job's ``raw_dir`` (uncompressed EXR, read back by
``shapenetcoco/render.py`` and turned into the dataset files):

- ``rgb_<4-digit view>.exr``: shaded Cycles render, RGBA float, premultiplied linear
  (film transparent), one per view.
- ``peel_<4-digit view>.exr``: multilayer EXR of the depth-peeling AOVs: ``hits``,
  ``nocs_k`` / ``depth_k`` for the first ``layers`` hits, ``nocs_last``,
  ``depth_last``, ``albedo_last`` (the last hit along each pixel's ray,
  whatever the number of hits).

Depth peeling (docs/design.md, "Depth peeling in Cycles"): all materials become a Transparent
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
import os
import shutil
import sys
import time
import traceback


HERE = os.path.dirname(os.path.abspath(__file__))
# this folder (pinning, scene_setup, baseline_peel); run from a source checkout, also the
# checkout, so that the worker uses the shapenetcoco package beside it. Installed, this
# folder is shapenetcoco/blender_scripts/ and the package is importable as it is (its parent
# must never go on sys.path: shapenetcoco/io/ would shadow the standard library's io).
sys.path.insert(0, HERE)
_CHECKOUT = os.path.dirname(HERE)
if os.path.isfile(os.path.join(_CHECKOUT, "shapenetcoco", "__init__.py")):
    sys.path.insert(1, _CHECKOUT)
from pinning import claim_cores  # noqa: E402

# before import bpy: TBB and Blender size their thread pools from the affinity mask (see pinning.py)
PINNED_CORES = claim_cores()
import bpy  # noqa: E402

import numpy as np  # noqa: E402

from shapenetcoco.io.exr import read_channels, write_grey_rgb  # noqa: E402
from shapenetcoco.jobschema import JobError, check_job  # noqa: E402,F401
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
    make_camera,
    place_camera,
    place_lights,
)

COUNT_IMAGE_NAME = "__peel_count"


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


# --------------------------------------------------------------------------- job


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
    world = setup_world(scene, job.get("world", {}))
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
            set_environment(world, view.get("environment"))
            per_view["rgb"].append(render_to(scene, os.path.join(raw, f"rgb_{view['index']:04d}.exr"), False))
            timings["rgb"] += per_view["rgb"][-1]
        for obj in lights:
            obj.hide_render = True
        set_environment(world, None)  # the peel renders see no light
        scene.render.engine = "CYCLES"

    t1 = time.perf_counter()
    layers = int(settings.get("layers", 1))
    count_path = os.path.join(raw, "count.exr")
    write_grey_rgb(count_path, np.ones((height, width), np.float32))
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
        from baseline_peel import peel_per_layer  # benchmark-only baseline, never loaded in production

        timings["peel"] += peel_per_layer(scene, cam, views, raw, width, height, count_image,
                                          place_camera=place_camera, render_to=render_to)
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
        write_grey_rgb(view_count, read_channels(first)["hits.X"])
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
