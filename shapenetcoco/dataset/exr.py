"""EXR reading and writing with the OpenEXR Python bindings.

``read_channels`` flattens single- and multi-part files into one dict of
``"layer.channel" -> (H, W) float32 array``; Cycles' multilayer files are
multi-part with names ``ViewLayer.<pass>.<channel>``, whose ``ViewLayer.``
prefix is dropped.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import OpenEXR
from ..errors import UserError

COMPRESSION = {
    "zip": OpenEXR.ZIP_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
    "none": OpenEXR.NO_COMPRESSION,
}


class ExrError(UserError, ValueError):
    """An EXR file that cannot be read or lacks a channel."""


def read_channels(path: str | os.PathLike, strip_prefix: str = "ViewLayer.", *,
                  data: bytes | None = None) -> dict[str, np.ndarray]:
    """All channels of an EXR as ``name -> (H, W) float32``; interleaved RGB(A) parts are split.

    ``data``: the file's bytes, already read (decoded from memory; ``path`` names it in errors)."""
    out: dict[str, np.ndarray] = {}
    try:
        source = str(path) if data is None else io.BytesIO(data)
        with OpenEXR.File(source, separate_channels=True) as f:
            for part in f.parts:
                for name, channel in part.channels.items():
                    key = name[len(strip_prefix):] if strip_prefix and name.startswith(strip_prefix) else name
                    out[key] = np.asarray(channel.pixels, dtype=np.float32)
    except Exception as exc:
        raise ExrError(f"cannot read EXR {path}: {exc}") from exc
    return out


def read_part_channels(path: str | os.PathLike, part: int = 0) -> dict[str, np.ndarray]:
    """The channels of one part (default the first) as ``name -> (H, W) float32``, names as stored.

    Raises :class:`ExrError` (with the underlying exception as ``__cause__``) when the file cannot be read.
    """
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            return {name: np.asarray(channel.pixels, dtype=np.float32)
                    for name, channel in f.parts[part].channels.items()}
    except Exception as exc:
        raise ExrError(f"cannot read EXR {path}: {exc}") from exc


def write_channels(path: str | os.PathLike, channels: dict[str, np.ndarray], half: bool = False,
                   compression: str = "zip") -> None:
    """Write ``name -> (H, W)`` arrays as one scanline part, float32 or half, lossless."""
    dtype = np.float16 if half else np.float32
    data = {name: np.ascontiguousarray(array, dtype=dtype) for name, array in channels.items()}
    header = {"compression": COMPRESSION[compression], "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, data) as f:
        f.write(str(Path(path)))


def write_grey_rgb(path: str | os.PathLike, values: np.ndarray) -> None:
    """(H, W) values as an uncompressed float32 RGB EXR with R = G = B: a data image that
    Blender loads quickly (e.g. the worker's per-pixel hit-count texture)."""
    write_channels(path, {"R": values, "G": values, "B": values}, compression="none")
