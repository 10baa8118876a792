"""The unit of work: build one instance into ``OUT/.partial/<synset>_<model_id>/``.

A build runs wherever an executor puts it (a thread of the local pool, a Ray actor on
another node). It renders the instance in a Blender worker, writes every file of the
data contract into its partial folder and returns a :class:`Built`; it never touches
the manifest or the final folders, which only the driver (``driver.Generator``)
writes. Everything it needs is in a picklable :class:`BuildSpec`.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Callable

from . import composite, plan
from ..dataset import contract
from ..meshes import prepare
from ..meshes.textures import group_warnings
from ..dataset import manifest as mf
from .blender import RenderError, WorkerProcess
from .limits import prepare_within
from .defaults import GENERATE
from .settings import RenderSettings
from ..sources.items import MeshItem, shown_path


class RemoteError(RuntimeError):
    """A failure reported by a build that ran elsewhere (a Ray actor); its text is the reason."""


def failure_reason(exc: BaseException) -> str:
    """The one-line reason recorded in failures.jsonl."""
    known = (prepare.MeshError, RenderError, composite.EmptyView, RemoteError)
    return str(exc) if isinstance(exc, known) else f"{type(exc).__name__}: {exc}"


@dataclass(frozen=True)
class BuildSpec:
    """Everything a build needs, for any instance of the run.

    ``background`` describes the background source (``BackgroundSource.describe()``, or
    ``{"per_category": {name: description}}``, or None for white); ``opened`` may hold
    the live source the driver already opened. It is not pickled: a build in another
    process opens the source again from its description (:meth:`background_for`).
    """

    out: str
    render: RenderSettings
    split_of: dict[str, str]
    device: str = GENERATE["device"]
    timeout: float = GENERATE["timeout"]
    background: dict | None = None
    opened: object = field(default=None, compare=False, repr=False)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["opened"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def background_for(self, category: str):
        """The live background source of ``category`` (None: white)."""
        if self.background is None:
            return None
        if self.opened is None:
            from ..sources.backgrounds import open_source

            if "per_category" in self.background:
                opened = {name: open_source(d) for name, d in self.background["per_category"].items()}
            else:
                opened = open_source(self.background)
            object.__setattr__(self, "opened", opened)
        return self.opened.get(category) if isinstance(self.opened, dict) else self.opened


@dataclass
class Built:
    """An instance written into its partial folder, ready to be installed by the driver."""

    partial: str
    record: dict
    timings: dict


def partial_dir(out: Path, key: str) -> Path:
    return Path(out) / contract.PARTIAL_DIR / contract.partial_name(key)


@functools.lru_cache(maxsize=1)
def _bundled_panorama_dir() -> Path | None:
    """The resolved folder of bpy's bundled panoramas (None without one), looked up once."""
    from ..sources.backgrounds import BackgroundError
    from ..sources.backgrounds.panoramas import find_bundled_panorama_dir

    try:
        return find_bundled_panorama_dir().resolve()
    except BackgroundError:
        return None


def portable_panorama(path: str) -> str:
    """A lighting panorama's path as stored: a bundled one by package name
    (``bpy:datafiles/studiolights/world/<name>``), any other as it is."""
    from ..sources.backgrounds.panoramas import BUNDLED_NAME

    bundled = _bundled_panorama_dir()
    if bundled is None:
        return path
    return f"{BUNDLED_NAME}/{Path(path).name}" if Path(path).parent.resolve() == bundled else path


def portable_mesh_path(path: Path, partial: Path, item: MeshItem) -> str:
    """The mesh path as stored: relative to OUT for meshes the dataset carries, else the
    input file (a converted PLY/GLB/OFF/STL names its original) as the manifest's ``source``
    names it, its root as given on the command line and the file below it; absolute only
    for an item made by hand (no ``given``)."""
    try:
        return str(contract.source_rel(item.key) / path.relative_to(partial / "source"))
    except ValueError:
        pass
    if item.given is not None:
        root, rel = item.given
        return str(PurePosixPath(root) / rel)
    return os.path.realpath(item.path)


def portable_text(text: str, item: MeshItem) -> str:
    """``text`` (a warning or failure reason to record) with the item's source root, as this
    machine names it, written as given on the command line (``/data/meshes/a/b.obj`` ->
    ``meshes/a/b.obj``), as the manifest's ``source`` names it; unchanged for items without
    ``given``."""
    if item.given is None or item.path is None:
        return text
    root, rel = item.given
    path = Path(item.path)
    depth = len(PurePosixPath(rel).parts)
    if path.as_posix().split("/")[-depth:] != list(PurePosixPath(rel).parts):
        return text
    machine = path.parents[depth - 1]
    for form in sorted({str(machine), os.path.realpath(machine)}, key=len, reverse=True):
        # the root itself, or followed by a separator: never a longer name that starts the same
        text = re.sub(re.escape(form) + r"(?=/|[\s'\"(),:;]|$)", lambda _m: root.rstrip("/") or root, text)
    return text


def source_record(item: MeshItem) -> str | dict:
    """The manifest's ``source`` of an item: where its mesh came from (:func:`mesh_source`), with
    the fields its source adds (``MeshItem.source_extra``; a BOP model:
    ``{"kind": "bop", ..., "object_id": 1, "units": "mm"}``)."""
    record = mesh_source(item)
    if item.source_extra and isinstance(record, dict):
        record = {**record, **dict(item.source_extra)}
    return record


def mesh_source(item: MeshItem) -> str | dict:
    """Where an item's mesh came from: ``{"kind": "meshes", "root", "path", "up", "front"}``
    (``--meshes``), ``{"kind": "shapenet", "root", "path", "version"}`` (``--shapenet``), or
    ``{"procedural": [category, index, seed]}``. ``root`` is the folder as given on the command
    line and ``path`` the mesh file below it (POSIX), so no record names this machine's
    folders; ``up``/``front`` are the file's axes, rotated into ShapeNet's frame when prepared.
    An item without ``given`` (made by hand) records its absolute path, as datasets before did.
    A byte of a path that is not UTF-8 is written ``\\xNN`` (such a mesh is refused, but its
    failure line is still valid JSON)."""
    if item.procedural is not None:
        return {"procedural": list(item.procedural)}
    if item.given is None:
        path = shown_path(os.path.realpath(item.path))
        if item.root is None:
            return path
        return {"kind": "shapenet", "path": path, "root": shown_path(os.path.realpath(item.root)),
                "version": item.version}
    root, rel = shown_path(item.given[0]), shown_path(item.given[1])
    if item.root is not None:
        return {"kind": "shapenet", "root": root, "path": rel, "version": item.version}
    record = {"kind": "meshes", "root": root, "path": rel}
    if item.orientation is not None:
        record.update(up=item.orientation[0], front=item.orientation[1])
    return record


def build_instance(spec: BuildSpec, item: MeshItem, worker: WorkerProcess,
                   warn: Callable[[str], None] = lambda message: None) -> Built:
    """Render one instance and write all its files into its partial folder; the result carries
    the instance's manifest line, complete (the driver lists it as it is)."""
    out = Path(spec.out)
    render = spec.render
    split = spec.split_of[item.key]
    partial = partial_dir(out, item.key)
    if not (partial.parent / contract.PARTIAL_MARK).is_file():  # only inside the run's own .partial
        raise RuntimeError(f"{partial.parent} is not the build folder of a running generate (no "
                           f"{contract.PARTIAL_MARK}); nothing is built or removed there")
    shutil.rmtree(partial, ignore_errors=True)  # a former try of this instance in this run
    raw, inst, source = partial / "raw", partial / "instance", partial / "source"
    for d in (raw, inst):
        d.mkdir(parents=True)
    t0 = time.perf_counter()
    mesh = prepare_within(item, partial, source if item.procedural is not None else None,
                          timeout=float(spec.timeout), memory_mb=worker.memory_limit_mb)
    background = spec.background_for(item.category)
    job, meta, backgrounds = plan.build_job(item, mesh, render, str(raw), background, device=spec.device)
    # printed: dropped textures of one problem in one line, a photo once per run; recorded: every line
    for warning in group_warnings(mesh.warnings):
        warn(f"warning: {item.key}: {portable_text(warning, item)}")
    for view_meta in meta:
        for warning in background.unreported(view_meta["warnings"]) if background is not None else ():
            warn(f"warning: {item.key}: {warning}")
    job_path = partial / "job.json"
    job_path.write_text(json.dumps(job, indent=1))
    t1 = time.perf_counter()
    timings = worker.run(job_path, float(spec.timeout))
    t2 = time.perf_counter()
    for view, view_meta, bg in zip(job["views"], meta, backgrounds):
        composite.write_view(raw, inst, job, view, view_meta, bg, half=render.half, all_layers=render.layers > 1)
    shutil.rmtree(raw)
    t3 = time.perf_counter()
    folder = contract.instance_rel(split, item.key)
    records = {str(folder / p.name): mf.sync_and_hash(p) for p in sorted(inst.iterdir())}
    if source.exists():
        records.update({str(contract.source_rel(item.key) / p.name): mf.sync_and_hash(p)
                        for p in sorted(source.iterdir())})
        mf.sync_dir(source)
    mf.sync_dir(inst)
    stored_job = dict(job, raw_dir=None)
    stored_job["mesh"] = dict(job["mesh"], path=portable_mesh_path(Path(job["mesh"]["path"]), partial, item))
    stored_job["views"] = [dict(v, environment=dict(v["environment"], path=portable_panorama(v["environment"]["path"])))
                           if "environment" in v else v for v in job["views"]]
    (partial / "job.stored.json").write_text(json.dumps(stored_job, indent=1, sort_keys=True))
    records[str(contract.job_rel(item.key))] = mf.sync_and_hash(partial / "job.stored.json")
    record = {"split": split, "category": item.category, "synset": item.synset,
              "model_id": item.model_id, "views": len(job["views"]), "source": source_record(item),
              "nocs": job["nocs"], "faces": mesh.faces, "files": records}
    if item.id_kind is not None:  # a category outside manifests/categories.json
        record["id_kind"] = item.id_kind
    if mesh.warnings:
        record["warnings"] = [portable_text(w, item) for w in mesh.warnings]
    timings.update({"prepare": t1 - t0, "worker": t2 - t1, "write": t3 - t2,
                    "finalize": time.perf_counter() - t3})
    return Built(str(partial), record, timings)
