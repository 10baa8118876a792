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
  of camera_to_world; "position"/"rotation" agree with it (docs/format.md, docs/design.md "Camera records");
- geometry: every pixel's NOCS point, mapped to the world, projects back onto
  that pixel at the recorded depth; points of one view that another view sees
  unoccluded agree with its depth; the DLT of the NOCS correspondences
  recovers the camera (not judged where a view's points are too few or nearly
  coplanar: the DLT is degenerate there); the union of all views' points lies on the
  mesh surface (one-way Chamfer x100; the paper's two-way figure is reported; the mesh
  from the dataset's sources/, ``--meshes`` or the recorded path).

What a run covers: every check on every pixel of every view of every instance, in one process
per usable core (``--workers auto``), except where it says otherwise on its summary line and in
``--json``: a panorama background is compared at ``--background-pixels`` seeded pixels of each
view first (the whole image wherever one of them differs: ``verify/background.py``), and
``--sample N|FRACTION --seed S`` checks a seeded subset of the instances in full, the others
for structure, hashes and record only (``--unsampled hashes``) or not at all (``skip``), named
as not checked (docs/accuracy.md, "Sampled checks"). The summary gives the bytes hashed per
second.

Paths read from the manifest are data: one that leads out of OUT, or names anything but a
regular file, is a problem line and is never opened. An error no check foresaw ends the
checks of its instance with one problem line, never the whole run.

Besides problems (``FAIL``), verify reports notes (``NOTE``: files it did not write
and leaves alone, such as the original X-NOCS loaders' ``*.cache``) and names every
check that did not run and why (``not checked: ...``: ``--quick``, a mesh or photo
source not at hand). Neither fails the run unless ``--strict``.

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

from ..dataset import contract, writer
from .background import BACKGROUND_PIXELS
from .instance import FILES, FULL, Scope, check_instance
from .report import InstanceResult, Note, Problem, Report, Skip, Tolerances
from .sample import HASHES, SKIP, SampleError, auto_workers, choose, parse_pixels, parse_sample, parse_workers
from .structure import UNSAFE, check_structure, generation_in_progress, read_dataset

__all__ = ["verify", "command", "Report", "Problem", "Note", "Skip", "InstanceResult", "Tolerances"]


def reading_record(record: dict) -> dict:
    """The record as the checks read it: a source recorded as a root (as given to generate) and a
    path below it names the joined path, found from where verify runs (or below ``--meshes``)."""
    source = record.get("source")
    if not (isinstance(source, dict) and isinstance(source.get("root"), str)
            and isinstance(source.get("path"), str)) or Path(source["path"]).is_absolute():
        return record
    return dict(record, source=dict(source, path=str(Path(source["root"]) / source["path"])))


def _check_one(args):
    """One instance's checks."""
    out, record, meta, quick, tol, mesh_root, scope = args
    return check_instance(out, reading_record(record), meta, quick, tol, mesh_root, scope)


def _size(record: dict) -> int:
    """The bytes of an instance's files as its manifest line lists them (0 where it cannot say)."""
    try:
        return sum(int(info.get("bytes", 0)) for info in record["files"].values() if isinstance(info, dict))
    except (AttributeError, TypeError, ValueError):
        return 0


def verify(out: Path, quick: bool = False, workers: int | None = 1, progress: bool = True,
           *, tol: Tolerances = Tolerances(), mesh_root: str | None = None, strict: bool = False,
           sample: int | float | None = None, seed: int = 0, unsampled: str = HASHES,
           background_pixels: int | None = BACKGROUND_PIXELS) -> Report:
    """Check dataset ``out``; ``strict``: notes and skipped checks fail the report too.

    ``workers`` None: one process per usable core (``sample.auto_workers``). ``sample``: check
    that many instances (a fraction: that share) in full, chosen with ``seed``; the others get
    the structure, hash and record checks (``unsampled`` HASHES) or none (SKIP), and are named
    as not checked. ``background_pixels``: seeded pixels of a panorama background compared per
    view (None: every pixel; ``verify/background.py``)."""
    import time

    from tqdm import tqdm

    start = time.perf_counter()
    report = Report(strict=strict)
    report.in_progress = generation_in_progress(out)
    meta, records = read_dataset(out, report)
    check_structure(out, meta, records, report)
    partial = out / contract.PARTIAL_DIR
    if partial.is_dir() and not partial.is_symlink() and any(p.name != contract.PARTIAL_MARK
                                                             for p in partial.iterdir()):
        report.add(contract.PARTIAL_DIR, "structure", "unfinished instances are being written or were left by a "
                   "killed run (re-run generate to finish)")
    if quick and records:
        report.skip("geometry", "--quick")
    # a record naming paths outside OUT is one structure problem already (read_dataset)
    safe = [r for r in records if not r.get(UNSAFE)]
    report.sample = choose([contract.record_key(r) for r in safe], sample, seed, unsampled)
    report.background_pixels = background_pixels
    tasks, left_out = [], []
    for r in safe:
        chosen = contract.record_key(r) in report.sample.chosen
        if not chosen and unsampled == SKIP:
            left_out.append(r)
            continue
        scope = Scope(FULL if chosen else FILES, background_pixels, seed)
        tasks.append((out, r, meta or {}, quick, tol, mesh_root, scope))
    report.workers = workers = auto_workers(len(tasks)) if workers is None else workers
    bar = tqdm(total=len(tasks), unit="inst", desc="verify", disable=not progress, file=sys.stderr)
    if workers > 1 and len(tasks) > 1:
        # the largest instances first (their files' bytes: what the checks decode), so that the
        # processes finish together; the report keeps the manifest's order
        order = sorted(range(len(tasks)), key=lambda i: -_size(tasks[i][1]))
        results: list = [None] * len(tasks)
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks))) as pool:
            for i, result in zip(order, pool.map(_check_one, [tasks[i] for i in order])):
                results[i] = result
                bar.update(1)
        report.instances.extend(results)
    else:
        for task in tasks:
            report.instances.append(_check_one(task))
            bar.update(1)
    bar.close()
    given = report.sample.given() if report.sample.active else ""
    for task, result in zip(tasks, report.instances):
        if task[-1].what == FILES:
            views = "content and camera" if quick else "content, camera and geometry"
            result.skip(views, f"not in {given}: structure, hashes and record checked")
    for r in left_out:
        result = InstanceResult(contract.record_key(r))
        result.skip("every instance check", f"left out: {given} --unsampled skip")
        report.instances.append(result)
    report.seconds = time.perf_counter() - start
    return report


@click.command("verify", short_help="Check that a dataset is intact and geometrically right.")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True, help="Structure and content only (no geometry).")
@click.option("--json", "json_path", type=click.Path(path_type=Path), callback=writer.file_option,
              help="Write a machine-readable report (its folder must exist; a file there is replaced whole).")
@click.option("--workers", "workers_text", default="auto", show_default=True,
              help="Processes checking instances: a number, or auto (one per usable core, at most one per "
                   "instance).")
@click.option("--sample", "sample_text", metavar="N|FRACTION",
              help="Check a seeded subset of the instances in full: N of them, or a fraction (0.05, 5%); "
                   "the others as --unsampled says. The summary and --json name the sample.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of --sample and of the background check's pixels.")
@click.option("--unsampled", type=click.Choice([HASHES, SKIP]), default=None,
              help="With --sample: the other instances get the structure, hash and record checks (hashes, "
                   "the default) or none (skip); either way they are named as not checked.")
@click.option("--background-pixels", "pixels_text", default=str(BACKGROUND_PIXELS), show_default=True,
              metavar="N|all", help="Pixels of each view compared with a panorama background, seeded; where "
                                    "one differs the view is compared at every pixel (docs/accuracy.md, "
                                    "\"Sampled checks\"). all: every pixel of every view.")
@click.option("--meshes", "mesh_root", type=click.Path(path_type=Path),
              help="Folder of the source meshes when they moved: DIR/<synset>/<model_id>/model.obj "
                   "(ShapeNet), DIR/<model_id>/model.obj, DIR/<model_id>.<ext>, ... (docs/accuracy.md, \"Meshes for the Chamfer check\").")
@click.option("--chamfer-max", type=float, default=Tolerances.chamfer_to_mesh_x100, show_default=True,
              help="Largest one-way Chamfer x100 from the views' union to the mesh surface "
                   "(docs/accuracy.md, \"Verify tolerances\").")
@click.option("--strict", is_flag=True, help="Notes and checks that could not run fail too.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def command(out, quick, json_path, workers_text, sample_text, seed, unsampled, pixels_text, mesh_root, chamfer_max,
            strict, no_progress):
    """Check that dataset OUT is intact and geometrically right (exit 0 ok, 1 failed, 2 usage)."""
    if not out.exists() and not out.is_symlink():
        usage_error(f"OUT: {out} does not exist")
    if not out.exists():
        usage_error(f"OUT: {out} does not exist (a broken link)")
    if not out.is_dir():
        usage_error(f"OUT: {out} is a file, not a dataset folder")
    if (not (out / contract.DATASET_JSON).exists()
                            and not (out / contract.MANIFEST).exists()):
        usage_error(f"OUT: {out} is not a dataset (no dataset.json or manifest.jsonl)")
    if json_path is not None:  # the report is verify's only output: never among what it checks
        try:
            writer.check_apart("--json", json_path, [("the dataset", out)])
        except writer.OutputError as exc:
            usage_error(str(exc))
    for option, parse, text in (("--workers", parse_workers, workers_text), ("--sample", parse_sample, sample_text),
                                ("--background-pixels", parse_pixels, pixels_text)):
        try:
            parse(text)
        except SampleError as exc:
            usage_error(f"{option}: {exc}")
    if unsampled is not None and sample_text is None:
        usage_error("--unsampled: only with --sample")
    if not (chamfer_max > 0 and math.isfinite(chamfer_max)):
        usage_error("--chamfer-max: must be a positive number")
    if mesh_root is not None and not mesh_root.is_dir():
        usage_error(f"--meshes: {mesh_root} is not a folder")
    tol = Tolerances(chamfer_to_mesh_x100=chamfer_max)
    report = verify(out, quick=quick, workers=parse_workers(workers_text), progress=not no_progress, tol=tol,
                    mesh_root=str(mesh_root) if mesh_root else None, strict=strict,
                    sample=parse_sample(sample_text), seed=seed, unsampled=unsampled or HASHES,
                    background_pixels=parse_pixels(pixels_text))
    if json_path:
        writer.write_file(json_path, json.dumps(report.to_json(), indent=1, default=float), "--json")
    if report.in_progress:
        click.echo(f"generation in progress ({report.in_progress}): the dataset is not finished", err=True)
    lines = [f"FAIL {p.check}: {p.path}: {p.message}" for p in report.all_problems()]
    tag = "FAIL" if strict else "NOTE"  # --strict: notes fail
    lines += [f"{tag} {n.check}: {n.path}: {n.message}" for n in report.all_notes()]
    if strict:
        lines += [f"FAIL not checked: {text}" for text in report.not_checked_text()]
    for line in lines[:50]:
        click.echo(line)
    if len(lines) > 50:
        click.echo(f"... and {len(lines) - 50} more (see --json)")
    chamfers = [r.stats.get("chamfer_x100") for r in report.instances if r.stats.get("chamfer_x100") is not None]
    n_bad = sum(1 for r in report.instances if r.problems)
    n_notes = len(report.all_notes())
    summary = f"{len(report.instances)} instances, {n_bad} with problems, {len(report.problems)} dataset problems"
    if n_notes:
        summary += f", {n_notes} note{'s' if n_notes != 1 else ''}"
    if chamfers:
        summary += f"; Chamfer x100 median {np.median(chamfers):.3g}, max {max(chamfers):.3g}"
        to_mesh = [r.stats["chamfer_to_mesh_x100"] for r in report.instances
                   if r.stats.get("chamfer_to_mesh_x100") is not None]
        if to_mesh:
            summary += f" (one-way to the mesh surface: max {max(to_mesh):.3g})"
    if report.sample is not None and report.sample.active:
        rest = report.sample.total - len(report.sample.chosen)
        summary += (f"; sampled {len(report.sample.chosen)} of {report.sample.total} instances "
                    f"({report.sample.given()}), the other {rest} "
                    + ("left out" if report.sample.unsampled == SKIP else "for structure, hashes and record only"))
    elif report.sample is not None and report.sample.size is not None:
        summary += f"; --sample {report.sample.size}: all {report.sample.total} instances checked in full"
    covered = report.coverage_text()
    if covered:
        summary += "; " + "; ".join(covered)
    skipped = report.not_checked_text()
    if skipped:
        summary += "; not checked: " + "; ".join(skipped)
    if strict and (n_notes or skipped):
        summary += " (--strict: notes and checks not run fail)"
    ok = report.ok and not report.in_progress
    click.echo(("OK: " if ok else "FAILED: ") + summary)
    sys.exit(0 if ok else 1)


def usage_error(message: str) -> None:
    click.echo(f"shapenetcoco verify: error: {message}", err=True)
    sys.exit(2)
