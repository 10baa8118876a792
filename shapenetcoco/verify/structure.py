"""Structure checks: dataset.json, manifest, splits and folders agree."""

from __future__ import annotations

import fcntl
import json
from pathlib import Path

from .. import contract
from .report import Report


def read_dataset(out: Path, report: Report) -> tuple[dict | None, list[dict]]:
    """dataset.json and the manifest records (problems recorded, never raised)."""
    meta = None
    try:
        meta = json.loads((out / contract.DATASET_JSON).read_text())
        if meta.get("format") != contract.FORMAT:
            report.add("dataset.json", "structure", f"unknown format {meta.get('format')!r}")
    except FileNotFoundError:
        report.add("dataset.json", "structure", "missing")
    except (OSError, json.JSONDecodeError) as exc:
        report.add("dataset.json", "structure", f"does not parse: {exc}")
    records, seen = [], {}
    path = out / contract.MANIFEST
    if not path.exists():
        report.add("manifest.jsonl", "structure", "missing")
        return meta, records
    for n, raw in enumerate(path.read_bytes().split(b"\n"), 1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw)
            key = contract.record_key(record)
            record["split"], record["files"], record["views"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            report.add(f"manifest.jsonl:{n}", "structure", f"unreadable line ({exc})")
            continue
        if key in seen:
            report.add(f"manifest.jsonl:{n}", "structure", f"{key} listed twice (first on line {seen[key]})")
            continue
        seen[key] = n
        records.append(record)
    return meta, records


def check_structure(out: Path, meta: dict | None, records: list[dict], report: Report) -> None:
    listed = {contract.record_key(r): r for r in records}
    members: dict[str, list[str]] = {}
    for split in contract.SPLITS:
        path = out / contract.split_list_rel(split)
        if not path.exists():
            report.add(f"splits/{split}.txt", "structure", "missing")
            continue
        for line in path.read_text().split():
            members.setdefault(line, []).append(split)
    for key, splits in members.items():
        if len(splits) > 1:
            report.add("splits/", "structure", f"{key} is in more than one split: {', '.join(splits)}")
        if key not in listed:
            report.add(f"splits/{splits[0]}.txt", "structure", f"{key} is not in the manifest")
    for key, record in listed.items():
        if key not in members:
            report.add("splits/", "structure", f"{key} is in no split file")
        elif record["split"] not in members[key]:
            report.add(f"splits/{members[key][0]}.txt", "structure",
                       f"{key} is in split {members[key][0]} but the manifest says {record['split']}")
    check_folders(out, listed, report)
    if meta is not None and meta.get("counts", {}).get("instances") not in (None, len(records)):
        report.add("dataset.json", "structure",
                   f"counts.instances is {meta['counts']['instances']} but the manifest lists {len(records)}")


def foreign_message(name: str) -> str:
    """The note on a file or folder that shapenetcoco did not write (verify leaves it alone)."""
    if name.endswith(".cache"):
        return "not written by shapenetcoco (a cache of the original X-NOCS loaders); left alone"
    return "not written by shapenetcoco; left alone"


def check_folders(out: Path, listed: dict[str, dict], report: Report) -> None:
    """OUT's own entries, ``<split>/`` and ``<split>/<synset>/``: only folders there are ours.

    Every directory ``<split>/<synset>/<model_id>`` is an instance folder and must have a
    manifest line (else it is half-written or stray: a problem). Other files in the split and
    synset folders (the original loaders' ``glob.cache``, ``all_glob.cache``, ``dirs.cache``)
    and unknown entries of OUT are notes. Empty split and synset folders are fine: generate
    makes ``<split>/<synset>/`` for every requested category. What lies inside an instance
    folder is the instance check's business (a foreign file there is a problem).
    """
    known = set(contract.FOLDERS) | set(contract.FILES)
    for entry in sorted(out.iterdir()):
        if entry.name not in known:
            report.note(entry.name, "structure", foreign_message(entry.name))
    for split in contract.SPLITS:
        root = out / split
        if not root.exists():
            continue
        if not root.is_dir():
            report.add(split, "structure", "is not a folder (the split's instances live in OUT/<split>/)")
            continue
        for synset in sorted(root.iterdir()):
            if not synset.is_dir():
                report.note(synset.relative_to(out), "structure", foreign_message(synset.name))
                continue
            for folder in sorted(synset.iterdir()):
                if not folder.is_dir():
                    report.note(folder.relative_to(out), "structure", foreign_message(folder.name))
                    continue
                key = contract.instance_key(synset.name, folder.name)
                if key not in listed or listed[key]["split"] != split:
                    report.add(folder.relative_to(out), "structure",
                               "instance folder without a manifest line (half-written or stray): remove it "
                               "or re-run generate to finish it")


def generation_in_progress(out: Path) -> str | None:
    """The holder of OUT/.lock when a generate run is writing OUT, else None."""
    lock = out / contract.LOCK
    if not lock.exists():
        return None
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            return f.read().strip() or "another process"
        fcntl.flock(f, fcntl.LOCK_UN)
    return None
