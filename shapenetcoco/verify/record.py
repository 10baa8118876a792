"""The dataset's record checked against itself: dataset.json's config and seed, each job,
each view's Camera.json and the view counts.

Hashes prove that a file is the one the manifest lists; they cannot prove that the manifest,
dataset.json and the jobs still describe one run (an edit that changes a file and its
manifest line together passes every hash). So verify plans each instance again from
dataset.json's config and seed (``pipeline.plan.planned_views``, the generator's own code)
and compares:

- the view count: dataset.json's ``config.views``, the manifest line's ``views``, the job's
  views and the Camera.json files present;
- per view, the job's ``K``, ``world_to_camera`` and lights, and Camera.json's ``K``,
  ``world_to_camera``, azimuth, elevation and distance, with the planned ones;
- the job's ``render`` object with the one the config gives (all but the device, which
  is how the run went, not what it made), and its NOCS box with every Camera.json's.

Floats are compared within :data:`TOLERANCE` (relative), so that a dataset verified on
another machine (another libm) is not failed for a last-bit difference. Every mismatch is one
``record`` problem naming the file and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..dataset import contract
from ..dataset.jsonfile import parse_json
from ..pipeline.job import DEFAULTS
from ..pipeline.plan import planned_views, render_section
from ..pipeline.settings import RenderSettings

TOLERANCE = 1e-9
CHECK = "record"


def settings_of(meta: dict | None) -> tuple[RenderSettings | None, str]:
    """The RenderSettings of dataset.json's config, or None and why they cannot be read."""
    config = meta.get("config") if isinstance(meta, dict) else None
    if not isinstance(config, dict):
        return None, "dataset.json has no config object"
    try:
        return RenderSettings.from_record(config), ""
    except (TypeError, ValueError, KeyError) as exc:
        return None, f"dataset.json's config is not one this version reads ({type(exc).__name__}: {exc})"


def _differs(a, b) -> bool:
    """True where two JSON values differ: the same keys and lengths, numbers within
    TOLERANCE (relative to their size), everything else equal."""
    if isinstance(a, dict) or isinstance(b, dict):
        return not (isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys()) or \
            any(_differs(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)) or isinstance(a, np.ndarray) \
            or isinstance(b, np.ndarray):
        try:
            a, b = list(a), list(b)
        except TypeError:
            return True
        return len(a) != len(b) or any(_differs(x, y) for x, y in zip(a, b))
    numbers = (int, float, np.integer, np.floating)
    if isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool) and not isinstance(b, bool):
        return not abs(float(a) - float(b)) <= TOLERANCE * max(1.0, abs(float(a)), abs(float(b)))
    return a != b


def _read(out: Path, rel: str, problem) -> dict | None:
    try:
        path = contract.inside(out, rel)
        value = parse_json(path.read_bytes(), rel, expect=dict)
    except FileNotFoundError:
        problem(rel, CHECK, "missing: the instance's record of how it was made")
        return None
    except (OSError, ValueError, contract.UnsafePath) as exc:
        problem(rel, CHECK, f"cannot be read ({exc})")
        return None
    return value


def check_record(out: Path, record: dict, meta: dict | None, problem) -> None:
    """Compare one instance's job and Camera.json files with what dataset.json's config and
    seed plan for it; ``problem(path, check, message)`` gets each mismatch."""
    settings, why = settings_of(meta)
    key = contract.record_key(record)
    job_rel = str(contract.job_rel(key))
    if settings is None:
        problem(job_rel, CHECK, f"not compared with dataset.json: {why}")
        return
    job = _read(out, job_rel, problem)
    if job is None:
        return
    views = job.get("views")
    nocs = job.get("nocs") if isinstance(job.get("nocs"), dict) else {}
    try:
        centre, diagonal = np.asarray(nocs["centre"], dtype=np.float64), float(nocs["diagonal"])
        if centre.shape != (3,) or not diagonal > 0 or not isinstance(views, list):
            raise ValueError("nocs.centre, nocs.diagonal or views has the wrong shape")
    except (KeyError, TypeError, ValueError) as exc:
        problem(job_rel, CHECK, f"not a job this version reads ({exc})")
        return
    planned = planned_views(settings, key, centre, diagonal)
    counts = {"dataset.json config.views": len(planned), "the manifest line": record["views"],
              "the job": len(views)}
    if len(set(counts.values())) > 1:
        said = ", ".join(f"{where} {n}" for where, n in counts.items())
        problem(job_rel, CHECK, f"view counts disagree ({said}): views were cut or added, or dataset.json changed")
    expected = render_section(settings, key, [v["distance"] for v in planned], diagonal,
                              device=str((job.get("render") or {}).get("device", "")))
    render = job.get("render") if isinstance(job.get("render"), dict) else {}
    # a key the job leaves out renders with the worker's default (job.DEFAULTS), as in a job of
    # an earlier version; keys this version does not plan are not its to judge
    render = {**{k[len("render."):]: v for k, v in DEFAULTS.items() if k.startswith("render.")}, **render}
    changed = sorted(k for k in expected if _differs(render.get(k), expected.get(k)))
    if changed:
        shown = ", ".join(f"{k} {render.get(k)!r} (config gives {expected.get(k)!r})" for k in changed[:4])
        problem(job_rel, CHECK, f"render settings differ from dataset.json's config: {shown}")
    if _differs(job.get("world"), settings.world):
        problem(job_rel, CHECK, "world differs from dataset.json's config")
    for index, plan in enumerate(planned[:min(len(views), record["views"])]):
        _check_view(out, record, key, index, plan, views[index], centre, diagonal, job_rel, problem)


def _check_view(out, record, key, index, plan, job_view, centre, diagonal, job_rel, problem) -> None:
    where = f"{job_rel} view {index}"
    if not isinstance(job_view, dict):
        problem(job_rel, CHECK, f"view {index} is not an object")
        return
    for field in ("K", "world_to_camera"):
        if _differs(job_view.get(field), plan[field]):
            problem(job_rel, CHECK, f"view {index}: {field} differs from what dataset.json's config and seed "
                                    "give (the job or dataset.json was changed)")
    if "environment" not in job_view and _differs(job_view.get("lights"), plan["lights"]):
        problem(job_rel, CHECK, f"view {index}: lights differ from what dataset.json's config and seed give")
    camera_rel = str(contract.instance_rel(record["split"], key) / contract.frame_name(index, contract.CAMERA.suffix))
    camera = _read(out, camera_rel, problem)
    if camera is None:
        return
    for field in ("K", "world_to_camera", "azimuth", "elevation", "distance"):
        if _differs(camera.get(field), plan[field]):
            problem(camera_rel, CHECK, f"{field} differs from {where} and from what dataset.json's config and seed "
                                       "give (the camera record was changed)")
    box = camera.get("nocs") if isinstance(camera.get("nocs"), dict) else {}
    if _differs(box.get("centre"), centre) or _differs(box.get("diagonal"), diagonal):
        problem(camera_rel, CHECK, f"nocs box differs from {job_rel}'s")
