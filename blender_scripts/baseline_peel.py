"""Benchmark-only: the naive per-layer depth peel that ``benchmarks/view_phases.py`` times
against the worker's two-render peel. Production runs never import this module.

``blender_scripts/worker.py`` imports it lazily, only for a job whose
``render.peel_mode`` is ``"per_layer"`` (the benchmark sets it; see
``shapenetcoco/pipeline/job.py``). It runs inside the worker, on the worker's
scene, camera and peel materials, and writes the same ``peel_<view>.exr`` as
the two-render path, so the benchmark can check that both give the same maps.
It needs no ``import bpy`` of its own: the worker hands it its Blender objects
and the two helpers it uses (``place_camera``, ``render_to``).
"""

from __future__ import annotations

import os

import numpy as np

from shapenetcoco.dataset.exr import read_channels, write_channels, write_grey_rgb
from shapenetcoco.pipeline.job import (PASS_ALBEDO_LAST, PASS_DEPTH_LAST, PASS_HITS, PASS_NOCS_LAST, RAW_PEEL,
                                       layer_pass, raw_name)

LAST = tuple(f"{PASS_NOCS_LAST}.{c}" for c in "RGB") + (f"{PASS_DEPTH_LAST}.X",) + tuple(
    f"{PASS_ALBEDO_LAST}.{c}" for c in "RGB")
FIRST = {f"{PASS_NOCS_LAST}.{c}": f"{layer_pass('nocs', 0)}.{c}" for c in "RGB"} | {
    f"{PASS_DEPTH_LAST}.X": f"{layer_pass('depth', 0)}.X"}


def peel_per_layer(scene, cam, views, raw, width, height, count_image, *, place_camera, render_to) -> float:
    """Naive baseline (benchmarks only): one render per peel layer until a layer is empty.

    Layer k is selected by a constant count image of k + 1 (so the "last" AOVs
    gate on Transparent Depth == k); the layers are then combined in numpy
    into the same outputs as the two-render path. Returns the seconds spent
    rendering.
    """
    limit = scene.cycles.transparent_max_bounces  # the worker's MAX_TRANSPARENT_BOUNCES (set_peel_quality)
    seconds = 0.0
    for view in views:
        place_camera(cam, view, width, height)
        layers = []
        while True:
            k = len(layers)
            path = os.path.join(raw, f"count_k{k:04d}_{view['index']:04d}.exr")
            write_grey_rgb(path, np.full((height, width), k + 1, np.float32))
            count_image.filepath = path
            count_image.reload()
            out = os.path.join(raw, f"layer_{view['index']:04d}_{k:04d}.exr")
            seconds += render_to(scene, out, True)
            passes = read_channels(out)
            os.remove(out)
            hit = passes[f"{PASS_DEPTH_LAST}.X"] > 0
            if not hit.any() or k >= limit:
                break
            layers.append((hit, passes))
        hits = np.zeros((height, width), np.float32)
        combined = {f"ViewLayer.{name}": np.zeros((height, width), np.float32) for name in
                    LAST + tuple(FIRST.values())}
        for k, (hit, passes) in enumerate(layers):
            hits += hit
            for name in LAST:
                combined[f"ViewLayer.{name}"][hit] = passes[name][hit]
                if k == 0 and name in FIRST:
                    combined[f"ViewLayer.{FIRST[name]}"][hit] = passes[name][hit]
        combined[f"ViewLayer.{PASS_HITS}.X"] = hits
        write_channels(os.path.join(raw, raw_name(RAW_PEEL, view["index"])), combined, compression="none")
    return seconds
