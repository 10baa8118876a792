"""Structure checks: dataset.json, manifest, splits and folders agree.

The manifest is data: a line whose split, synset, model id, view count or file list could
lead verify out of the dataset or make it loop is one problem line and is not checked
further (``UNSAFE`` marks it), and the files verify reads here (dataset.json, the
manifest, the split lists, the lock) must be regular files, so none can block it.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
from pathlib import Path

from ..dataset.jsonfile import parse_json
from ..sources import catalog
from ..dataset import card, contract
from .report import Report

UNSAFE = "_verify_unsafe"  # set on a manifest record that names paths outside the dataset
MAX_VIEWS = 100_000        # a view count above this is not a view count


def read_regular(path: Path) -> bytes:
    """The bytes of ``path`` if it is a regular file (not a FIFO, device or folder, which could
    block or never end); FileNotFoundError if it is missing, OSError otherwise."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO opens without waiting for a writer
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(f"{path.name} is not a regular file")
        chunks = []
        while block := os.read(fd, 1 << 20):
            chunks.append(block)
        return b"".join(chunks)
    finally:
        os.close(fd)


def record_problem(record: dict) -> str | None:
    """Why a manifest record cannot be checked safely, or None: split one of
    ``contract.SPLITS``, synset and model id each one plain path part, views a count,
    files an object."""
    split, synset, model_id = record.get("split"), record.get("synset"), record.get("model_id")
    if split not in contract.SPLITS:
        return f"split {split!r} is not one of {', '.join(contract.SPLITS)}"
    for name, value in (("synset", synset), ("model_id", model_id)):
        if not isinstance(value, str) or not value or "/" in value or value in (".", "..") or "\x00" in value \
                or "\\" in value:
            return f"{name} {value!r} is not a plain folder name"
    views = record.get("views")
    if not isinstance(views, int) or isinstance(views, bool) or not 1 <= views <= MAX_VIEWS:
        return f"views {views!r} is not a view count (1 to {MAX_VIEWS})"
    if not isinstance(record.get("files"), dict):
        return "files is not an object of path: {sha256, bytes}"
    return None


def read_dataset(out: Path, report: Report) -> tuple[dict | None, list[dict]]:
    """dataset.json and the manifest records (problems recorded, never raised).

    A record that fails :func:`record_problem` or whose instance folder is not inside OUT
    is kept (so splits and counts still agree) but marked ``UNSAFE``, with one problem line."""
    meta = None
    try:
        meta = parse_json(read_regular(out / contract.DATASET_JSON), contract.DATASET_JSON)
        if not isinstance(meta, dict):
            report.add("dataset.json", "structure", "is not a JSON object")
            meta = None
        elif meta.get("format") != contract.FORMAT:
            report.add("dataset.json", "structure", f"unknown format {meta.get('format')!r}")
    except FileNotFoundError:
        report.add("dataset.json", "structure", "missing")
    except (OSError, ValueError) as exc:
        report.add("dataset.json", "structure", f"does not parse: {exc}")
    records, seen = [], {}
    path = out / contract.MANIFEST
    try:
        raw_manifest = read_regular(path)
    except FileNotFoundError:
        report.add("manifest.jsonl", "structure", "missing")
        return meta, records
    except OSError as exc:
        report.add("manifest.jsonl", "structure", f"cannot be read: {exc}")
        return meta, records
    for n, raw in enumerate(raw_manifest.split(b"\n"), 1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw)
            key = contract.record_key(record)
            record["split"], record["files"], record["views"]
        except (ValueError, KeyError, TypeError) as exc:
            report.add(f"manifest.jsonl:{n}", "structure", f"unreadable line ({exc})")
            continue
        if key in seen:
            report.add(f"manifest.jsonl:{n}", "structure", f"{key} listed twice (first on line {seen[key]})")
            continue
        why = record_problem(record)
        if why is None:
            try:
                contract.inside(out, str(contract.instance_rel(record["split"], key)))
            except contract.UnsafePath as exc:
                why = f"its instance folder is not inside the dataset ({exc})"
        if why is not None:
            report.add(f"manifest.jsonl:{n}", "structure", f"{key!r}: {why}; not checked")
            record[UNSAFE] = True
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
        try:
            text = read_regular(path).decode("utf-8", errors="replace")
        except OSError as exc:
            report.add(f"splits/{split}.txt", "structure", f"cannot be read: {exc}")
            continue
        for line in text.split():
            members.setdefault(line, []).append(split)
    for key, splits in members.items():
        if len(splits) > 1:
            report.add("splits/", "structure", f"{key} is in more than one split: {', '.join(splits)}")
        if key not in listed:
            report.add(f"splits/{splits[0]}.txt", "structure", f"{key} is not in the manifest")
    for key, record in listed.items():
        if key not in members:
            report.add("splits/", "structure", f"{key} is in no split file")
        elif str(record["split"]) not in members[key]:
            report.add(f"splits/{members[key][0]}.txt", "structure",
                       f"{key} is in split {members[key][0]} but the manifest says {record['split']}")
    check_folders(out, listed, report)
    check_categories(meta, records, report)
    check_counts(meta, records, report)
    check_completion(meta, report)
    check_card(out, records, report)


def check_counts(meta: dict | None, records: list[dict], report: Report) -> None:
    """dataset.json's counts against the manifest: instances, views, per split, per category."""
    counts = meta.get("counts") if meta is not None else None
    if not isinstance(counts, dict):
        return
    safe = [r for r in records if not r.get(UNSAFE)]
    listed = {"instances": len(records), "views": sum(r["views"] for r in safe) if len(safe) == len(records) else None,
              "per_split": {s: sum(r["split"] == s for r in records) for s in contract.SPLITS}, "per_category": {}}
    for r in records:
        listed["per_category"][r.get("category")] = listed["per_category"].get(r.get("category"), 0) + 1
    for field, value in listed.items():
        if value is not None and field in counts and counts[field] != value:
            report.add("dataset.json", "record", f"counts.{field} is {counts[field]!r} but the manifest lists {value!r}")


def check_card(out: Path, records: list[dict], report: Report) -> None:
    """``OUT/README.md``, the dataset card (dataset/card.py), against the manifest: its counts table
    (instances and views per split and category, and in all) and its size category; its contact
    sheet must be there. No card (a dataset made before cards) is a note."""
    path = Path(out) / contract.CARD
    if not path.exists() and not path.is_symlink():
        report.note(contract.CARD, "card", "no dataset card (made by an earlier version?): the next generate or "
                                           "merge run on this dataset writes it")
        return
    try:
        text = read_regular(path).decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        report.add(contract.CARD, "card", f"cannot be read as the dataset card: {exc}")
        return
    if any(r.get(UNSAFE) for r in records):
        report.skip("card", "a manifest line could not be read safely")
        return

    def said(pair) -> str:
        return "nothing" if pair is None else f"{pair[0]} instance(s), {pair[1]} view(s)"

    rows, total, size = card.read_counts(text)
    listed = card.counts(records)
    for key in sorted(set(rows) | set(listed)):
        if rows.get(key) != listed.get(key):
            report.add(contract.CARD, "card", f"{key[0]} {key[1]} ({key[2]}): the card says {said(rows.get(key))} "
                       f"but the manifest lists {said(listed.get(key))}; generate or merge rewrites it")
    views = sum(int(r["views"]) for r in records)
    if total != [len(records), views]:
        report.add(contract.CARD, "card", f"in all: the card says {said(total)} but the manifest lists "
                   f"{said([len(records), views])}")
    if size != card.size_category(views):
        report.add(contract.CARD, "card", f"size category {size!r}, but {views} views are {card.size_category(views)!r}")
    if records and not (Path(out) / contract.CONTACT_SHEET).is_file():
        report.add(contract.CONTACT_SHEET, "card", "missing (the card shows it)")


def check_completion(meta: dict | None, report: Report) -> None:
    """A NOTE (a FAIL with --strict) where dataset.json says the last run did not make every
    instance it planned (``completion``, written by generate and merge)."""
    completion = meta.get("completion") if isinstance(meta, dict) else None
    if completion is None or completion == {}:  # a dataset of an earlier version; {}: no run began yet
        return
    if not isinstance(completion, dict) or completion.get("state") not in ("finished", "incomplete", "running"):
        report.add("dataset.json", "record", f"completion {completion!r} is not a completion record")
        return
    made, planned = completion.get("made"), completion.get("planned")
    if completion["state"] == "finished" and made == planned:
        return
    if completion["state"] == "finished":
        report.add("dataset.json", "record", f"completion says finished but made {made!r} of {planned!r} planned")
    elif completion["state"] == "running":
        report.note("dataset.json", "complete", f"incomplete: the last run did not finish (killed, out of disk, or "
                                                f"still running): {made} of {planned} planned instances were made "
                                                "when it began; run the same command again to finish it")
    else:
        report.note("dataset.json", "complete", f"incomplete: the last run made {made} of {planned} planned "
                                                f"instances ({completion.get('reason')}); run the same command "
                                                "again to finish it")


def check_categories(meta: dict | None, records: list[dict], report: Report) -> None:
    """Categories outside manifests/categories.json (records with ``id_kind``): the folder id is
    what ``id_kind`` says (a synset: 8 digits; a slug: ``catalog.slug`` of itself), one category
    per folder, and dataset.json's ``categories`` names the same."""
    own: dict[str, dict] = {}
    folder_of: dict[str, str] = {}
    for record in records:
        name, synset, kind = record.get("category"), record.get("synset"), record.get("id_kind")
        if folder_of.setdefault(str(synset), str(name)) != str(name):
            report.add("manifest.jsonl", "structure", f"{synset}/ holds two categories: "
                       f"{folder_of[str(synset)]!r} and {name!r}")
        if "id_kind" not in record:
            continue
        if kind == "synset":
            good = isinstance(synset, str) and bool(catalog.SYNSET.match(synset))
        elif kind == "slug":
            try:
                good = isinstance(synset, str) and catalog.slug(synset) == synset
            except ValueError:
                good = False
        else:
            report.add("manifest.jsonl", "structure", f"{contract.record_key(record)}: id_kind {kind!r} is "
                       f"not one of {', '.join(catalog.ID_KINDS)}")
            continue
        if not good:
            report.add("manifest.jsonl", "structure", f"{contract.record_key(record)}: {synset!r} is not a "
                       f"{kind} (id_kind)")
        own[str(name)] = {"synset": synset, "id_kind": kind}
    if meta is not None and (meta.get("categories") or {}) != own:
        report.add("dataset.json", "structure", f"categories {meta.get('categories')!r} do not match the "
                   f"manifest's categories outside the table ({own!r})")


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
    try:
        if not stat.S_ISREG(os.lstat(lock).st_mode):
            return None  # not a lock generate made (a FIFO could block the open below)
    except OSError:
        return None
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            return f.read().strip() or "another process"
        fcntl.flock(f, fcntl.LOCK_UN)
    return None
