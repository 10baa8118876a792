"""``shapenetcoco merge OUT SHARD...``: join finished shards (``generate --shard I/N``) into one
dataset whose manifest, splits and dataset.json are those a single run would have written."""

from __future__ import annotations

import os
import shutil
import stat
import sys
from pathlib import Path

import click

from ..errors import UserError
from . import contract
from . import manifest as mf
from .jsonfile import read_json
from .out import write_index


class MergeError(UserError, ValueError):
    pass


def read_shard(path: Path) -> tuple[dict, list[dict]]:
    meta_path = path / contract.DATASET_JSON
    if not meta_path.is_file():
        raise MergeError(f"{path} is not a dataset (no dataset.json)")
    partial = path / contract.PARTIAL_DIR
    if partial.exists() and any(p.name != contract.PARTIAL_MARK for p in partial.iterdir()):
        raise MergeError(f"{path} is unfinished (.partial/ is not empty): finish it with the same generate command")
    failures = path / contract.FAILURES
    if failures.exists() and failures.read_text().strip():
        raise MergeError(f"{path} has failed instances ({failures}); fix them or re-run before merging")
    meta = read_json(meta_path, MergeError, limit="dataset")
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise MergeError(f"{meta_path}: not a shapenetcoco dataset.json (no config)")
    return meta, mf.read_lines(path / contract.MANIFEST)


def check_files(records: dict[str, tuple[Path, dict]]) -> list[tuple[Path, str]]:
    """(source file, key) of every file to merge, each key checked as data (a plain relative
    path of its own instance, inside its shard, a regular file of the listed size)."""
    plan = []
    for key, (shard, record) in sorted(records.items()):
        try:
            rels = contract.instance_paths(record)
            for rel in rels:
                src = contract.inside(shard, rel)
                info = os.stat(src, follow_symlinks=False)
                if not stat.S_ISREG(info.st_mode):
                    raise contract.UnsafePath(f"{rel!r} is not a regular file")
                listed = record["files"][rel]
                expected = listed.get("bytes") if isinstance(listed, dict) else None
                if info.st_size != expected:
                    raise MergeError(f"{src} has {info.st_size} bytes, {shard}'s manifest says {expected}")
                plan.append((src, rel))
        except contract.UnsafePath as exc:
            raise MergeError(f"{shard}/{contract.MANIFEST}: {exc}; nothing was copied") from None
        except FileNotFoundError as exc:
            raise MergeError(f"{exc.filename} is missing (listed in {shard}'s manifest); nothing was copied") from None
    return plan


def merge(out: Path, shards: list[Path], move: bool = False) -> int:
    """Copy (or move) every instance of ``shards`` into ``out``; returns the instance count."""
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
    config = metas[0]["config"]
    for shard, meta in zip(shards, metas):
        if meta["config"] != config:
            changed = sorted(k for k in set(meta["config"]) | set(config) if meta["config"].get(k) != config.get(k))
            raise MergeError(f"{shard} was made with other settings than {shards[0]} ({', '.join(changed)})")
    if out.exists() and any(out.iterdir()):
        raise MergeError(f"{out} is not empty: merge into a new folder")
    plan = check_files(records)  # every key of every shard, before anything is copied
    out.mkdir(parents=True, exist_ok=True)
    transfer = shutil.move if move else shutil.copy2
    for src, rel in plan:
        dst = out / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        transfer(str(src), str(dst))
    for shard in shards:  # every category folder of every split, empty ones included
        for split in contract.SPLITS:
            if (shard / split).is_dir():
                for folder in (shard / split).iterdir():
                    if folder.is_dir() and not folder.is_symlink():
                        (out / split / folder.name).mkdir(parents=True, exist_ok=True)
    ordered = [r for _, (_, r) in sorted(records.items())]
    write_index(out, ordered, metas[0])  # shard configs hold no run settings (the shard included)
    return len(ordered)


@click.command("merge", short_help="Merge finished shard datasets into one.")
@click.argument("out", type=click.Path(path_type=Path))
@click.argument("shards", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--move", is_flag=True, help="Move the files instead of copying them (same filesystem).")
def command(out, shards, move):
    """Merge finished shard datasets (generate --shard I/N) into OUT."""
    try:
        n = merge(out, [Path(s) for s in shards], move=move)
    except MergeError as exc:
        click.echo(f"shapenetcoco merge: error: {exc}", err=True)
        sys.exit(2)
    click.echo(f"merged {n} instances from {len(shards)} shards into {out}; check it with: "
               f"shapenetcoco verify {out}", err=True)
