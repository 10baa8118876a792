"""``export --format webdataset``: tar shards, one sample per view.

Shards ``DEST/<split>-000000.tar``, ``-000001`` ... of about ``--shard-size`` bytes (or that
many views). A sample is keyed ``<synset>/<model_id>/<8-digit view>`` (``common.sample_key``:
no dot, percent-encoded) and holds, as the webdataset library decodes them without custom
code: ``rgb.png``, ``color_01.png``, ``noxraytl_00.png``, ``noxraytl_01.png`` (the PNGs' own
bytes; field names in lower case, as the library reads them), each ``Layers.exr`` layer as ``<layer>.npy`` ((H, W, 3) or (H, W) float32, as stored),
``camera.json`` (Camera.json's bytes), ``pose.json`` (CameraPose.json's bytes) and
``meta.json`` (split, category, synset, model id, view). ``--compress``: the float maps as
``<layer>.npy.gz`` (gzip, mostly zeros off the object: several times smaller), decoded too. Tar members carry no time, owner
or mode of this machine, so the same input and options give the same bytes.
"""

from __future__ import annotations

import gzip
import io
import json
import tarfile

from ..dataset import contract
from ..dataset.reader import PNG_MAPS, View
from .common import Destination, ShardSize, about, npy, sample_key, views_in_order

BLOCK = tarfile.BLOCKSIZE


def members(view: View, maps, compress: bool = False) -> list[tuple[str, bytes]]:
    """``(field, bytes)`` of one sample, in a fixed order; ``compress``: the float maps gzipped
    (``<layer>.npy.gz``, no time in the header), which webdataset and datasets also decode."""
    out = []
    for name in maps:
        if name in PNG_MAPS:
            out.append((f"{name.lower()}.png", view.read_bytes(PNG_MAPS[name])))
        elif compress:
            out.append((f"{name}.npy.gz", gzip.compress(npy(view[name]), compresslevel=6, mtime=0)))
        else:
            out.append((f"{name}.npy", npy(view[name])))
    out.append(("camera.json", view.read_bytes(contract.CAMERA if view.instance.dataset.format == contract.FORMAT
                                               else contract.POSE)))
    out.append(("pose.json", json.dumps(view.pose, sort_keys=True).encode("utf-8")
                if view.instance.dataset.format != contract.FORMAT else view.read_bytes(contract.POSE)))
    out.append(("meta.json", json.dumps(about(view), sort_keys=True).encode("utf-8")))
    return out


def tar_bytes(fields: list[tuple[str, bytes]]) -> int:
    """What the fields take in a tar: a header block each and the data padded to blocks."""
    return sum(BLOCK + -(-len(data) // BLOCK) * BLOCK for _, data in fields)


def add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = len(data), 0, 0o644, 0, 0, "", ""
    tar.addfile(info, io.BytesIO(data))


def estimate(dataset, maps) -> int:
    """About the bytes the shards take: the PNGs as listed, the float maps' raw size, the JSONs."""
    total = 0
    size = dataset.size or (0, 0)
    per_map = {layer.name: size[0] * size[1] * 4 * len(layer.channels) + 128 + BLOCK for layer in dataset.layers}
    suffixes = {PNG_MAPS[m].suffix for m in maps if m in PNG_MAPS} | {contract.CAMERA.suffix, contract.POSE.suffix}
    for inst in dataset:
        for rel, entry in inst.record.get("files", {}).items():
            parsed = contract.parse_frame(rel.rsplit("/", 1)[-1])
            if parsed and parsed[1] in suffixes:
                total += int(entry.get("bytes", 0)) + 2 * BLOCK
        total += inst.n_views * (sum(per_map.get(m, 0) for m in maps) + 2 * BLOCK)
    return total


def export(dataset, dest: Destination, maps, shard: ShardSize, shuffle, bar, compress: bool = False) -> dict:
    """Write every split's shards (staged in DEST); returns ``{split: {"files", "views"}}``."""
    splits = {}
    for split in contract.SPLITS:
        names: list[str] = []
        views = 0
        stream = tar = hashed = None
        try:
            for inst, index in views_in_order(dataset, split, shuffle):
                view = inst.view(index)
                fields = members(view, maps, compress)
                size = tar_bytes(fields)
                if hashed is not None and shard.full(hashed.size, hashed.samples, size):
                    tar.close()
                    stream.__exit__(None, None, None)
                    stream = tar = hashed = None
                if hashed is None:
                    names.append(f"{split}-{len(names):06d}.tar")
                    stream = dest.stream(names[-1])
                    hashed = stream.__enter__()
                    tar = tarfile.open(fileobj=hashed, mode="w", format=tarfile.PAX_FORMAT)
                key = sample_key(view)
                for field, data in fields:
                    add(tar, f"{key}.{field}", data)
                hashed.samples += 1
                views += 1
                bar.update(1)
            if hashed is not None:
                tar.close()
                stream.__exit__(None, None, None)
                stream = None
        except BaseException as exc:
            if stream is not None:
                stream.__exit__(type(exc), exc, exc.__traceback__)
            raise
        splits[split] = {"files": names, "views": views}
    return splits


def count(dest: Destination, splits: dict) -> dict[str, int]:
    """The samples in the staged shards, read back from their tar headers (distinct keys)."""
    found = {}
    for split, entry in splits.items():
        n = 0
        for rel in entry["files"]:
            with tarfile.open(dest.staged_file(rel)) as tar:
                keys = {m.name.split(".", 1)[0] for m in tar.getmembers()}
            if len(keys) != dest.files[rel]["samples"]:
                raise RuntimeError(f"{rel}: {len(keys)} samples read back, {dest.files[rel]['samples']} written")
            n += len(keys)
        found[split] = n
    return found
