"""The OUT folder's protocol: its lock, its ``.partial`` build folder, its dataset.json, and
its index (the sorted manifest, the split lists, the counts).

- ``OUT/.lock`` is held (flock) by the one run writing OUT (:func:`hold_lock`);
- instances are built in ``OUT/.partial/``, which holds :data:`contract.PARTIAL_MARK`; only a
  marked ``.partial`` is ever removed (:func:`clear_partial`), anyone else's is refused;
- ``dataset.json``'s config must match to resume (:func:`check_or_write_dataset`);
- what a killed run installed before its manifest line is swept (:func:`sweep_unlisted`),
  only when it holds nothing but what a build writes;
- :func:`write_index` writes what ``generate`` and ``merge`` leave beside the instances (the
  dataset card included: ``card.py``).
"""

from __future__ import annotations

import fcntl
import json
import os
import platform
import shutil
from pathlib import Path

from ..errors import UserError
from . import card, contract
from . import manifest as mf
from .jsonfile import JsonFileError, read_json


class DatasetMismatch(UserError, ValueError):
    """OUT holds a dataset made with another configuration."""


class DatasetBusy(UserError, ValueError):
    """Another run holds OUT's lock."""


class OutUnusable(UserError, OSError):
    """OUT cannot be created, locked or written (the OS's reason in the message)."""


def hold_lock(out: Path):
    """Hold ``OUT/.lock`` for a run and return its open file (keep it open for the run); a
    second run on the same OUT is refused with :class:`DatasetBusy`.

    flock is released by the kernel when the holder dies, so a crashed run never leaves a
    stale lock behind.
    """
    lock_file = open(Path(out) / contract.LOCK, "a+")
    try:
        fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock_file.seek(0)
        holder = lock_file.read().strip() or "another process"
        lock_file.close()
        raise DatasetBusy(f"{out} is being written by {holder}; wait for it to finish "
                          "or use another OUT folder") from None
    lock_file.seek(0)
    lock_file.truncate()
    lock_file.write(f"pid {os.getpid()} on {platform.node()}\n")
    lock_file.flush()
    return lock_file


def check_or_write_dataset(out: Path, record: dict) -> None:
    """Write ``record`` as OUT's dataset.json, or check that the one there has its format and
    config (:class:`DatasetMismatch` otherwise): a run resumes only what the same settings made."""
    path = out / contract.DATASET_JSON
    if path.exists():
        try:
            old = read_json(path, limit="dataset")
        except JsonFileError as exc:
            raise DatasetMismatch(f"{exc}; use a new OUT folder") from None
        if not isinstance(old, dict) or old.get("format") != contract.FORMAT:
            found = old.get("format") if isinstance(old, dict) else None
            raise DatasetMismatch(f"{out} holds a dataset of format {found!r}; this version writes "
                                  f"{contract.FORMAT!r} and cannot resume it: use a new OUT folder "
                                  "(or the version that made it)")
        if not isinstance(old.get("config"), dict):
            raise DatasetMismatch(f"{path} has no config object (a damaged or hand-edited record): its "
                                  "settings cannot be checked, so it is not resumed; use a new OUT folder")
        if old.get("config") != record["config"]:
            changed = sorted(k for k in set(old.get("config", {})) | set(record["config"])
                             if old.get("config", {}).get(k) != record["config"].get(k))
            raise DatasetMismatch(f"{out} holds a dataset made with other settings ({', '.join(changed)}); "
                                  "resume with the same options or choose a new OUT folder")
        return
    mf.write_atomic(path, json.dumps(record, indent=1, sort_keys=True) + "\n")


def update_dataset(out: Path, **fields) -> None:
    """Rewrite OUT's dataset.json (already checked by :func:`check_or_write_dataset`) with
    ``fields`` set, atomically."""
    path = Path(out) / contract.DATASET_JSON
    record = read_json(path, limit="dataset", expect=dict)
    mf.write_atomic(path, json.dumps(dict(record, **fields), indent=1, sort_keys=True) + "\n")


def foreign_partial(out) -> str | None:
    """Why ``OUT/.partial`` may not be removed (a link, a file, a folder without
    :data:`contract.PARTIAL_MARK`: someone else's, or of a version before the mark), or None when it is
    absent or a run's own."""
    partial = Path(out) / contract.PARTIAL_DIR
    if not (partial.exists() or partial.is_symlink()):
        return None
    if partial.is_dir() and not partial.is_symlink() and not any(partial.iterdir()):
        return None  # empty: a run killed between making it and marking it; nothing in it to lose
    if partial.is_symlink() or not partial.is_dir() or not (partial / contract.PARTIAL_MARK).is_file():
        return (f"{partial} was not made by this version of shapenetcoco (it holds no {contract.PARTIAL_MARK}); "
                "if it holds only unfinished instances of an earlier run, delete it, else move it away; "
                "then run the same command again")
    return None


def clear_partial(out: Path) -> None:
    """Remove ``OUT/.partial``, the build folder a run makes (it holds :data:`contract.PARTIAL_MARK`);
    any other (:func:`foreign_partial`) is refused, never deleted."""
    problem = foreign_partial(out)
    if problem:
        raise DatasetMismatch(problem)
    partial = Path(out) / contract.PARTIAL_DIR
    if not partial.is_dir():
        return
    # the mark goes last: a run killed on the way leaves a marked folder or an empty one,
    # both still this tool's to clear
    for entry in partial.iterdir():
        if entry.name == contract.PARTIAL_MARK:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
    if any(entry.name != contract.PARTIAL_MARK for entry in partial.iterdir()):
        return  # something could not be removed: the mark stays, the next run clears it again
    (partial / contract.PARTIAL_MARK).unlink(missing_ok=True)
    partial.rmdir()


def make_partial(out: Path) -> None:
    """``OUT/.partial`` with its mark, for the builds of this run."""
    partial = Path(out) / contract.PARTIAL_DIR
    partial.mkdir()
    (partial / contract.PARTIAL_MARK).touch()


def sweep_unlisted(out: Path, records: dict[str, dict]) -> None:
    """Remove what a killed run installed before its manifest line: an unlisted instance
    folder whose job file exists and which holds nothing but view files, its job file and
    its sources. Anything else (a user's files, the original loaders' ``*.cache``) stays."""
    listed = {(r["split"], k) for k, r in records.items()}
    for split in contract.SPLITS:
        for folder in sorted((out / split).glob("*/*")):
            key = contract.instance_key(folder.parent.name, folder.name)
            if (split, key) in listed or folder.is_symlink() or not folder.is_dir():
                continue
            if (out / contract.job_rel(key)).is_file() and only_view_files(folder):
                shutil.rmtree(folder)
    for folder in sorted((out / contract.SOURCES_DIR).glob("*/*")):
        key = contract.instance_key(folder.parent.name, folder.name)
        if key not in records and folder.is_dir() and not folder.is_symlink() and \
                (out / contract.job_rel(key)).is_file():
            shutil.rmtree(folder)
    for path in sorted((out / contract.JOBS_DIR).glob("*/*.json")):
        if contract.instance_key(path.parent.name, path.stem) not in records and path.is_file():
            path.unlink()


def only_view_files(folder: Path) -> bool:
    """Whether ``folder`` holds only regular files named as view files (what a build writes)."""
    for entry in folder.iterdir():
        parsed = contract.parse_frame(entry.name)
        if entry.is_symlink() or not entry.is_file() or parsed is None or parsed[1] not in contract.VIEW_SUFFIXES:
            return False
    return True


def write_index(out: Path, records: list[dict], dataset: dict) -> None:
    """Write the manifest (sorted by key), the split lists and dataset.json with its counts
    for ``records``: what ``generate`` and ``merge`` leave beside the instance folders."""
    records = sorted(records, key=lambda r: (r["synset"], r["model_id"]))
    lines = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)
    manifest = out / contract.MANIFEST
    if not manifest.exists() or lines.encode() != manifest.read_bytes():
        mf.write_atomic(manifest, lines)
    (out / contract.SPLITS_DIR).mkdir(exist_ok=True)
    per_split = {s: sorted(contract.record_key(r) for r in records if r["split"] == s) for s in contract.SPLITS}
    for split, keys in per_split.items():
        mf.write_atomic(out / contract.split_list_rel(split), "".join(k + "\n" for k in keys))
    counts = {"instances": len(records), "views": sum(r["views"] for r in records),
              "per_split": {s: len(k) for s, k in per_split.items()},
              "per_category": {}}
    for r in records:
        counts["per_category"][r["category"]] = counts["per_category"].get(r["category"], 0) + 1
    # categories outside manifests/categories.json: their folder id and what it is (docs/own_objects.md)
    own = {r["category"]: {"synset": r["synset"], "id_kind": r["id_kind"]} for r in records if "id_kind" in r}
    if own:
        dataset = dict(dataset, categories=dict(sorted(own.items())))
    if not (out / contract.FAILURES).exists():  # a merge: its shards had no failures
        mf.write_atomic(out / contract.FAILURES, "")
    mf.write_atomic(out / contract.DATASET_JSON, json.dumps(dict(dataset, counts=counts), indent=1,
                                                            sort_keys=True) + "\n")
    card.write_card(out, records, dict(dataset, counts=counts))  # README.md and its contact sheet
