"""The canonical OBJ + MTL: the only mesh files Blender reads for a non-procedural model.

Blender's OBJ/MTL importer and any Python parser disagree on many spellings (map options,
``mtllib`` lines, a default ``<stem>.mtl``, quotes, ...), so Blender is never handed a
user's OBJ or MTL. Every mesh is parsed here (OBJ) or by trimesh (PLY, GLB/GLTF, OFF, STL:
``meshes/convert.py``) into a :class:`Canon`, and :func:`write` writes it back as

- ``model.obj``: one ``mtllib model.mtl``, ``v x y z`` (shortest round-trip decimal of the
  float64 read; ``v x y z r g b`` for a mesh with vertex colours, sRGB-encoded in [0, 1],
  which Blender's importer turns into a linear colour attribute), ``vt u v``, ``vn x y z``,
  then the faces in file order with ``usemtl mat_NNN`` and ``s 1`` / ``s off`` where they
  change; ``f`` lines carry 1-based ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` corners, and
  triangles only: polygons are split by ``meshes/triangulate.py``, the split that every
  reader of the dataset (verify, the Chamfer check) makes too;
- ``model.mtl``: ``newmtl mat_NNN`` per material used, only the numeric statements
  Blender reads (:data:`VALUES`) and map statements ``map_Kd tex_000.png`` with no options,
  naming texture files that ``textures.TextureStage`` checked and copied beside it.

No name, path or option text of the input reaches these files. The NOCS transform is
computed from the same :class:`Canon` (``meshes/prepare.py``), so it describes exactly what
Blender renders.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .triangulate import triangulate

OBJ_NAME, MTL_NAME = "model.obj", "model.mtl"
# canonical numeric MTL statements: number of values and Blender's fallback for a missing one
VALUES = {"Ka": (3, 0.0), "Kd": (3, 0.8), "Ks": (3, 0.5), "Ke": (3, 0.0), "Kt": (3, 0.0),
          "Ns": (1, 324.0), "Ni": (1, 1.45), "d": (1, 1.0), "illum": (1, 1.0), "Pr": (1, 0.5),
          "Pm": (1, 0.0), "Ps": (1, 0.0), "Pc": (1, 0.0), "Pcr": (1, 0.0), "aniso": (1, 0.0),
          "anisor": (1, 0.0)}
MAPS = ("map_Kd", "map_Ks", "map_Ns", "map_d", "map_refl", "map_Ke", "map_Bump", "map_Pr", "map_Pm",
        "map_Ps")
_CHUNK = 100_000  # rows formatted at once
_FACE = re.compile(rb"[ \t\r]*(?:(?:\d+[ \t\r]+){2,}\d+|(?:\d+/\d+[ \t\r]+){2,}\d+/\d+|"
                   rb"(?:\d+/\d+/\d+[ \t\r]+){2,}\d+/\d+/\d+|(?:\d+//\d+[ \t\r]+){2,}\d+//\d+)[ \t\r]*")


class ObjParseError(ValueError):
    """An OBJ that cannot be read (``prepare`` turns it into a MeshError)."""


@dataclass
class CanonMaterial:
    values: dict[str, tuple[float, ...]] = field(default_factory=dict)  # key of VALUES -> values
    maps: dict[str, str] = field(default_factory=dict)  # key of MAPS -> texture file beside the MTL


@dataclass
class Canon:
    """A polygon mesh as read. Corner arrays are flat, ``sizes`` says how many corners each
    face has; ``vt``/``vn`` are -1 for a face without texture coordinates / normals (all of a
    face's corners have them or none do). ``material`` is -1 for a face without one."""

    vertices: np.ndarray                # (n, 3) float64
    sizes: np.ndarray                   # (F,) int64, each >= 3
    v: np.ndarray                       # (C,) int64, 0-based
    uvs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    vt: np.ndarray | None = None        # (C,) int64 or None: no texture coordinates at all
    vn: np.ndarray | None = None
    material: np.ndarray | None = None  # (F,) int64 or None: no materials at all
    smooth: np.ndarray | None = None    # (F,) bool or None: all flat (no ``s`` statement)
    materials: list[CanonMaterial] = field(default_factory=list)
    colours: np.ndarray | None = None   # (n, 3) float64 vertex colours, sRGB-encoded in [0, 1], or None

    def triangles(self) -> np.ndarray:
        """(T, 3) vertex indices of the triangles every reader uses (``meshes/triangulate.py``)."""
        corners, _ = triangulate(self.vertices, self.sizes, self.v)
        return self.v[corners]

    def triangulated(self) -> Canon:
        """This mesh with every polygon split into the triangles of :meth:`triangles`, each
        corner keeping its texture coordinate and normal, each triangle its face's material
        and smoothing."""
        if not len(self.sizes) or (self.sizes == 3).all():
            return self
        corners, face = triangulate(self.vertices, self.sizes, self.v)
        flat = corners.ravel()
        return replace(self, sizes=np.full(len(corners), 3, np.int64), v=self.v[flat],
                       vt=None if self.vt is None else self.vt[flat],
                       vn=None if self.vn is None else self.vn[flat],
                       material=None if self.material is None else self.material[face],
                       smooth=None if self.smooth is None else self.smooth[face])


#: The most materials a canonical mesh keeps: Blender's import and the peel's per-material node
#: trees grow faster than linearly with their number (docs/failures.md, "Materials").
MAX_MATERIALS = 256


def _material_key(m: CanonMaterial) -> tuple:
    return tuple(sorted(m.values.items())), tuple(sorted(m.maps.items()))


def merge_materials(canon: Canon, cap: int = MAX_MATERIALS) -> list[str]:
    """Merge materials that render the same (equal values and maps, an undefined one being
    the empty default), then keep at most ``cap``: the most used by faces; faces of the rest
    get the default material. Changes ``canon`` in place; returns the notes to record."""
    if canon.material is None or not canon.materials:
        return []
    keys: dict[tuple, int] = {}
    first = np.array([keys.setdefault(_material_key(m), len(keys)) for m in canon.materials], dtype=np.int64)
    kept = [canon.materials[i] for i in np.unique(first, return_index=True)[1]]
    material = np.where(canon.material >= 0, first[np.maximum(canon.material, 0)], -1)
    notes = []
    if len(kept) > cap:
        used = np.bincount(material[material >= 0], minlength=len(kept))
        order = np.argsort(-used, kind="stable")[:cap - 1]          # one slot left for the default
        remap = np.full(len(kept), cap - 1, np.int64)
        remap[np.sort(order)] = np.arange(cap - 1)
        notes.append(f"{len(kept)} distinct materials, over the cap of {cap}: the {len(kept) - cap + 1} "
                     f"used by the fewest faces ({int(used[remap == cap - 1].sum())} faces) render in the "
                     "default grey")
        kept = [kept[i] for i in np.sort(order)] + [CanonMaterial()]
        material = np.where(material >= 0, remap[np.maximum(material, 0)], -1)
    canon.materials, canon.material = kept, material
    return notes


# ------------------------------------------------------------------------------------ parsing


@dataclass
class ParsedObj:
    canon: Canon
    mtllibs: list[bytes]          # the text of each ``mtllib`` line, in order, without repeats
    material_names: list[bytes]   # ``usemtl`` names in order of first use (Canon.material indexes)
    skipped_faces: int = 0
    first_skipped: int = 0        # line number of the first face that could not be read

    @property
    def notes(self) -> list[str]:
        """Warnings about what was read differently from the file's text."""
        if not self.skipped_faces:
            return []
        return [f"{self.skipped_faces} face line(s) could not be read and were skipped (the first on "
                f"line {self.first_skipped}: an index that is no integer)"]


def _shown(words: list[bytes]) -> str:
    return b" ".join(words)[:60].decode("utf-8", "backslashreplace")


def _vector(parts: list[bytes], n: int, line: int, what: str, least: int | None = None) -> list[float]:
    """The first ``n`` numbers after a statement's keyword; ObjParseError where fewer than
    ``least`` (default ``n``) are given or one is no number. Missing optional ones are 0."""
    given = parts[1:n + 1]
    if len(given) < (n if least is None else least):
        raise ObjParseError(f"line {line}: {what} {_shown(parts[1:])!r} has {len(given)} "
                            f"number(s), not {n}: the file is cut or not an OBJ")
    try:
        values = [float(t) for t in given]
    except ValueError:
        raise ObjParseError(f"line {line}: {what} {_shown(parts[1:])!r} is not numbers") from None
    return values + [0.0] * (n - len(values))


def _text(data: bytes) -> bytes:
    """The OBJ's bytes in an ASCII-compatible encoding: UTF-16 with a byte-order mark is
    decoded (some exporters write it); anything else is read as it is."""
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        try:
            return data.decode("utf-16").encode("utf-8")
        except UnicodeDecodeError:
            raise ObjParseError("the file starts as UTF-16 but does not decode as UTF-16") from None
    return data[3:] if data[:3] == b"\xef\xbb\xbf" else data


def parse_obj(data: bytes) -> ParsedObj:
    """Read the statements Blender renders from: v, vt, vn, f, usemtl, s, mtllib.

    Lines split at ``\\n`` only (``\\r`` is whitespace); ``\\`` at a line's end continues
    it. Negative indices count back from the elements read so far. A face with a token that
    is no index is skipped and counted; a face naming a vertex that does not exist raises
    (a truncated file); a texture coordinate or normal index that does not exist removes
    texture coordinates (normals) from that face. Points, lines, curves, groups and objects
    are ignored (the worker imports one object). A ``v`` or ``vn`` line with fewer than three
    numbers raises (a ``vt`` needs one).
    """
    data = _text(data)
    if b"\\\n" in data or b"\\\r\n" in data:
        data = data.replace(b"\\\r\n", b"   ").replace(b"\\\n", b"  ")
    lines = data.split(b"\n")
    return _parse_fast(lines) or _parse_lines(lines)


def _numbers(chunks: list[bytes], dtype, per_row: tuple[int, ...]) -> np.ndarray | None:
    """The rows of whitespace-separated numbers in ``chunks`` as an (n, k) array, k the first
    of ``per_row`` that every row has; None where the text is anything else."""
    if not chunks:
        return None
    k = len(chunks[0].split())
    if k not in per_row or any(len(c.split()) != k for c in chunks):
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.fromstring(b" ".join(chunks), dtype=dtype, sep=" ")
    except ValueError:  # numpy 2 raises where numpy 1 warned: not plain numbers
        return None
    return values.reshape(len(chunks), k) if values.size == k * len(chunks) else None


def _parse_fast(lines: list[bytes]) -> ParsedObj | None:
    """:func:`parse_obj` with numpy for files of plain ``v``/``vt``/``vn``/``f`` lines (every face
    with one corner format, positive indices); None where anything is unusual."""
    v, vt, vn, f, other = [], [], [], [], []
    for raw in lines:
        head = raw[:3]
        if head[:2] == b"v ":
            v.append(raw[2:])
        elif head[:2] == b"f ":
            f.append(raw[2:])
        elif head == b"vt ":
            vt.append(raw[3:])
        elif head == b"vn ":
            vn.append(raw[3:])
        elif raw.strip() and not raw.startswith(b"#"):
            other.append((len(f), raw))
    if not f or not v:
        return None
    joined = b" ".join(f)
    if b"-" in joined or b"#" in joined:
        return None
    # one corner format per face: v, v/vt, v/vt/vn or v//vn (0, 1, 2 slashes, 2 with one "//")
    if not all(_FACE.fullmatch(x) for x in f):
        return None
    sizes = np.array([len(x.split()) for x in f], dtype=np.int64)
    spc = np.array([x.count(b"/") for x in f], dtype=np.int64) // sizes
    has_double = np.array([b"//" in x for x in f], dtype=bool)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        numbers = np.fromstring(joined.replace(b"//", b" ").replace(b"/", b" "), dtype=np.int64, sep=" ")
    k_face = np.where(has_double, 2, spc + 1)  # numbers per corner
    k = np.repeat(k_face, sizes)
    if numbers.size != int(k.sum()) or (numbers <= 0).any():
        return None
    numbers -= 1
    offset = np.cumsum(k) - k
    cv = numbers[offset]
    with_t = np.repeat((spc >= 1) & ~has_double, sizes)
    with_n = np.repeat((spc == 2), sizes)
    ct = np.where(with_t, numbers[np.minimum(offset + 1, len(numbers) - 1)], -1)
    cn = np.where(with_n, numbers[offset + k - 1], -1)
    vertices = _numbers(v, np.float64, (3, 4, 6, 7))
    uvs = _numbers(vt, np.float64, (2, 3, 1)) if vt else np.zeros((0, 2))
    normals = _numbers(vn, np.float64, (3,)) if vn else np.zeros((0, 3))
    if vertices is None or uvs is None or normals is None:
        return None
    mtllibs: list[bytes] = []
    names: dict[bytes, int] = {}
    nf = len(f)
    material = np.full(nf, -1, np.int64)
    smooth = np.zeros(nf, dtype=bool)
    for at, raw in other:
        parts = raw.split()
        key = parts[0]
        if key in (b"v", b"vt", b"vn", b"f"):  # spelled with other whitespace: the general parser
            return None
        if key == b"usemtl":
            material[at:] = names.setdefault(raw.strip()[6:].strip(), len(names))
        elif key == b"s":
            smooth[at:] = len(parts) > 1 and parts[1].lower() not in (b"0", b"off")
        elif key == b"mtllib":
            name = raw.strip()[6:].strip()
            if name and name not in mtllibs:
                mtllibs.append(name)
    if cv.max() >= len(vertices):
        raise ObjParseError("faces name missing vertices (truncated file?)")
    canon = Canon(vertices[:, :3].copy(), sizes, cv, uvs=uvs[:, :2] if uvs.shape[1] >= 2 else
                  np.concatenate([uvs, np.zeros((len(uvs), 1))], axis=1), normals=normals)
    if vertices.shape[1] >= 6:  # v x y z r g b [a]
        canon.colours = _colours(vertices[:, 3:6])
    canon.vt = _per_face(ct, len(uvs), sizes) if with_t.any() else None
    canon.vn = _per_face(cn, len(normals), sizes) if with_n.any() else None
    if names:
        canon.material = material
    if smooth.any():
        canon.smooth = smooth
    return ParsedObj(canon, mtllibs, list(names))


def _parse_lines(lines: list[bytes]) -> ParsedObj:
    vs: list[list[float]] = []
    vts: list[list[float]] = []
    vns: list[list[float]] = []
    sizes: list[int] = []
    cv: list[int] = []
    ct: list[int] = []
    cn: list[int] = []
    fmat: list[int] = []
    fsmooth: list[bool] = []
    mtllibs: list[bytes] = []
    names: dict[bytes, int] = {}
    colours: dict[int, list[float]] = {}
    mat, smooth, skipped, first_skipped = -1, False, 0, 0
    for number, raw in enumerate(lines, 1):
        parts = raw.split()
        if not parts:
            continue
        key = parts[0]
        if key == b"v":
            vs.append(_vector(parts, 3, number, "vertex"))
            if len(parts) >= 7:
                try:
                    colours[len(vs) - 1] = [float(x) for x in parts[4:7]]
                except ValueError:
                    pass
        elif key == b"vt":
            vts.append(_vector(parts, 2, number, "texture coordinate", least=1))
        elif key == b"vn":
            vns.append(_vector(parts, 3, number, "normal"))
        elif key == b"f":
            nv, nt, nn = len(vs), len(vts), len(vns)
            corners = []
            try:
                for token in parts[1:]:
                    if token.startswith(b"#"):
                        break
                    bits = token.split(b"/")
                    i = int(bits[0])
                    t = int(bits[1]) if len(bits) > 1 and bits[1] else 0
                    n = int(bits[2]) if len(bits) > 2 and bits[2] else 0
                    if i == 0 or len(bits) > 3:
                        raise ValueError
                    corners.append((i - 1 if i > 0 else nv + i,
                                    -1 if t == 0 else (t - 1 if t > 0 else nt + t),
                                    -1 if n == 0 else (n - 1 if n > 0 else nn + n)))
            except ValueError:
                skipped += 1
                first_skipped = first_skipped or number
                continue
            if len(corners) < 3:
                continue
            sizes.append(len(corners))
            for i, t, n in corners:
                cv.append(i)
                ct.append(t)
                cn.append(n)
            fmat.append(mat)
            fsmooth.append(smooth)
        elif key == b"usemtl":
            name = raw.strip()[6:].strip()
            mat = names.setdefault(name, len(names))
        elif key == b"s":
            smooth = len(parts) > 1 and parts[1].lower() not in (b"0", b"off")
        elif key == b"mtllib":
            name = raw.strip()[6:].strip()
            if name and name not in mtllibs:
                mtllibs.append(name)
    vertices = np.array(vs, dtype=np.float64).reshape(-1, 3)
    size_arr = np.array(sizes, dtype=np.int64)
    v = np.array(cv, dtype=np.int64)
    if len(v) and (v.min() < 0 or v.max() >= len(vertices)):
        raise ObjParseError("faces name missing vertices (truncated file?)")
    canon = Canon(vertices, size_arr, v, uvs=np.array(vts, dtype=np.float64).reshape(-1, 2),
                  normals=np.array(vns, dtype=np.float64).reshape(-1, 3))
    canon.vt = _per_face(np.array(ct, dtype=np.int64), len(vts), size_arr)
    canon.vn = _per_face(np.array(cn, dtype=np.int64), len(vns), size_arr)
    if colours:
        table = np.ones((len(vertices), 3))  # a vertex without a colour is white, as in Blender
        index = np.fromiter(colours, dtype=np.int64)
        table[index] = np.array(list(colours.values()), dtype=np.float64)
        canon.colours = _colours(table)
    if names:
        canon.material = np.array(fmat, dtype=np.int64)
    if any(fsmooth):
        canon.smooth = np.array(fsmooth, dtype=bool)
    return ParsedObj(canon, mtllibs, list(names), skipped, first_skipped)


def _colours(values: np.ndarray) -> np.ndarray:
    """Vertex colours as read, clipped to [0, 1] (non-finite values: white)."""
    values = np.where(np.isfinite(values), values, 1.0)
    return np.clip(values, 0.0, 1.0).astype(np.float64)


def _per_face(index: np.ndarray, count: int, sizes: np.ndarray) -> np.ndarray | None:
    """Corner indices with every corner of a face set to -1 where any of its corners is invalid."""
    if not len(index):
        return None
    bad = (index < 0) | (index >= count)
    if bad.all():
        return None
    face = np.repeat(np.arange(len(sizes)), sizes)
    bad_face = np.zeros(len(sizes), dtype=bool)
    np.logical_or.at(bad_face, face, bad)
    out = index.copy()
    out[bad_face[face]] = -1
    return out


# ------------------------------------------------------------------------------------ writing


def _rows(f, fmt: str, array: np.ndarray) -> None:
    """Write each row of ``array`` with ``fmt`` (one %-operation per chunk: fast for millions)."""
    for start in range(0, len(array), _CHUNK):
        part = array[start:start + _CHUNK]
        f.write((fmt * len(part)) % tuple(part.ravel().tolist()))


def _number(value: float) -> str:
    return repr(float(value))


def write(canon: Canon, out: Path) -> Path:
    """Write ``out/model.obj`` and ``out/model.mtl`` (the mesh triangulated); returns the OBJ's path."""
    out.mkdir(parents=True, exist_ok=True)
    canon = canon.triangulated()
    nf = len(canon.sizes)
    material = canon.material if canon.material is not None else np.full(nf, -1, np.int64)
    materials = list(canon.materials)
    seen = np.maximum.accumulate(material) >= 0 if nf else np.zeros(0, bool)
    if ((material < 0) & seen).any():  # a face without material after one with: OBJ cannot say
        material = np.where(material < 0, len(materials), material)  # so it gets an empty one
        materials.append(CanonMaterial())
    with open(out / MTL_NAME, "w", encoding="ascii") as f:
        f.write("# canonical MTL written by shapenetcoco\n")
        for i, m in enumerate(materials):
            f.write(f"\nnewmtl mat_{i:03d}\n")
            for key in VALUES:
                if key in m.values:
                    values = m.values[key]
                    text = str(int(values[0])) if key == "illum" else " ".join(map(_number, values))
                    f.write(f"{key} {text}\n")
            for key in MAPS:
                if key in m.maps:
                    f.write(f"{key} {m.maps[key]}\n")
    with open(out / OBJ_NAME, "w", encoding="ascii") as f:
        f.write(f"# canonical OBJ written by shapenetcoco\nmtllib {MTL_NAME}\n")
        if canon.colours is not None and len(canon.colours) == len(canon.vertices):
            _rows(f, "v %r %r %r %r %r %r\n", np.concatenate([canon.vertices, canon.colours], axis=1)
                  .astype(np.float64))
        else:
            _rows(f, "v %r %r %r\n", canon.vertices.astype(np.float64))
        _rows(f, "vt %r %r\n", canon.uvs.astype(np.float64))
        _rows(f, "vn %r %r %r\n", canon.normals.astype(np.float64))
        _write_faces(f, canon, material)
    return out / OBJ_NAME


def _write_faces(f, canon: Canon, material: np.ndarray) -> None:
    sizes = canon.sizes
    nf = len(sizes)
    if not nf:
        return
    starts = np.cumsum(sizes) - sizes
    has_t = canon.vt[starts] >= 0 if canon.vt is not None else np.zeros(nf, bool)
    has_n = canon.vn[starts] >= 0 if canon.vn is not None else np.zeros(nf, bool)
    smooth = canon.smooth if canon.smooth is not None else np.zeros(nf, bool)
    keys = np.stack([material, smooth.astype(np.int64), sizes, has_t, has_n], axis=1)
    breaks = np.flatnonzero((keys[1:] != keys[:-1]).any(axis=1)) + 1
    bounds = np.concatenate([[0], breaks, [nf]])
    current_mat, current_smooth = -1, False
    for a, b in zip(bounds[:-1], bounds[1:]):
        mat, sm, size, t, n = (int(x) for x in keys[a])
        if mat != current_mat:
            f.write(f"usemtl mat_{mat:03d}\n")
            current_mat = mat
        if bool(sm) != current_smooth:
            f.write("s 1\n" if sm else "s off\n")
            current_smooth = bool(sm)
        corners = slice(starts[a], starts[a] + (b - a) * size)
        columns = [canon.v[corners] + 1]
        if t:
            columns.append(canon.vt[corners] + 1)
        if n:
            columns.append(canon.vn[corners] + 1)
        corner = {(0, 0): "%d", (1, 0): "%d/%d", (0, 1): "%d//%d", (1, 1): "%d/%d/%d"}[(t, n)]
        table = np.stack(columns, axis=1).reshape(b - a, -1)
        _rows(f, "f " + " ".join([corner] * size) + "\n", table)
