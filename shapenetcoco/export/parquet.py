"""``export --format parquet``: files by split, a row per view, for pyarrow and ``datasets``.

Files ``DEST/<split>-00000-of-0000N.parquet`` (Hugging Face's naming) of about
``--shard-size`` bytes (or views), zstd-compressed, row groups of at most 64 MB or 100 rows.
Columns of a row:

- ``key`` (``<synset>/<model_id>/<8-digit view>``), ``split``, ``category``, ``synset``,
  ``model_id`` (strings), ``view``, ``n_views`` (int32);
- the PNG maps (``rgb``, ``Color_01``, ``NOXRayTL_00``, ``NOXRayTL_01``) as
  ``{"bytes": the PNG's own bytes, "path": its file name}``, the layout of an Image of
  ``datasets`` (the schema's ``huggingface`` metadata says so: it decodes them);
- each ``Layers.exr`` layer as a fixed-size list array of shape (H, W, 3) or (H, W) float32, as
  stored (``datasets``' numpy format and pyarrow's ``flatten`` give the arrays);
- the camera as columns: ``K`` (3, 3), ``world_to_camera`` and ``camera_to_world`` (4, 4)
  float64, ``width``, ``height`` (int32), ``azimuth``, ``elevation``, ``distance``,
  ``distance_normalised``, ``nocs_diagonal`` (float64), ``nocs_centre`` (3) float64, and the
  whole Camera.json and CameraPose.json as text (``camera_json``, ``pose_json``).

pyarrow writes no time into a file, so the same input and options give the same bytes.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..dataset import contract
from ..dataset.reader import PNG_MAPS
from .common import Destination, ShardSize, views_in_order

ROW_GROUP_BYTES = 64 * 10 ** 6
ROW_GROUP_ROWS = 100
STRINGS = ("key", "split", "category", "synset", "model_id")
IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
FLOATS = ("azimuth", "elevation", "distance", "distance_normalised")


def fixed(dtype, shape) -> pa.DataType:
    """A fixed-size list type of ``shape`` (outermost first)."""
    out = dtype
    for n in reversed(shape):
        out = pa.list_(out, n)
    return out


def fixed_array(values: np.ndarray, dtype) -> pa.Array:
    """(B, *shape) numpy -> a fixed-size list array of B rows."""
    arr = pa.array(np.ascontiguousarray(values).reshape(-1), type=dtype)
    for n in reversed(values.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def schema(dataset, maps) -> pa.Schema:
    width, height = dataset.size
    layers = {layer.name: layer for layer in dataset.layers}
    fields = [(name, pa.string()) for name in STRINGS] + [("view", pa.int32()), ("n_views", pa.int32())]
    for name in maps:
        if name in PNG_MAPS:
            fields.append((name, IMAGE))
        else:
            n = len(layers[name].channels)
            fields.append((name, fixed(pa.float32(), (height, width, n) if n > 1 else (height, width))))
    fields += [("K", fixed(pa.float64(), (3, 3))), ("world_to_camera", fixed(pa.float64(), (4, 4))),
               ("camera_to_world", fixed(pa.float64(), (4, 4))), ("width", pa.int32()), ("height", pa.int32()),
               *((name, pa.float64()) for name in FLOATS), ("nocs_centre", fixed(pa.float64(), (3,))),
               ("nocs_diagonal", pa.float64()), ("camera_json", pa.string()), ("pose_json", pa.string())]
    features = {name: {"_type": "Image"} for name in maps if name in PNG_MAPS}
    meta = {"huggingface": json.dumps({"info": {"features": features}}, sort_keys=True)}
    return pa.schema(fields, metadata=meta)


def row(view, maps) -> tuple[dict, int]:
    """One view's values (numpy for the maps) and about how many bytes they hold."""
    cam = view.camera
    inst = view.instance
    out = {"key": view.key, "split": inst.split, "category": inst.category, "synset": inst.synset,
           "model_id": inst.model_id, "view": view.index, "n_views": int(inst.record["views"])}
    size = 0
    for name in maps:
        if name in PNG_MAPS:
            data = view.read_bytes(PNG_MAPS[name])
            out[name] = {"bytes": data, "path": view.path(name).name}
        else:
            data = view[name]
            out[name] = data
        size += len(data) if isinstance(data, bytes) else data.nbytes
    camera_file = contract.CAMERA if inst.dataset.format == contract.FORMAT else contract.POSE
    out.update(K=np.asarray(cam["K"], np.float64), world_to_camera=np.asarray(cam["world_to_camera"], np.float64),
               camera_to_world=np.asarray(cam["camera_to_world"], np.float64), width=int(cam["width"]),
               height=int(cam["height"]), nocs_centre=np.asarray(cam["nocs"]["centre"], np.float64),
               nocs_diagonal=float(cam["nocs"]["diagonal"]),
               camera_json=view.read_bytes(camera_file).decode("utf-8"),
               pose_json=json.dumps(view.pose, sort_keys=True))
    for name in FLOATS:
        out[name] = float(cam[name]) if cam.get(name) is not None else None
    return out, size


def table(rows: list[dict], sch: pa.Schema) -> pa.Table:
    columns = []
    for field in sch:
        values = [r[field.name] for r in rows]
        if pa.types.is_fixed_size_list(field.type):
            base = field.type
            while pa.types.is_fixed_size_list(base):
                base = base.value_type
            columns.append(fixed_array(np.stack(values), base))
        else:
            columns.append(pa.array(values, type=field.type))
    return pa.Table.from_arrays(columns, schema=sch)


class _File:
    """One open Parquet file being written (staged)."""

    def __init__(self, dest: Destination, rel: str, sch: pa.Schema):
        self.rel = rel
        self.stream = dest.stream(rel)
        self.hashed = self.stream.__enter__()
        self.writer = pq.ParquetWriter(pa.PythonFile(self.hashed, mode="w"), sch, compression="zstd",
                                       write_statistics=False)

    def write(self, rows: list[dict], sch: pa.Schema) -> None:
        self.writer.write_table(table(rows, sch), row_group_size=len(rows))
        self.hashed.samples += len(rows)

    def close(self, exc: BaseException | None = None) -> None:
        if exc is None:
            self.writer.close()
            self.stream.__exit__(None, None, None)
        else:
            self.stream.__exit__(type(exc), exc, exc.__traceback__)


def export(dataset, dest: Destination, maps, shard: ShardSize, shuffle, bar) -> dict:
    """Write every split's files (staged in DEST); returns ``{split: {"files", "views"}}``."""
    sch = schema(dataset, maps) if dataset.size else None
    splits = {}
    for split in contract.SPLITS:
        provisional: list[str] = []
        views = 0
        current: _File | None = None
        pending: list[dict] = []
        pending_bytes = 0
        try:
            for inst, index in views_in_order(dataset, split, shuffle):
                values, size = row(inst.view(index), maps)
                if current is not None and not pending and shard.full(current.hashed.size,
                                                                      current.hashed.samples, size):
                    current.close()
                    current = None
                if current is None:
                    provisional.append(f"{split}-{len(provisional):05d}.parquet.part")
                    current = _File(dest, provisional[-1], sch)
                pending.append(values)
                pending_bytes += size
                views += 1
                bar.update(1)
                at_limit = shard.samples is not None and current.hashed.samples + len(pending) >= shard.samples
                if pending_bytes >= ROW_GROUP_BYTES or len(pending) >= ROW_GROUP_ROWS or at_limit:
                    current.write(pending, sch)
                    pending, pending_bytes = [], 0
            if current is not None:
                if pending:
                    current.write(pending, sch)
                current.close()
                current = None
        except BaseException as exc:
            if current is not None:
                current.close(exc)
            raise
        names = []
        for i, rel in enumerate(provisional):
            names.append(f"{split}-{i:05d}-of-{len(provisional):05d}.parquet")
            dest.rename(rel, names[-1])
        splits[split] = {"files": names, "views": views}
    return splits


def count(dest: Destination, splits: dict) -> dict[str, int]:
    """The rows of the staged files, read back from their footers."""
    found = {}
    for split, entry in splits.items():
        n = 0
        for rel in entry["files"]:
            rows = pq.ParquetFile(dest.staged_file(rel)).metadata.num_rows
            if rows != dest.files[rel]["samples"]:
                raise RuntimeError(f"{rel}: {rows} rows read back, {dest.files[rel]['samples']} written")
            n += rows
        found[split] = n
    return found
