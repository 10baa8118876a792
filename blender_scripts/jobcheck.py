"""Validation of a job before Blender sees it (pure Python; used by the worker and tests).

``check_job(job)`` raises ``JobError`` naming the first field that is missing,
of the wrong type or out of range, so a hand-edited or corrupted job fails
with a clear message instead of a Blender traceback or a silent wrong render.
"""

from __future__ import annotations

import math
import os


class JobError(ValueError):
    pass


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


def _get(mapping, key, where):
    if not isinstance(mapping, dict) or key not in mapping:
        raise JobError(f"{where}{key}: missing")
    return mapping[key]


def check_job(job) -> None:
    if not isinstance(job, dict):
        raise JobError("job: expected a JSON object")
    if _get(job, "version", "") != 1:
        raise JobError(f"version: unsupported job version {job.get('version')!r} (expected 1)")
    path = _get(_get(job, "mesh", ""), "path", "mesh.")
    if not isinstance(path, str) or not os.path.isfile(path):
        raise JobError(f"mesh.path: {path!r} is not a file")
    nocs = _get(job, "nocs", "")
    centre = _get(nocs, "centre", "nocs.")
    if not isinstance(centre, list) or len(centre) != 3:
        raise JobError("nocs.centre: expected 3 numbers")
    for i, x in enumerate(centre):
        _number(f"nocs.centre[{i}]", x)
    _number("nocs.diagonal", _get(nocs, "diagonal", "nocs."), lo=1e-12)
    render = _get(job, "render", "")
    width = _number("render.width", _get(render, "width", "render."), 1, 16384, integer=True)
    height = _number("render.height", _get(render, "height", "render."), 1, 16384, integer=True)
    _number("render.samples", _get(render, "samples", "render."), 1, 65536, integer=True)
    _number("render.layers", _get(render, "layers", "render."), 1, 64, integer=True)
    _number("render.seed", _get(render, "seed", "render."), 0, 2**32 - 1, integer=True)
    _number("render.max_bounces", render.get("max_bounces", 3), 0, 1024, integer=True)
    if render.get("device", "cpu") not in ("cpu", "cuda", "optix", "auto"):
        raise JobError(f"render.device: {render.get('device')!r} is not cpu, cuda, optix or auto")
    if render.get("engine", "cycles") not in ("cycles", "eevee"):
        raise JobError(f"render.engine: {render.get('engine')!r} is not cycles or eevee")
    if render.get("denoise", "fast") not in ("fast", "accurate", "none"):
        raise JobError(f"render.denoise: {render.get('denoise')!r} is not fast, accurate or none")
    near = _number("render.clip_start", _get(render, "clip_start", "render."), 1e-12)
    _number("render.clip_end", _get(render, "clip_end", "render."), near * (1 + 1e-9))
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
        for m, light in enumerate(view.get("lights", [])):
            lw = f"{where}lights[{m}]."
            _matrix(lw + "matrix_world", _get(light, "matrix_world", lw), 4, 4)
            _number(lw + "energy", _get(light, "energy", lw), 0)
            _number(lw + "size", _get(light, "size", lw), 0)
    raw = _get(job, "raw_dir", "")
    if not isinstance(raw, str) or not raw:
        raise JobError("raw_dir: expected a folder path")
