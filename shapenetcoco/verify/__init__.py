"""``shapenetcoco verify OUT``: prove that a dataset is intact and geometrically right.

Checks (docs/accuracy.md gives each tolerance and the measurement behind it):

- structure: dataset.json, manifest, splits and folders agree; every file of
  the contract is present, decodes, and matches its sha256 and size; splits are
  disjoint and cover every instance; no stray files or unlisted folders;
- content: image sizes; NOCS in [0, 1]; masks, NOCS, depth and hit counts
  agree with each other; depth_01 >= depth_00; the 8-bit PNGs equal the EXR
  maps quantised; Color_00 is the background away from the object (white, or
  the recorded photo when its source is at hand); no NaN or Inf;
- cameras: K equals dataset.json's; world_to_camera is rigid and the inverse
  of camera_to_world; "position"/"rotation" agree with it (README "Cameras");
- geometry: every pixel's NOCS point, mapped to the world, projects back onto
  that pixel at the recorded depth; points of one view that another view sees
  unoccluded agree with its depth; the DLT of the NOCS correspondences
  recovers the camera; the union of all views' points matches the mesh
  surface (Chamfer x100).

Exit code 0: everything holds; 1: something failed; 2: bad usage.
"""

from __future__ import annotations

import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import click
import numpy as np

from .. import contract
from .instance import check_instance
from .report import InstanceResult, Problem, Report, Tolerances
from .structure import check_structure, generation_in_progress, read_dataset

__all__ = ["verify", "command", "Report", "Problem", "InstanceResult", "Tolerances"]


def _check_one(args):
    return check_instance(*args)


def verify(out: Path, quick: bool = False, workers: int = 1, progress: bool = True,
           tol: Tolerances = Tolerances(), mesh_root: str | None = None) -> Report:
    from tqdm import tqdm

    report = Report()
    report.in_progress = generation_in_progress(out)
    meta, records = read_dataset(out, report)
    check_structure(out, meta, records, report)
    partial = out / contract.PARTIAL_DIR
    if partial.exists() and any(partial.iterdir()):
        report.add(contract.PARTIAL_DIR, "structure", "unfinished instances are being written or were left by a "
                   "killed run (re-run generate to finish)")
    tasks = [(out, r, meta or {}, quick, tol, mesh_root) for r in records]
    bar = tqdm(total=len(tasks), unit="inst", desc="verify", disable=not progress, file=sys.stderr)
    if workers > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for result in pool.map(_check_one, tasks):
                report.instances.append(result)
                bar.update(1)
    else:
        for task in tasks:
            report.instances.append(_check_one(task))
            bar.update(1)
    bar.close()
    return report


@click.command("verify")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True, help="Structure and content only (no geometry).")
@click.option("--json", "json_path", type=click.Path(path_type=Path), help="Write a machine-readable report.")
@click.option("--workers", type=int, default=1, show_default=True, help="Processes checking instances.")
@click.option("--meshes", "mesh_root", type=click.Path(path_type=Path),
              help="Folder of the source meshes when they moved (matched by file name).")
@click.option("--chamfer-max", type=float, default=Tolerances.chamfer_x100, show_default=True,
              help="Largest Chamfer x100 between the views' union and the mesh.")
@click.option("--no-progress", is_flag=True)
def command(out, quick, json_path, workers, mesh_root, chamfer_max, no_progress):
    """Check that dataset OUT is intact and geometrically right (exit 0 ok, 1 failed, 2 usage)."""
    if not (out / contract.DATASET_JSON).exists() and not (out / contract.MANIFEST).exists():
        click.echo(f"shapenetcoco verify: error: OUT: {out} is not a dataset (no dataset.json or "
                   "manifest.jsonl)", err=True)
        sys.exit(2)
    if workers < 1:
        click.echo("shapenetcoco verify: error: --workers: must be >= 1", err=True)
        sys.exit(2)
    if not (chamfer_max > 0 and math.isfinite(chamfer_max)):
        click.echo("shapenetcoco verify: error: --chamfer-max: must be a positive number", err=True)
        sys.exit(2)
    tol = Tolerances(chamfer_x100=chamfer_max)
    report = verify(out, quick=quick, workers=workers, progress=not no_progress, tol=tol,
                    mesh_root=str(mesh_root) if mesh_root else None)
    if json_path:
        json_path.write_text(json.dumps(report.to_json(), indent=1, default=float))
    if report.in_progress:
        click.echo(f"generation in progress ({report.in_progress}): the dataset is not finished", err=True)
    problems = report.all_problems()
    for p in problems[:50]:
        click.echo(f"FAIL {p.check}: {p.path}: {p.message}")
    if len(problems) > 50:
        click.echo(f"... and {len(problems) - 50} more (see --json)")
    chamfers = [r.stats.get("chamfer_x100") for r in report.instances if r.stats.get("chamfer_x100") is not None]
    n_bad = sum(1 for r in report.instances if r.problems)
    summary = f"{len(report.instances)} instances, {n_bad} with problems, {len(report.problems)} dataset problems"
    if chamfers:
        summary += f"; Chamfer x100 median {np.median(chamfers):.3g}, max {max(chamfers):.3g}"
    click.echo(("OK: " if report.ok and not report.in_progress else "FAILED: ") + summary)
    sys.exit(0 if report.ok and not report.in_progress else 1)
