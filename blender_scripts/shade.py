"""The shaded peeled colour (``render.peel_colour: "shaded"``; docs/design.md, "Depth peeling
in Cycles"): after the peel, every view rendered once more with its own lights, world, samples
and denoiser, every material transparent where the shading point lies in front of the pixel's
last hit (``peel.build_shaded_material``), the threshold of "in front" from one more portal
peel render of the last hit's depth at ``FRONT_SCALE`` x the image's resolution over the
object's box (the map covers that box; Window coordinates are mapped onto it). Its colour,
un-premultiplied, replaces ``albedo_last`` in ``peel_<view>.exr`` on the mask.

Called by ``worker.py`` (which passes its render helpers: ``render_box``, ``render_to``).
"""

from __future__ import annotations

import os
import time

import bpy
import numpy as np

from shapenetcoco.dataset.exr import read_channels, write_channels, write_grey_rgb
from shapenetcoco.pipeline.job import PASS_ALBEDO_LAST, PASS_DEPTH_LAST, PASS_HITS, RAW_PEEL, layer_pass, raw_name
from peel import CATCHER_NAME, build_shaded_material
from scene_setup import (MAX_TRANSPARENT_BOUNCES, object_box, place_camera, place_lights, set_border, set_environment,
                         set_shading_quality)

FRONT_IMAGE_NAME = "__peel_front"
FRONT_TOLERANCE = 1e-3  # bounding-box diagonals: a shading point this near the last hit is not in front of it
FRONT_SCALE = 4         # the threshold map's pixels per image pixel, each way


def front_threshold(depth: np.ndarray, mask: np.ndarray, diagonal: float) -> np.ndarray:
    """Per pixel of a last-hit depth map, the camera depth below which a shading point lies in
    front of the pixel's last hit: its depth at the pixel centre, less half its largest
    difference to a neighbour (of 8) on the mask (a slanted last surface lies that much nearer
    at the pixel's edge, steeply so near a silhouette: none of it may turn transparent), less
    ``FRONT_TOLERANCE`` diagonals; 0 off the mask (nothing there is removed). Near a silhouette
    the surfaces in front and the last one meet within a pixel's depth spread: those of them
    within it stay opaque, a band that ``FRONT_SCALE`` (the map rendered at 4x the image's
    resolution) keeps to a quarter of an image pixel."""
    d = np.where(mask, depth, np.nan).astype(np.float64)
    h, w = d.shape
    spread = np.zeros_like(d)
    pad = np.pad(d, 1, constant_values=np.nan)
    for dy in range(3):
        for dx in range(3):
            step = np.abs(pad[dy:dy + h, dx:dx + w] - d)
            spread = np.where(np.isfinite(step), np.maximum(spread, step), spread)
    return np.where(mask, d - 0.5 * spread - FRONT_TOLERANCE * diagonal, 0.0).astype(np.float32)


def fine_depth(scene, cam, view, box, width: int, height: int, raw: str, render_to) -> tuple[np.ndarray, np.ndarray]:
    """(last-hit depth, mask) of ``view`` at ``FRONT_SCALE`` x the image's resolution over ``box``
    only (arrays of the box's size times the scale), from a portal peel render (its materials and
    catcher in place): the same camera with its intrinsics scaled, so the map covers the same
    frame."""
    s = FRONT_SCALE
    render = scene.render
    render.resolution_x, render.resolution_y = width * s, height * s
    K = np.asarray(view["K"], dtype=np.float64)
    fine = dict(view, K=[[K[0, 0] * s, 0.0, (K[0, 2] + 0.5) * s - 0.5], [0.0, K[1, 1] * s, (K[1, 2] + 0.5) * s - 0.5],
                         [0.0, 0.0, 1.0]])
    place_camera(cam, fine, width * s, height * s)
    x0, y0, x1, y1 = box
    path = os.path.join(raw, f"fine_{view['index']:04d}.exr")
    wanted = (f"{PASS_HITS}.X", f"{PASS_DEPTH_LAST}.X", f"{layer_pass('depth', 0)}.X")
    try:
        set_border(scene, (x0 * s, y0 * s, x1 * s, y1 * s), width * s, height * s)
        render_to(scene, path, True)
        channels = read_channels(path)
    finally:
        render.resolution_x, render.resolution_y = width, height
    os.remove(path)
    shape = ((y1 - y0) * s, (x1 - x0) * s)
    if channels[wanted[0]].shape != shape:
        raise RuntimeError(f"border render of the last hit's depth is {channels[wanted[0]].shape}, expected {shape}")
    mask = channels[wanted[0]] >= 0.5
    depth = channels[wanted[1]]
    # a returning ray that missed a grazing silhouette (fill_misses): the first hit, nearer, keeps more opaque
    depth = np.where(mask & ~(depth > 0), channels[wanted[2]], depth)
    return depth, mask


def shade_views(job, scene, world, objects, originals, vertices, cam, lights, timings: dict, per_view: dict,
                per_view_cpu: dict, *, render_box, render_to, keep, margin: int) -> None:
    """The shaded colour of the last hit (``peel_colour: "shaded"``), after the peel: every view
    rendered again with its lights and world, the surfaces in front of its last hit made
    transparent; the colour, un-premultiplied, replaces ``albedo_last`` in ``peel_<view>.exr``."""
    settings = job["render"]
    width, height = settings["width"], settings["height"]
    raw = job["raw_dir"]
    diagonal = float(job["nocs"]["diagonal"])
    full = (0, 0, width, height)
    t1 = time.perf_counter()
    fronts: dict[int, str] = {}
    fine_seconds: dict[int, float] = {}
    fine_cpu: dict[int, float] = {}
    for view in job["views"]:  # the peel's materials and catcher still in place
        start, cpu = time.perf_counter(), time.process_time()
        box = object_box(vertices, view, width, height, margin) if vertices is not None else full
        depth, mask = fine_depth(scene, cam, view, box, width, height, raw, render_to)
        # a new file name per view: a changed filepath reaches Cycles' persistent data
        fronts[view["index"]] = (os.path.join(raw, f"front_{view['index']:04d}.exr"), box)
        write_grey_rgb(fronts[view["index"]][0], front_threshold(depth, mask, diagonal))
        fine_seconds[view["index"]] = time.perf_counter() - start
        fine_cpu[view["index"]] = time.process_time() - cpu
    timings["shade_depth"] = sum(fine_seconds.values())  # part of "shade"
    t1 = time.perf_counter()
    catcher = bpy.data.objects.get(CATCHER_NAME)
    if catcher is not None:
        bpy.data.objects.remove(catcher, do_unlink=True)
    view_layer = scene.view_layers[0]
    for aov in list(view_layer.aovs):
        view_layer.aovs.remove(aov)
    view_layer.use_pass_combined = True
    cam.data.clip_end = float(settings["clip_end"])
    scene.render.engine = "CYCLES"  # the shaded colour always comes from Cycles (EEVEE: the RGB only)
    set_shading_quality(scene, settings)
    scene.cycles.transparent_max_bounces = MAX_TRANSPARENT_BOUNCES  # through every surface in front
    scene.cycles.min_transparent_bounces = MAX_TRANSPARENT_BOUNCES
    front_path = os.path.join(raw, "front.exr")
    write_grey_rgb(front_path, np.zeros((1, 1), np.float32))
    front_image = bpy.data.images.load(front_path)
    front_image.name = FRONT_IMAGE_NAME
    front_image.colorspace_settings.name = "Non-Color"
    cache: dict = {}
    for obj, materials in zip(objects, originals):
        for slot, original in zip(obj.material_slots, materials):
            key = original.name if original else None
            if key not in cache:
                cache[key] = build_shaded_material(original, front_image)
            slot.material = cache[key][0]
    timings["setup"] += time.perf_counter() - t1
    rgb_margin = int(settings["crop_margin"])
    seconds_of: dict[int, float] = {}
    cpu_of: dict[int, float] = {}
    for view in sorted(job["views"], key=lambda v: (v.get("environment") or {}).get("path", "")):
        cpu = time.process_time()
        index = view["index"]
        peel_path = os.path.join(raw, raw_name(RAW_PEEL, index))
        channels = read_channels(peel_path)
        mask = channels[f"{PASS_HITS}.X"] >= 0.5
        view_front, (x0, y0, x1, y1) = fronts[index]
        front_image.filepath = view_front
        front_image.reload()
        for _, offset, scale in cache.values():  # the map covers the view's box: Window -> its [0, 1]
            offset.default_value = (x0 / width, (height - y1) / height, 0.0)
            scale.default_value = (width / (x1 - x0), height / (y1 - y0), 1.0)
        place_camera(cam, view, width, height)
        lights = place_lights(scene, view["lights"], lights)
        set_environment(world, view.get("environment"))
        out = os.path.join(raw, f"shade_{index:04d}.exr")
        if vertices is not None:
            box = object_box(vertices, view, width, height, rgb_margin)
            seconds = sum(render_box(scene, out, False, box, width, height, keep))
        else:
            seconds = render_to(scene, out, False)
        rgba = read_channels(out)
        alpha = rgba["A"]
        seen = mask & (alpha > 1e-3)
        for c in "RGB":
            colour = np.zeros((height, width), np.float32)
            colour[seen] = rgba[c][seen] / np.minimum(alpha[seen], 1.0)
            channels[f"{PASS_ALBEDO_LAST}.{c}"] = colour
        write_channels(peel_path, channels, compression="none")
        for path in (out, view_front):
            os.remove(path)
        seconds_of[index] = seconds + fine_seconds[index]
        cpu_of[index] = time.process_time() - cpu + fine_cpu[index]
        timings["shade"] += seconds_of[index]
    per_view["shade"] = [seconds_of[v["index"]] for v in job["views"]]
    per_view_cpu["shade"] = [cpu_of[v["index"]] for v in job["views"]]
    for obj in lights:
        obj.hide_render = True
    bpy.data.images.remove(front_image)
    os.remove(front_path)
