"""Scene setup inside Blender: render settings, device, mesh import, world, camera, lights.

Imported by ``worker.py`` after it has claimed its cores (``pinning.py``), since
importing bpy starts Blender's thread pools.
"""

from __future__ import annotations

import os

import bpy
import numpy as np
from mathutils import Matrix

MAX_TRANSPARENT_BOUNCES = 1024  # Blender's upper limit for transparent bounces
# a panorama-lit view without lights turns the scene for meshes up to this size (moving them costs
# Cycles about 0.085 s per view, its BVH); a bigger one turns the world's look-up and takes all ``samples``
TURN_SCENE_MAX_TRIANGLES = 250_000
DENOISE_PASSES = {"albedo_normal": "RGB_ALBEDO_NORMAL", "albedo": "RGB_ALBEDO", "none": "RGB"}  # OIDN guides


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
    cycles.seed = int(settings["seed"]) % (2**31)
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
    if settings["engine"] == "eevee":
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
    cycles.max_bounces = int(settings["max_bounces"])
    cycles.diffuse_bounces = min(cycles.max_bounces, 2)
    cycles.glossy_bounces = min(cycles.max_bounces, 2)
    cycles.transmission_bounces = min(cycles.max_bounces, 4)
    cycles.transparent_max_bounces = 8
    cycles.caustics_reflective = False
    cycles.caustics_refractive = False
    cycles.pixel_filter_type = "BLACKMAN_HARRIS"
    cycles.filter_width = 1.5
    cycles.use_light_tree = bool(settings["light_tree"])
    cycles.sampling_pattern = settings["sampling_pattern"].upper()
    threshold = float(settings["adaptive_threshold"])
    cycles.use_adaptive_sampling = threshold > 0
    if threshold > 0:
        cycles.adaptive_threshold = threshold
        cycles.adaptive_min_samples = int(settings["adaptive_min_samples"])
    denoise = settings["denoise"]
    cycles.use_denoising = denoise != "none"
    if cycles.use_denoising:
        cycles.denoiser = "OPENIMAGEDENOISE"
        cycles.denoising_prefilter = "FAST" if denoise == "fast" else "ACCURATE"
        cycles.denoising_quality = settings["denoise_quality"].upper()
        cycles.denoising_input_passes = DENOISE_PASSES[settings["denoise_passes"]]
        cycles.denoising_use_gpu = False


def set_peel_quality(scene) -> None:
    """One sample through each pixel centre, no light bounces, every transparent hit."""
    cycles = scene.cycles
    cycles.samples = 1
    cycles.use_adaptive_sampling = False
    cycles.sampling_pattern = "TABULATED_SOBOL"  # the sample's 0.01-pixel jitter, whatever the RGB used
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
        coloured = len(obj.data.color_attributes) > 0
        if not obj.data.materials:
            obj.data.materials.append(default_material(white=coloured))
        if coloured:
            apply_vertex_colours(obj)
    if faces == 0:
        raise RuntimeError(f"{path} has no faces after import")
    return objects


def apply_vertex_colours(obj) -> None:
    """Multiply each material's base colour (factor or texture) by the mesh's colour
    attribute, as glTF does; the peel's albedo follows the Base Color input, so it gets
    the product too."""
    layer = obj.data.color_attributes[0].name
    for slot in obj.material_slots:
        material = slot.material
        if material is None or not material.use_nodes:
            continue
        coloured = material.copy()
        coloured.name = f"{material.name}__vertex_colours"
        nodes, links = coloured.node_tree.nodes, coloured.node_tree.links
        bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is None:
            continue
        base = bsdf.inputs["Base Color"]
        attribute = nodes.new("ShaderNodeVertexColor")
        attribute.layer_name = layer
        mix = nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        mix.blend_type = "MULTIPLY"
        mix.inputs["Factor"].default_value = 1.0
        a, b = (next(i for i in mix.inputs if i.type == "RGBA" and i.name == n) for n in "AB")
        result = next(o for o in mix.outputs if o.type == "RGBA")
        if base.is_linked:
            links.new(base.links[0].from_socket, a)
        else:
            a.default_value = tuple(base.default_value)
        links.new(attribute.outputs["Color"], b)
        links.new(result, base)
        slot.material = coloured


def default_material(white: bool = False):
    """Grey for a mesh without material; white where vertex colours give the colour."""
    name = "__default_white" if white else "__default"
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (1.0, 1.0, 1.0, 1.0) if white else (0.7, 0.7, 0.7, 1.0)
        if white:  # scanned colours carry their own shading: no added highlight
            bsdf.inputs["Specular IOR Level"].default_value = 0.0
            bsdf.inputs["Roughness"].default_value = 1.0
    return mat


def setup_world(scene, world_spec: dict, panoramas, map_resolution: int) -> dict:
    """The world: a constant background colour, and a switchable environment branch.

    Returns the handle that :func:`set_environment` takes. The environment branch looks
    the panorama up in direction ``rotation @ d`` for a world direction ``d``: three dot
    products with the matrix rows (not a Mapping node, whose Euler order would be one more
    convention to get right). It holds one Environment Texture per path of ``panoramas``
    (every panorama of the job), chained through Mix nodes whose factors pick one: a view
    then changes only values, while assigning another image to a texture node makes Cycles
    rebuild its BVH (and reload the image). Cycles folds the factors away: the shader
    looks up the chosen panorama alone, the same as one texture node.
    """
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    background = nodes.get("Background")
    colour = world_spec["color"]
    strength = float(world_spec["strength"])
    background.inputs["Color"].default_value = (*colour, 1.0)
    background.inputs["Strength"].default_value = strength
    coords = nodes.new("ShaderNodeTexCoord")
    rows = []
    combine = nodes.new("ShaderNodeCombineXYZ")
    for axis in "XYZ":
        dot = nodes.new("ShaderNodeVectorMath")
        dot.operation = "DOT_PRODUCT"
        links.new(coords.outputs["Generated"], dot.inputs[0])  # the world direction of the ray
        links.new(dot.outputs["Value"], combine.inputs[axis])
        rows.append(dot)
    chain, factors, output = [], {}, None
    for path in sorted(set(panoramas)):
        texture = nodes.new("ShaderNodeTexEnvironment")
        texture.interpolation = "Linear"
        texture.image = load_radiance(path)
        links.new(combine.outputs["Vector"], texture.inputs["Vector"])
        chain.append(path)
        if output is None:
            output = texture.outputs["Color"]
            continue
        mix = nodes.new("ShaderNodeMix")  # factor 0: what came before, 1: this panorama
        mix.data_type = "RGBA"
        a, b = (next(i for i in mix.inputs if i.type == "RGBA" and i.name == n) for n in "AB")
        links.new(output, a)
        links.new(texture.outputs["Color"], b)
        output = next(o for o in mix.outputs if o.type == "RGBA")
        factors[path] = mix.inputs["Factor"]
    scene.world = world
    return {"world": world, "background": background, "rows": rows, "chain": chain, "factors": factors,
            "output": output, "colour": (*colour, 1.0), "strength": strength, "linked": None,
            "map_resolution": int(map_resolution)}


def load_radiance(path: str):
    image = bpy.data.images.load(path, check_existing=True)
    try:
        image.colorspace_settings.name = "Linear Rec.709"  # EXR default; radiance, not colour data
    except TypeError:
        pass
    return image


def change(owner, name: str, value) -> None:
    """Set ``owner.name`` only when it differs from ``value``."""
    if getattr(owner, name) != value:
        setattr(owner, name, value)


def set_environment(handle: dict, environment: dict | None, turned: bool = False) -> None:
    """Light with an equirectangular panorama (``{"path", "rotation", "strength"}``, one of
    the ``panoramas`` the world was set up with), or with the constant world colour when
    ``environment`` is None. ``turned``: the scene is drawn in the panorama's frame
    (:func:`place_view`), so the world looks the panorama up without a rotation."""
    world = handle["world"]
    links = world.node_tree.links
    background = handle["background"]
    if environment is None:
        if handle["linked"] is not None:
            links.remove(handle["linked"])
            handle["linked"] = None
        background.inputs["Color"].default_value = handle["colour"]
        background.inputs["Strength"].default_value = handle["strength"]
        world.cycles.sampling_method = "AUTOMATIC"
        return
    path = environment["path"]
    if path not in handle["chain"]:
        raise RuntimeError(f"environment {path} is not among the panoramas the world was set up with")
    # Cycles builds the importance map again before a render whenever the world shader changed
    # (1024x512: ~0.12 s on one core; 512: ~0.03 s); moving the camera, lights or mesh does not.
    # Values are set only when they change: setting one, even to its value, updates the shader.
    change(world.cycles, "sampling_method", "MANUAL")
    change(world.cycles, "sample_map_resolution", handle["map_resolution"])
    chosen = handle["chain"].index(path)
    for i, name in enumerate(handle["chain"]):
        if name in handle["factors"]:
            change(handle["factors"][name], "default_value", 1.0 if i == chosen else 0.0)
    rotation = np.eye(3) if turned else environment["rotation"]
    for dot, row in zip(handle["rows"], rotation):
        value = np.asarray(row, np.float32)  # the socket's precision: equal values compare equal
        if not np.array_equal(np.asarray(dot.inputs[1].default_value, np.float32), value):
            dot.inputs[1].default_value = value.tolist()
    change(background.inputs["Strength"], "default_value", float(np.float32(environment["strength"])))
    if handle["linked"] is None:
        handle["linked"] = links.new(handle["output"], background.inputs["Color"])


def turns_scene(objects) -> bool:
    """Whether a view lit by the panorama alone turns the scene into the panorama's frame
    (:func:`place_view`) rather than the world's look-up: moving a mesh costs Cycles about
    0.34 us per triangle (it rebuilds the BVH, as it does when a light moves), against the
    importance map's rebuild after the world shader changed (which keeps the BVH)."""
    return sum(len(obj.data.polygons) for obj in objects) <= TURN_SCENE_MAX_TRIANGLES


def place_view(scene, cam, objects, lights: list, world: dict, view: dict, width: int, height: int,
               turned: bool) -> list:
    """Camera, lights and environment of one shaded view; returns the light objects.

    A panorama lights the view with direction ``R @ d`` for a world direction ``d`` (``R``:
    ``environment["rotation"]``). With ``turned`` the mesh, camera and lights are drawn
    rotated by ``R`` and the world looks ``d`` up unrotated: the same image, and the world
    shader changes only with the panorama, so Cycles keeps its importance map across the
    views that share one. Without it (or with no panorama) the scene stays in world
    coordinates and the world's look-up turns."""
    environment = view.get("environment")
    frame = np.eye(4)
    if turned and environment is not None:
        frame[:3, :3] = np.asarray(environment["rotation"], dtype=np.float64)
    place_camera(cam, view, width, height, frame)
    lights = place_lights(scene, view["lights"], lights, frame)
    matrix = Matrix(frame.tolist())
    for obj in objects:
        if obj.matrix_world != matrix:
            obj.matrix_world = matrix
    set_environment(world, environment, turned=turned and environment is not None)
    return lights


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


def place_camera(cam, view: dict, width: int, height: int, frame: np.ndarray | None = None) -> None:
    """Exact pinhole: pixel (u, v) of OpenCV (centre at integers) is Blender's [u, u+1].
    ``frame``: a ``(4, 4)`` rotation the whole scene is drawn in (:func:`place_view`)."""
    K = np.asarray(view["K"], dtype=np.float64)
    fx, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    data = cam.data
    data.lens = fx * data.sensor_width / width
    data.shift_x = (width / 2.0 - (cx + 0.5)) / width
    data.shift_y = ((cy + 0.5) - height / 2.0) / width
    camera_to_world = np.linalg.inv(np.asarray(view["world_to_camera"], dtype=np.float64))
    blender = camera_to_world @ np.diag([1.0, -1.0, -1.0, 1.0])
    if frame is not None:
        blender = frame @ blender
    cam.matrix_world = Matrix(blender.tolist())  # rows; a nested list would be read as columns


def place_lights(scene, lights: list, existing: list, frame: np.ndarray | None = None) -> list:
    """Lights given in world coordinates by the job (decided per view in Python), drawn
    in ``frame`` (a ``(4, 4)`` rotation, :func:`place_view`) when given."""
    while len(existing) < len(lights):
        data = bpy.data.lights.new(f"light{len(existing)}", type="AREA")
        obj = bpy.data.objects.new(data.name, data)
        scene.collection.objects.link(obj)
        existing.append(obj)
    for obj, spec in zip(existing, lights):
        obj.hide_render = False
        obj.data.energy = float(spec["energy"])
        obj.data.size = float(spec["size"])
        obj.data.color = spec["color"]
        matrix = np.asarray(spec["matrix_world"], dtype=np.float64)
        obj.matrix_world = Matrix((matrix if frame is None else frame @ matrix).tolist())
    for obj in existing[len(lights):]:
        obj.hide_render = True
    return existing


def mesh_vertices(objects) -> np.ndarray:
    """(N, 3) float64 world coordinates of every vertex (``matrix_world`` is the identity)."""
    parts = []
    for obj in objects:
        flat = np.empty(3 * len(obj.data.vertices), np.float64)
        obj.data.vertices.foreach_get("co", flat)
        parts.append(flat.reshape(-1, 3))
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def object_box(vertices: np.ndarray, view: dict, width: int, height: int, margin: int) -> tuple:
    """Pixel box ``(x0, y0, x1, y1)`` (OpenCV columns [x0, x1), rows [y0, y1)) holding every
    pixel whose samples can see the mesh: the bounding box of the projected vertices (the
    projection of every triangle lies in their convex hull) grown by ``margin`` pixels.
    The whole image when a vertex lies at or behind the camera plane."""
    w2c = np.asarray(view["world_to_camera"], dtype=np.float64)
    K = np.asarray(view["K"], dtype=np.float64)
    p = vertices @ w2c[:3, :3].T + w2c[:3, 3]
    full = (0, 0, width, height)
    if len(p) == 0 or (p[:, 2] <= 1e-9 * max(1.0, float(np.abs(p).max()))).any():
        return full
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    x0 = max(int(np.floor(u.min())) - margin, 0)
    x1 = min(int(np.ceil(u.max())) + margin + 1, width)
    y0 = max(int(np.floor(v.min())) - margin, 0)
    y1 = min(int(np.ceil(v.max())) + margin + 1, height)
    if x0 >= x1 or y0 >= y1:  # entirely outside the image: one pixel, nothing in it
        return (0, 0, 1, 1)
    return (x0, y0, x1, y1)


def set_border(scene, box: tuple, width: int, height: int) -> None:
    """Render only ``box`` (OpenCV pixel box, rows from the top), cropped to it; the whole
    image turns the border off. Blender truncates ``border * size`` to whole pixels (rows
    counted from the bottom), so the border aims at pixel centres."""
    render = scene.render
    if tuple(box) == (0, 0, width, height):
        render.use_border = False
        render.use_crop_to_border = False
        return
    x0, y0, x1, y1 = box
    render.use_border = True
    render.use_crop_to_border = True
    render.border_min_x = (x0 + 0.5) / width
    render.border_max_x = min((x1 + 0.5) / width, 1.0)
    render.border_min_y = (height - y1 + 0.5) / height
    render.border_max_y = min((height - y0 + 0.5) / height, 1.0)
