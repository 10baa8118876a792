"""What a PLY or OFF file declares, held against what it holds; OFF read here in full.

trimesh reads a PLY's data by the counts of its header, so a header that overstates its
vertices reads face rows as vertices, and one that overstates its faces drops the rest.
Before trimesh sees a PLY, :func:`check_ply` parses the header and checks that the body holds
the rows (ASCII: one line per row, each with the tokens its properties need) or the bytes
(binary) it declares, raising :class:`MeshFormatError` naming both counts; rows beyond the
declared ones are a note. :func:`ply_colours` reads the vertex colours from the body itself
(trimesh wraps 8-bit values out of range and casts float NaN to 0): 8-bit and 16-bit values
are clipped to their range, float values (meant in [0, 1]) clipped, NaN read as white, and
each repair is a note.

OFF (and COFF/NOFF/CNOFF) is simple enough to read here: :func:`read_off` returns the
polygons as stored, so they are split by ``meshes/triangulate.py`` like an OBJ's.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np


class MeshFormatError(ValueError):
    """A mesh file whose content contradicts its own header, or is not the format it claims."""


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_HEADER_LIMIT = 1 << 20


@dataclass
class PlyProperty:
    name: str
    dtype: str                  # numpy type code of a scalar, or of a list's items
    count_dtype: str | None = None  # a list's count type; None for a scalar


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[PlyProperty]

    @property
    def scalar(self) -> bool:
        return all(p.count_dtype is None for p in self.properties)


@dataclass
class PlyHeader:
    format: str                 # "ascii", "binary_little_endian" or "binary_big_endian"
    elements: list[PlyElement]
    body: int                   # offset of the first byte after ``end_header``'s line


def _count(word: bytes, what: str) -> int:
    if not re.fullmatch(rb"[0-9]{1,18}", word):
        raise MeshFormatError(f"the header's {what} count {word[:20]!r} is not a whole number")
    return int(word)


def read_ply_header(data: bytes) -> PlyHeader:
    """The header of a PLY file's bytes; MeshFormatError where it is not one."""
    end = re.search(rb"end_header[ \t]*\r?\n", data[:_HEADER_LIMIT])
    if not data.startswith(b"ply") or end is None:
        raise MeshFormatError("not a PLY file (no 'ply' ... 'end_header' header)")
    fmt, elements = "", []
    for line in data[:end.start()].split(b"\n")[1:]:
        words = line.split()
        if not words or words[0] in (b"comment", b"obj_info"):
            continue
        if words[0] == b"format" and len(words) >= 2:
            fmt = words[1].decode("ascii", "replace")
        elif words[0] == b"element" and len(words) >= 3:
            elements.append(PlyElement(words[1].decode("ascii", "replace"), _count(words[2], words[1].decode(
                "ascii", "replace")), []))
        elif words[0] == b"property" and elements:
            names = [w.decode("ascii", "replace") for w in words[1:]]
            if names[:1] == ["list"] and len(names) >= 4 and names[1] in _PLY_TYPES and names[2] in _PLY_TYPES:
                elements[-1].properties.append(PlyProperty(names[3], _PLY_TYPES[names[2]], _PLY_TYPES[names[1]]))
            elif len(names) >= 2 and names[0] in _PLY_TYPES:
                elements[-1].properties.append(PlyProperty(names[1], _PLY_TYPES[names[0]]))
            else:
                raise MeshFormatError(f"the header's property line {line.strip()[:60]!r} names no PLY type")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFormatError(f"the header's format {fmt!r} is none of ascii, binary_little_endian, "
                              "binary_big_endian")
    return PlyHeader(fmt, elements, end.end())


_PLURALS = {"vertex": "vertices"}


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {_PLURALS.get(word, word + 's')}"


def declared(header: PlyHeader) -> str:
    """What a PLY header declares, in words: ``"8 vertices and 12 faces"``."""
    return " and ".join(_plural(e.count, e.name) for e in header.elements)


def _ascii_rows(header: PlyHeader, data: bytes) -> tuple[list[list[bytes]], list[str]]:
    """The body's rows (each a list of lines' tokens), one list per element; MeshFormatError
    where the file holds fewer rows than declared or a row lacks tokens."""
    lines = [line for line in data[header.body:].split(b"\n") if line.strip()]
    need = sum(e.count for e in header.elements)
    if len(lines) < need:
        raise MeshFormatError(f"the header declares {declared(header)} ({need} rows) but the file holds "
                              f"{len(lines)} data line(s): it is cut, or its counts are wrong")
    notes = []
    if len(lines) > need:
        notes.append(f"{len(lines) - need} line(s) after the {need} rows the header declares were ignored")
    rows, at = [], 0
    for element in header.elements:
        block = [line.split() for line in lines[at:at + element.count]]
        at += element.count
        if element.scalar:
            k = len(element.properties)
            bad = next((i for i, r in enumerate(block) if len(r) != k), None)
        elif len(element.properties) == 1:
            bad = next((i for i, r in enumerate(block)
                        if not r or not r[0].isdigit() or len(r) != int(r[0]) + 1), None)
        else:
            bad = None
        if bad is not None:
            raise MeshFormatError(f"{element.name} row {bad + 1} of {element.count} ({b' '.join(block[bad])[:50]!r}) "
                                  "does not have the values the header declares: its counts are wrong")
        rows.append(block)
    return rows, notes


def _binary_size(header: PlyHeader) -> int:
    """The fewest bytes the body of a binary PLY can hold (every list empty)."""
    size = 0
    for e in header.elements:
        row = sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in e.properties)
        size += e.count * row
    return size


def check_ply(data: bytes) -> tuple[PlyHeader, list[str]]:
    """The header of a PLY whose body holds what it declares, and notes; MeshFormatError else."""
    header = read_ply_header(data)
    if header.format == "ascii":
        return header, _ascii_rows(header, data)[1]
    least, held = _binary_size(header), len(data) - header.body
    if held < least:
        raise MeshFormatError(f"the header declares {declared(header)}, at least {least} bytes, but the file holds "
                              f"{held} after its header: it is cut, or its counts are wrong")
    return header, []


def _colour_columns(element: PlyElement) -> list[int] | None:
    names = [p.name for p in element.properties]
    for spelling in _COLOUR_NAMES:
        if all(n in names for n in spelling):
            return [names.index(n) for n in spelling]
    return None


def ply_colours(header: PlyHeader, data: bytes) -> tuple[np.ndarray | None, list[str]]:
    """(n, 3) float64 vertex colours in [0, 1] (as stored: sRGB-encoded) of a checked PLY, or
    None where it has none (or they are not readable here: a binary vertex element with a list),
    and notes on what was repaired."""
    vertex = next((e for e in header.elements if e.name == "vertex"), None)
    columns = _colour_columns(vertex) if vertex is not None else None
    if columns is None:
        return None, []
    types = [vertex.properties[c].dtype for c in columns]
    if not vertex.scalar:  # a list among the vertex's properties: its columns move row by row
        return None, []
    if header.format == "ascii":
        rows = _ascii_rows(header, data)[0][header.elements.index(vertex)]
        with np.errstate(all="ignore"):
            try:
                values = np.array([[float(r[c]) for c in columns] for r in rows], dtype=np.float64).reshape(-1, 3)
            except ValueError:
                raise MeshFormatError("a vertex colour is not a number") from None
    else:
        if not all(e.scalar for e in header.elements[:header.elements.index(vertex) + 1]):
            return None, []
        order = "<" if header.format == "binary_little_endian" else ">"
        offset = header.body + sum(e.count * sum(np.dtype(p.dtype).itemsize for p in e.properties)
                                   for e in header.elements[:header.elements.index(vertex)])
        dtype = np.dtype([(f"p{i}", order + p.dtype) for i, p in enumerate(vertex.properties)])
        table = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)
        values = np.stack([table[f"p{c}"].astype(np.float64) for c in columns], axis=1)
    scale = {"u1": 255.0, "i1": 255.0, "u2": 65535.0, "i2": 65535.0, "u4": 255.0, "i4": 255.0}.get(types[0], 1.0)
    values = values / scale
    notes = []
    nan = ~np.isfinite(values)
    if nan.any():
        notes.append(f"{int(nan.any(axis=1).sum())} vertex colour(s) are not numbers (NaN or infinite); "
                     "read as white")
        values = np.where(nan, 1.0, values)
    out = (values < 0) | (values > 1)
    if out.any():
        top = "255" if scale == 255.0 else "65535" if scale == 65535.0 else "1"
        notes.append(f"{int(out.any(axis=1).sum())} vertex colour(s) lie outside 0..{top}; clipped to it")
        values = np.clip(values, 0.0, 1.0)
    return values, notes


# ------------------------------------------------------------------------------------ OFF


def _off_colours(raw: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(n, 3) OFF colours in [0, 1]: integers 0..255 when any value exceeds 1, else floats in
    [0, 1]; NaN white and values out of range clipped, each with a note (as ``ply_colours``)."""
    notes = []
    finite = np.isfinite(raw)
    if not finite.all():
        notes.append(f"{int((~finite).any(axis=1).sum())} vertex colour(s) are not numbers (NaN or infinite); "
                     "read as white")
    top = 255.0 if finite.any() and np.nanmax(np.where(finite, raw, 0.0)) > 1 else 1.0
    values = np.where(finite, raw / top, 1.0)
    out = (values < 0) | (values > 1)
    if out.any():
        notes.append(f"{int(out.any(axis=1).sum())} vertex colour(s) lie outside 0..{top:g}; clipped to it")
    return np.clip(values, 0.0, 1.0), notes


@dataclass
class OffMesh:
    vertices: np.ndarray        # (n, 3) float64
    sizes: np.ndarray           # (F,) int64 corners per face, each >= 3
    v: np.ndarray               # (C,) int64 corner vertex indices, 0-based
    colours: np.ndarray | None  # (n, 3) float64 in [0, 1] (COFF), or None
    notes: list[str]


def read_off(data: bytes) -> OffMesh:
    """An OFF file's vertices and polygons as stored; MeshFormatError where it contradicts
    its header (fewer vertex or face lines than declared, a face naming a vertex that does
    not exist, a vertex line without three numbers)."""
    lines = []
    for raw in data.split(b"\n"):
        line = raw.split(b"#", 1)[0].strip()
        if line:
            lines.append(line)
    if not lines or not re.fullmatch(rb"(ST)?C?N?4?n?OFF", lines[0].split()[0]):
        raise MeshFormatError("not an OFF file (its first word is not OFF, COFF, NOFF or CNOFF)")
    keyword, rest = lines[0].split()[0], lines[0].split()[1:]
    if b"4" in keyword or b"n" in keyword:
        raise MeshFormatError(f"{keyword.decode('ascii', 'replace')} (4D or n-dimensional OFF) is not read; "
                              "convert it to a 3D OFF, OBJ or PLY")
    if not rest:
        if len(lines) < 2:
            raise MeshFormatError("the OFF file has no vertex and face count line")
        rest, lines = lines[1].split(), lines[1:]
    if len(rest) < 2:
        raise MeshFormatError(f"the OFF count line {b' '.join(rest)!r} does not give vertex and face counts")
    nv, nf = _count(rest[0], "vertex"), _count(rest[1], "face")
    body = lines[1:]
    if len(body) < nv + nf:
        raise MeshFormatError(f"the header declares {_plural(nv, 'vertex')} and {_plural(nf, 'face')} but the "
                              f"file holds {len(body)} data line(s): it is cut, or its counts are wrong")
    notes = [f"{len(body) - nv - nf} line(s) after the declared vertices and faces were ignored"] \
        if len(body) > nv + nf else []
    try:
        rows = [line.split() for line in body[:nv]]
        if any(len(r) < 3 for r in rows):
            bad = next(i for i, r in enumerate(rows) if len(r) < 3)
            raise MeshFormatError(f"vertex {bad + 1} ({b' '.join(rows[bad])[:40]!r}) has fewer than 3 numbers")
        vertices = np.array([[float(x) for x in r[:3]] for r in rows], dtype=np.float64).reshape(-1, 3)
        colours = None
        first = 3 + (3 if b"N" in keyword else 0)  # Geomview's order: x y z [nx ny nz] [r g b [a]] [s t]
        if b"C" in keyword and rows and all(len(r) >= first + 3 for r in rows):
            colours, colour_notes = _off_colours(np.array([[float(x) for x in r[first:first + 3]] for r in rows],
                                                          dtype=np.float64))
            notes += colour_notes
        sizes, corners = [], []
        for number, line in enumerate(body[nv:nv + nf], 1):
            words = line.split()
            k = int(words[0])
            if len(words) < k + 1:
                raise MeshFormatError(f"face {number} declares {k} corners but gives {len(words) - 1}")
            if k < 3:
                continue
            sizes.append(k)
            corners.extend(int(w) for w in words[1:k + 1])
    except ValueError as exc:
        if isinstance(exc, MeshFormatError):
            raise
        raise MeshFormatError(f"a vertex or face line holds something that is no number ({exc})") from None
    v = np.array(corners, dtype=np.int64)
    if len(v) and (v.min() < 0 or v.max() >= nv):
        raise MeshFormatError("a face names a vertex that does not exist (truncated file?)")
    return OffMesh(vertices, np.array(sizes, dtype=np.int64), v, colours, notes)
