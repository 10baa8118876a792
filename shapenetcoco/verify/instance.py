"""Per-instance checks: files against the manifest, then each view's content and camera.

Every path taken from the manifest is data: its keys, and the split, synset and model id that
name the instance folder, are resolved with ``contract.inside`` (no ``..``, no absolute path, no
symlink out of OUT) and only regular files are opened, so a hand-edited manifest can neither
make verify read outside the dataset nor block it on a device or a FIFO. Anything unexpected
while checking one instance becomes one problem line of that instance, never a traceback.

Each file is read once (:mod:`.files`): a view's files are read whole, hashed from memory and
decoded from the same bytes; the instance's other files are streamed through the hash. An
instance outside ``--sample`` (``scope="files"``) gets the structure, hash and record checks
only: its views are hashed, not decoded.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dataset import contract
from .background import BACKGROUND_PIXELS, PHOTO, THIN, check_color
from .content import check_view
from .files import Hasher, NotRegular
from .geometry import check_against_mesh, check_geometry
from .mesh import InstanceMesh
from .record import check_record
from .report import InstanceResult, Problem, Tolerances

__all__ = ["check_instance", "check_view", "check_color", "Scope", "FULL", "FILES", "PHOTO", "THIN", "load_png",
           "is_regular"]

FULL, FILES = "full", "files"  # scopes: every check; structure, hashes and record only


@dataclass(frozen=True)
class Scope:
    """What is checked of one instance: ``what`` FULL or FILES; ``pixels``: seeded pixels of a
    panorama background per view (None: every pixel); ``seed`` of those pixels."""

    what: str = FULL
    pixels: int | None = BACKGROUND_PIXELS
    seed: int = 0


def load_png(path: Path) -> np.ndarray:
    from .content import decode_png

    return decode_png(Path(path).read_bytes())


def is_regular(path: Path) -> bool:
    """A regular file itself (a symlink, even to one, does not count; nothing is opened)."""
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except (OSError, ValueError):
        return False


def check_instance(out: Path, record: dict, meta: dict, quick: bool, tol: Tolerances,
                   mesh_root: str | None, scope: Scope = Scope()) -> InstanceResult:
    try:
        key = contract.record_key(record)
    except Exception:
        key = repr(record)[:80]
    result = InstanceResult(key)
    stage = {"check": "structure", "path": key}
    hasher = Hasher()
    try:
        _check_instance(Path(out), record, meta, quick, tol, mesh_root, result, stage, scope, hasher)
    except Exception as exc:  # a bug or an input no check foresaw: one line, the other instances go on
        result.problems.append(Problem(stage["path"], stage["check"], f"verify stopped on an unexpected "
                                       f"error ({type(exc).__name__}: {exc}); the rest of this instance is "
                                       "not checked"))
    result.hashed = hasher.as_dict()
    return result


def _check_instance(out: Path, record: dict, meta: dict, quick: bool, tol: Tolerances, mesh_root, result,
                    stage: dict, scope: Scope, hasher: Hasher) -> None:
    key = result.key
    rel = Path(contract.instance_rel(record["split"], key))
    stage["path"] = str(rel)

    def problem(path, check, message):
        result.problems.append(Problem(str(path), check, message))

    try:
        folder = contract.inside(out, str(rel))
    except contract.UnsafePath as exc:
        problem(rel, "structure", f"the manifest names an instance folder outside the dataset ({exc}); not read")
        return
    try:
        mode = os.lstat(folder).st_mode
    except FileNotFoundError:
        problem(rel, "structure", "instance folder listed in the manifest is missing")
        return
    if not stat.S_ISDIR(mode):
        problem(rel, "structure", "is not a folder (a file or a symlink where the instance folder belongs)")
        return
    expected = {name for i in range(record["views"]) for name in contract.view_files(i)}
    present = {p.name for p in folder.iterdir()}
    regular = {name for name in present if is_regular(folder / name)}
    for name in sorted(expected - present):
        problem(rel / name, "structure", "missing file")
    for name in sorted(present - expected):
        problem(rel / name, "structure", "stray file (not part of the data contract)")
    for name in sorted((expected & present) - regular):
        problem(rel / name, "structure", "not a regular file (a symlink, FIFO, device or folder); not read")
    full = scope.what == FULL
    deferred: dict[str, list] = {}  # a view file's name -> its manifest entries, hashed when the view is read
    files = record["files"]
    for relpath in sorted(files, key=str):
        info = files[relpath]
        try:
            path = contract.inside(out, relpath)
        except contract.UnsafePath as exc:
            problem(relpath, "structure", f"manifest key is not a path inside the dataset ({exc}); not read")
            continue
        in_folder = path.parent == folder and path.name in expected
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            if not in_folder:
                problem(relpath, "structure", "missing file")
            continue
        except OSError as exc:
            problem(relpath, "structure", f"cannot be read ({exc})")
            continue
        if not stat.S_ISREG(st.st_mode):
            if not in_folder:
                problem(relpath, "structure", "not a regular file (a symlink, FIFO, device or folder); not read")
            continue
        if not (isinstance(info, dict) and isinstance(info.get("bytes"), int) and isinstance(info.get("sha256"), str)):
            problem(relpath, "structure", f"manifest entry {info!r} is not {{\"sha256\": ..., \"bytes\": ...}}")
        elif st.st_size != info["bytes"]:
            problem(relpath, "structure", f"size {st.st_size} bytes, manifest says {info['bytes']} (truncated or changed)")
        elif full and in_folder and path.name in regular:
            deferred.setdefault(path.name, []).append((relpath, info))
        elif _hash(hasher, path, relpath, problem) not in (None, info["sha256"]):
            problem(relpath, "structure", "sha256 differs from the manifest (file changed)")
    stage["check"] = "record"
    check_record(out, record, meta, problem)
    if not full:
        return
    intr = meta.get("intrinsics", {}) if isinstance(meta, dict) else {}
    intr = intr if isinstance(intr, dict) else {}
    mesh = InstanceMesh(out, record, mesh_root)
    coverage = result.stats.setdefault("background", {"pixels_per_view": scope.pixels})
    views = []
    for index in range(record["views"]):
        stage.update(check="structure", path=str(rel / contract.frame_name(index, "*")))
        names = contract.view_files(index)
        blobs = {}
        for name in names:
            if name not in regular:
                continue
            try:
                data, digest = hasher.read(folder / name)
            except (NotRegular, OSError) as exc:
                problem(rel / name, "structure", f"cannot be read ({exc})")
                continue
            blobs[name] = data
            for relpath, info in deferred.get(name, ()):
                if digest != info["sha256"]:
                    problem(relpath, "structure", "sha256 differs from the manifest (file changed)")
        if len(blobs) != len(names):
            continue
        stage["check"] = "content"
        view = check_view(out, folder, rel, index, record, intr, tol, problem, result.skip, mesh=mesh,
                          blobs=blobs, meta=meta, pixels=scope.pixels, seed=scope.seed, coverage=coverage,
                          geometry=not quick)
        if view is not None:
            views.append(view)
    if quick or not views:
        return
    stage.update(check="geometry", path=str(rel))
    check_geometry(views, rel, tol, problem, result.stats)
    check_against_mesh(out, record, views, rel, tol, problem, result.stats, mesh_root, mesh=mesh)


def _hash(hasher: Hasher, path: Path, relpath: str, problem) -> str | None:
    """The sha256 of ``path``, or None (and a problem) where it cannot be read."""
    try:
        return hasher.file(path)
    except (NotRegular, OSError) as exc:
        problem(relpath, "structure", f"cannot be read ({exc})")
        return None
