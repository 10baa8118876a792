"""``export --format xnocs``: the original published layout, without EXR: the smallest thing to share.

``DEST/<split>/<synset>/<model_id>/frame_XXXXXXXX_<Type>`` with Type in ``Color_00.png``,
``Color_01.png``, ``NOXRayTL_00.png``, ``NOXRayTL_01.png`` (8-bit) and ``CameraPose.json``
(``{"position", "rotation"}``, the original authors' convention): the files of OUT, byte for
byte, so the X-NOCS authors' loaders read DEST as they read their data. No ``Layers.exr``,
no ``Camera.json``.
"""

from __future__ import annotations

from ..dataset import contract
from .common import Destination, views_in_order

FILES = (*contract.PNG_FILES, contract.POSE)


def estimate(dataset, maps=None) -> int:
    """The bytes the copies take (the manifest's sizes), with a block per file."""
    suffixes = {f.suffix for f in FILES}
    return sum(int(entry.get("bytes", 0)) + 4096 for inst in dataset for rel, entry in inst.record.get("files", {}).items()
               if (contract.parse_frame(rel.rsplit("/", 1)[-1]) or (0, ""))[1] in suffixes)


def export(dataset, dest: Destination, maps, shard, shuffle, bar) -> dict:
    """Stage every view's files for DEST; returns ``{split: {"files", "views"}}``."""
    if dataset.format != contract.FORMAT:
        raise ValueError(f"xnocs export reads {contract.FORMAT} (its CameraPose.json is the authors')")
    splits = {}
    for split in contract.SPLITS:
        views = 0
        for inst, index in views_in_order(dataset, split, None):
            view = inst.view(index)
            for file in FILES:
                rel = f"{inst.rel}/{contract.frame_name(index, file.suffix)}"
                dest.stage(rel, view.read_bytes(file), samples=1 if file is contract.COLOR_00 else 0)
            views += 1
            bar.update(1)
        splits[split] = {"files": views * len(FILES), "views": views}
    return splits


def count(dest: Destination, splits: dict) -> dict[str, int]:
    """The views staged per split (one Color_00.png each) and every view's five files present."""
    found = {s: 0 for s in splits}
    per_view: dict[str, int] = {}
    for rel, entry in dest.files.items():
        split = rel.split("/", 1)[0]
        if not dest.staged_file(rel).is_file():
            raise RuntimeError(f"{rel}: staged but not there")
        found[split] += entry["samples"]
        folder, name = rel.rsplit("/", 1)
        per_view[f"{folder}/{name[:14]}"] = per_view.get(f"{folder}/{name[:14]}", 0) + 1
    incomplete = [k for k, n in per_view.items() if n != len(FILES)]
    if incomplete:
        raise RuntimeError(f"views without their {len(FILES)} files: {incomplete[:3]}")
    return found
