"""``shapenetcoco merge OUT SHARD...``: join finished shards (``generate --shard I/N``) into one
dataset whose manifest, splits and dataset.json are those a single run would have written.

Everything is checked before anything is written, and a refusal is one line (exit 2):

- OUT: an existing file, a shard itself, inside a shard or holding one; a shard given twice;
  OUT must be new, empty, or an unfinished merge of these shards (a finished dataset is
  "not empty");
- the shards: finished, without failures, disjoint, made with one config and by one set of
  versions (``--mixed-versions`` merges others and records each shard's versions);
- every manifest key a plain file of its instance, inside its shard, of the listed size;
- the room: the bytes to copy must fit on OUT's disk (else exit 3, nothing written).

The files are staged, checked and renamed into place instance by instance
(:mod:`.merge_files`); a full disk on the way stops the merge with exit 3, and the same command
finishes it. The shards are only read: ``--move`` removes their files once OUT is complete.
"""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path

import click

from ..commands import EXIT_DISK_FULL, EXIT_USAGE
from ..errors import UserError
from . import contract
from . import manifest as mf
from .jsonfile import read_json
from .merge_files import (Damaged, Instance, MergeError, MergeStopped, bytes_needed, delete_moved, free_bytes,
                          merge_instance, same_filesystem)
from .out import clear_partial, foreign_partial, hold_lock, make_partial, sweep_unlisted, write_index
from .writer import disk_full

__all__ = ["MergeError", "MergeStopped", "merge", "read_shard", "command"]



def mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB"


# ---------------------------------------------------------------- what the user named


def check_paths(out: Path, shards: list[Path]) -> None:
    """OUT can be a new folder apart from every shard, and no shard is given twice."""
    if os.path.lexists(out) and not out.is_dir():
        raise MergeError(f"OUT: {out} exists and is not a folder; merge into a new folder")
    target = out.resolve()
    if not target.parent.is_dir():
        raise MergeError(f"OUT: parent folder {target.parent} does not exist (create it first)")
    writable = target if out.is_dir() else target.parent
    if not os.access(writable, os.W_OK):
        raise MergeError(f"OUT: {writable} is not writable (read-only file system or permissions)")
    seen: dict[Path, Path] = {}
    for shard in shards:
        real = shard.resolve()
        if real in seen:
            also = "" if str(seen[real]) == str(shard) else f" (as {seen[real]} and as {shard}: one folder)"
            raise MergeError(f"{shard} is given twice{also}: each of its instances would be in two shards; give "
                             "each shard once")
        seen[real] = shard
        if target == real:
            raise MergeError(f"OUT: {out} is the shard {shard}; merge into a new folder outside the shards")
        if target.is_relative_to(real):
            raise MergeError(f"OUT: {out} lies inside the shard {shard}; put OUT outside the shards")
        if real.is_relative_to(target):
            raise MergeError(f"OUT: {out} contains the shard {shard}; put OUT elsewhere")


def read_shard(path: Path) -> tuple[dict, list[dict]]:
    """A finished shard's dataset.json and manifest lines (MergeError if it is none, or if it
    cannot be read: one line naming it, never a traceback)."""
    try:
        return _read_shard(path)
    except OSError as exc:
        where = exc.filename or path
        raise MergeError(f"{where} cannot be read ({exc.strerror or exc}): the shard {path} is damaged or not "
                         "readable; nothing was copied") from None


def _read_shard(path: Path) -> tuple[dict, list[dict]]:
    meta_path = path / contract.DATASET_JSON
    if not meta_path.is_file():
        raise MergeError(f"{path} is not a dataset (no dataset.json)")
    partial = path / contract.PARTIAL_DIR
    if partial.exists() and any(p.name != contract.PARTIAL_MARK for p in partial.iterdir()):
        raise MergeError(f"{path} is unfinished (.partial/ is not empty): finish it with the same generate command")
    failures = path / contract.FAILURES
    if failures.exists() and failures.read_bytes().strip():
        raise MergeError(f"{path} has failed instances ({failures}); fix them or re-run before merging")
    meta = read_json(meta_path, MergeError, limit="dataset")
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise MergeError(f"{meta_path}: not a shapenetcoco dataset.json (no config)")
    if meta.get("format") != contract.FORMAT:
        raise MergeError(f"{path} is a dataset of format {meta.get('format')!r}; this version merges "
                         f"{contract.FORMAT!r}: merge it with the version that made it")
    completion = meta.get("completion")
    if isinstance(completion, dict) and completion.get("state") != "finished":  # {}: no run began
        raise MergeError(f"{path} is unfinished: its last run made {completion.get('made')} of "
                         f"{completion.get('planned')} planned instances ({completion.get('reason', 'killed')}); "
                         "finish it with the same generate command")
    return meta, mf.read_lines(path / contract.MANIFEST)


def read_shards(shards: list[Path]) -> tuple[list[dict], dict[str, tuple[Path, dict]]]:
    """Every shard's dataset.json, and ``{key: (shard, manifest line)}`` over all of them."""
    metas, records = [], {}
    for shard in shards:
        meta, lines = read_shard(shard)
        metas.append(meta)
        for record in lines:
            try:
                key = contract.record_key(record)
            except (KeyError, TypeError):
                raise MergeError(f"{shard}/{contract.MANIFEST}: a line without synset and model_id") from None
            if key in records:
                raise MergeError(f"{key} is in two shards ({records[key][0]} and {shard})")
            records[key] = (shard, record)
    return metas, records


def check_settings(shards: list[Path], metas: list[dict]) -> None:
    config = metas[0]["config"]
    for shard, meta in zip(shards, metas):
        if meta["config"] != config:
            changed = sorted(k for k in set(meta["config"]) | set(config) if meta["config"].get(k) != config.get(k))
            raise MergeError(f"{shard} was made with other settings than {shards[0]} ({', '.join(changed)})")


def made_by(meta: dict) -> dict:
    """The versions a shard's dataset.json records: ``generator`` and each of ``versions``."""
    generator = meta.get("generator")
    versions = meta.get("versions")
    found = {"generator": generator.get("version") if isinstance(generator, dict) else generator}
    if isinstance(versions, dict):
        found.update(versions)
    else:
        found["versions"] = versions
    return found


def version_differences(first: dict, other: dict) -> list[str]:
    a, b = made_by(first), made_by(other)
    return [f"{k} {b.get(k)} against {a.get(k)}" for k in sorted(set(a) | set(b), key=str) if a.get(k) != b.get(k)]


def check_versions(shards: list[Path], metas: list[dict], mixed: bool) -> bool:
    """Whether the shards' versions differ; refused (MergeError) unless ``mixed``."""
    differ = False
    for shard, meta in zip(shards[1:], metas[1:]):
        diffs = version_differences(metas[0], meta)
        if diffs and not mixed:
            raise MergeError(f"{shard} was made by other versions than {shards[0]} ({'; '.join(diffs)}): a dataset "
                             "made by two versions is not byte-reproducible; merge shards of one version, or pass "
                             "--mixed-versions to merge them and record each shard's versions in dataset.json")
        differ = differ or bool(diffs)
    return differ


def merged_record(metas: list[dict], lines: list[list[dict]], mixed: bool) -> dict:
    """The merged dataset.json (write_index adds the counts): the first shard's, with the
    completion of all the shards together, and with ``mixed`` versions.shards: each shard's
    generator, versions and instance count, in the order given."""
    dataset = {k: v for k, v in metas[0].items() if k != "counts"}
    completions = [m.get("completion") for m in metas]
    if all(isinstance(c, dict) for c in completions):
        total = {field: sum(int(c.get(field) or 0) for c in completions) for field in ("planned", "made")}
        dataset["completion"] = {k: v for k, v in completions[0].items() if k != "reason"} | total | \
            {"failed": 0, "state": "finished"}
    if mixed:
        shards = [{"generator": m.get("generator"), "versions": m.get("versions"), "instances": len(n)}
                  for m, n in zip(metas, lines)]
        versions = metas[0].get("versions") if isinstance(metas[0].get("versions"), dict) else {}
        dataset["versions"] = dict(versions, shards=shards)
    return dataset


# ---------------------------------------------------------------- OUT before the merge


def unfinished(out: Path, meta: dict) -> bool:
    """Whether OUT's dataset.json is that of a run that has not ended (its .partial is there,
    its counts are not written yet, or it says it is running)."""
    completion = meta.get("completion")
    return ((out / contract.PARTIAL_DIR).exists() or not meta.get("counts")
            or (isinstance(completion, dict) and completion.get("state") == "running"))


def check_out(out: Path, dataset: dict, records: dict[str, tuple[Path, dict]]) -> set[str]:
    """OUT is new, empty, or an unfinished merge of these shards (made with their config, listing
    none but their instances); returns the keys already merged into it."""
    if not out.exists():
        return set()
    entries = set(os.listdir(out))
    problem = foreign_partial(out)
    if problem:
        raise MergeError(f"OUT: {problem}")
    if not entries or entries <= {contract.LOCK, contract.PARTIAL_DIR}:
        return set()  # new, or a merge killed before it wrote dataset.json
    if contract.DATASET_JSON not in entries:
        raise MergeError(f"{out} is not empty and holds no dataset.json: merge into a new folder")
    meta = read_json(out / contract.DATASET_JSON, MergeError, limit="dataset")
    if not isinstance(meta, dict) or not unfinished(out, meta):
        raise MergeError(f"{out} is not empty: it holds a finished dataset; merge into a new folder")
    if meta.get("format") != contract.FORMAT or meta.get("config") != dataset["config"]:
        raise MergeError(f"{out} is not empty: it holds an unfinished dataset made with other settings than the "
                         "shards; merge into a new folder")
    done = set()
    for record in mf.read_lines(out / contract.MANIFEST):
        try:
            key = contract.record_key(record)
        except (KeyError, TypeError):
            raise MergeError(f"{out}/{contract.MANIFEST}: a line without synset and model_id; merge into a new "
                             "folder") from None
        if key not in records or records[key][1] != record:
            raise MergeError(f"{out} is not empty: it lists {key}, which no shard given holds as it is listed "
                             "there, so it is not a merge of these shards; merge into a new folder")
        if (out / contract.instance_rel(record["split"], key)).is_dir():
            done.add(key)
    return done


def plan(records: dict[str, tuple[Path, dict]], out: Path, move: bool) -> list[Instance]:
    """Every instance to merge, sorted by key, each key of each manifest line checked as data
    (a plain relative path of its own instance, inside its shard, a regular file of the listed
    size) before anything is written; ``--move`` links where the shard shares OUT's filesystem."""
    linkable: dict[Path, bool] = {}
    instances = []
    for key, (shard, record) in sorted(records.items()):
        if shard not in linkable:
            linkable[shard] = move and same_filesystem(shard, out)
        files = []
        try:
            for rel in contract.instance_paths(record):
                src = contract.inside(shard, rel)
                info = os.stat(src, follow_symlinks=False)
                if not stat.S_ISREG(info.st_mode):
                    raise contract.UnsafePath(f"{rel!r} is not a regular file")
                listed = record["files"][rel]
                expected = listed.get("bytes") if isinstance(listed, dict) else None
                if info.st_size != expected:
                    raise MergeError(f"{src} has {info.st_size} bytes, {shard}'s manifest says {expected}")
                files.append((src, rel))
        except contract.UnsafePath as exc:
            raise MergeError(f"{shard}/{contract.MANIFEST}: {exc}; nothing was copied") from None
        except FileNotFoundError as exc:
            raise MergeError(f"{exc.filename} is missing (listed in {shard}'s manifest); nothing was copied") from None
        except OSError as exc:  # a file where a folder belongs, no permission, ...
            raise MergeError(f"{exc.filename or shard} cannot be read ({exc.strerror or exc}; listed in {shard}'s "
                             "manifest); nothing was copied") from None
        instances.append(Instance(key, shard, record, files, link=linkable[shard]))
    return instances


def partial_bytes(out: Path) -> int:
    """What a killed merge left staged in OUT/.partial and clearing it frees (copies, not
    links to a shard's files); it is cleared before this merge stages anything."""
    partial = out / contract.PARTIAL_DIR
    if not partial.is_dir() or foreign_partial(out):
        return 0
    found = (p.lstat() for p in partial.rglob("*") if p.is_file() and not p.is_symlink())
    return sum(info.st_size for info in found if info.st_nlink == 1)


def check_room(out: Path, todo: list[Instance], dataset: dict) -> None:
    """MergeStopped, before anything is written, when what the merge writes does not fit."""
    need = bytes_needed(todo, out, len(json.dumps(dataset, indent=1)) + 4096)
    free = free_bytes(out) + partial_bytes(out)
    if need > free:
        copies = sum(len(inst.files) for inst in todo if not inst.link)
        raise MergeStopped(f"the disk holding {out} has {mb(free)} free and this merge needs {mb(need)} "
                           f"({copies} files to copy); nothing was written and the shards are untouched: free "
                           "some space (or, with --move, put OUT on the shards' filesystem) and run the same "
                           "command again")


# ---------------------------------------------------------------- writing


def prepare(out: Path, dataset: dict, instances: list[Instance]) -> set[str]:
    """dataset.json (when new), the manifest cut to the instances in place, a fresh .partial,
    and what a killed merge installed without listing it swept; returns the keys in place."""
    path = out / contract.DATASET_JSON
    if not path.exists():
        first = dict(dataset, counts={})
        if "completion" in first:  # until it ends, OUT says it is being made (as generate's)
            first["completion"] = dict(first["completion"], made=0, state="running")
        mf.write_atomic(path, json.dumps(first, indent=1, sort_keys=True) + "\n")
    manifest = out / contract.MANIFEST
    manifest.touch()
    mf.repair(manifest)
    wanted = {inst.key: inst.record for inst in instances}
    listed = {}
    for record in mf.read_lines(manifest):
        key = contract.record_key(record)
        if wanted.get(key) == record and (out / contract.instance_rel(record["split"], key)).is_dir():
            listed[key] = record
    lines = "".join(json.dumps(r, sort_keys=True) + "\n" for r in listed.values())
    if lines.encode() != manifest.read_bytes():
        mf.write_atomic(manifest, lines)
    clear_partial(out)
    make_partial(out)
    sweep_unlisted(out, listed)
    return set(listed)


def category_folders(out: Path, shards: list[Path]) -> None:
    """Every category folder of every split of every shard, empty ones included."""
    for shard in shards:
        for split in contract.SPLITS:
            if (shard / split).is_dir():
                for folder in (shard / split).iterdir():
                    if folder.is_dir() and not folder.is_symlink():
                        (out / split / folder.name).mkdir(parents=True, exist_ok=True)


def write(out: Path, dataset: dict, instances: list[Instance], shards: list[Path]) -> None:
    """Merge ``instances`` into OUT under its lock: staged, checked and renamed one by one, then
    the index. A failure on the way (:func:`stopped`) leaves OUT listing only complete instances
    and the shards untouched."""
    lock = open_out(out)
    current = "dataset.json"
    try:
        done = prepare(out, dataset, instances)
        for inst in instances:
            if inst.key not in done:
                current = inst.key
                merge_instance(out, inst)
        current = "the index (manifest, splits, dataset.json)"
        category_folders(out, shards)
        write_index(out, [inst.record for inst in instances], dataset)
        clear_partial(out)
    except (Damaged, OSError) as exc:
        raise stopped(out, exc, current, len(instances)) from None
    finally:
        release(lock)


def open_out(out: Path):
    """OUT made if new, and its lock held (DatasetBusy when another run holds it)."""
    try:
        out.mkdir(exist_ok=True)
        return hold_lock(out)
    except OSError as exc:
        if disk_full(out.parent, exc):
            raise MergeStopped(f"the disk holding {out} is full: nothing of the shards was copied and they are "
                               "untouched; free some space and run the same command again") from None
        raise MergeError(f"OUT: {out} cannot be made or locked ({exc.strerror or exc}); fix it or choose another "
                         "folder") from None


def stopped(out: Path, exc: BaseException, current: str, total: int) -> Exception:
    """The one line of a merge that stopped while merging ``current``: a damaged shard file
    (MergeError), a full disk (MergeStopped, exit 3) or another failed write (MergeError)."""
    kept = (f"{len(mf.read_lines(out / contract.MANIFEST))} of {total} instances are in place in {out} (nothing "
            "half-written is listed) and no shard was changed")
    if isinstance(exc, Damaged):
        return MergeError(f"{exc}: that shard is damaged (shapenetcoco verify names the damage); {kept}: "
                          "regenerate the damaged instance and run the same command again")
    if disk_full(out, exc):
        return MergeStopped(f"the disk holding {out} is full ({mb(free_bytes(out))} free) while merging {current}; "
                            f"{kept}: free some space and run the same command again to finish (or delete {out})")
    return MergeError(f"cannot write {exc.filename or out} ({exc.strerror or exc}) while merging {current}; {kept}: "
                      "fix it and run the same command again")


def release(lock) -> None:
    """Empty OUT's lock file (a finished merge leaves the same bytes whoever ran it) and let go."""
    try:
        lock.seek(0)
        lock.truncate()
    except OSError:
        pass
    lock.close()


def merge(out: Path, shards: list[Path], move: bool = False, mixed_versions: bool = False) -> int:
    """Copy (or, ``move``, move) every instance of ``shards`` into ``out``; returns the instance
    count. Refusals are MergeError (or another UserError); a full disk is MergeStopped."""
    out, shards = Path(out), [Path(s) for s in shards]
    check_paths(out, shards)
    metas, records = read_shards(shards)
    check_settings(shards, metas)
    mixed = check_versions(shards, metas, mixed_versions)
    per_shard = [[r for s, r in records.values() if s == shard] for shard in shards]
    dataset = merged_record(metas, per_shard, mixed)
    done = check_out(out, dataset, records)
    instances = plan(records, out, move)  # every key of every shard, before anything is copied
    check_room(out, [inst for inst in instances if inst.key not in done], dataset)
    write(out, dataset, instances, shards)
    if move:
        left = delete_moved(instances)
        if left:
            raise MergeError(f"{out} is complete, but {len(left)} merged file(s) could not be removed from their "
                             f"shards (the first: {left[0]}); delete them by hand")
    return len(instances)


@click.command("merge", short_help="Merge finished shard datasets into one.")
@click.argument("out", type=click.Path(path_type=Path))
@click.argument("shards", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--move", is_flag=True,
              help="Move the files instead of copying them: hard links where a shard shares OUT's filesystem "
                   "(no space needed), copies elsewhere; a shard's files are deleted once OUT is complete.")
@click.option("--mixed-versions", is_flag=True,
              help="Merge shards made by different shapenetcoco, Python or package versions (refused without "
                   "it), recording each shard's versions in dataset.json (versions.shards).")
def command(out, shards, move, mixed_versions):
    """Merge finished shard datasets (generate --shard I/N) into OUT."""
    try:
        n = merge(out, [Path(s) for s in shards], move=move, mixed_versions=mixed_versions)
    except MergeStopped as exc:
        click.echo(f"shapenetcoco merge: stopped: {exc}", err=True)
        sys.exit(EXIT_DISK_FULL)
    except UserError as exc:
        click.echo(f"shapenetcoco merge: error: {exc}", err=True)
        sys.exit(EXIT_USAGE)
    except KeyboardInterrupt:
        click.echo("shapenetcoco merge: interrupted: OUT lists only complete instances and the shards are "
                   "untouched; run the same command again to finish", err=True)
        sys.exit(130)
    moved = " (moved: the shards now hold only their records)" if move else ""
    click.echo(f"merged {n} instances from {len(shards)} shards into {out}{moved}; check it with: "
               f"shapenetcoco verify {out}", err=True)
