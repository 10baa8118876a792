"""PLY, GLB/GLTF, OFF and STL read into a canonical mesh (``canonical.Canon``): OFF by
``meshes/headers.py``, the others with trimesh after their headers are checked (a PLY's
counts, ``headers.check_ply``; a glTF's version, required extensions, material indices and
buffer, view and accessor ranges, ``_Gltf._check``), so that a file contradicting itself is
refused with what it declares and what it holds. trimesh's log lines become notes.

trimesh reads the geometry (``process=False``: vertices and faces as stored; a scene's
node transforms applied), texture coordinates and the normals a file stores. It never
reads a texture and never opens a file on its own: every file it asks for (a GLTF's
``.bin`` buffers) goes through :class:`SafeResolver` (inside the model folder, regular,
size-limited), and the textures are read here and checked by ``textures.TextureStage``
like an MTL's:

- GLB/GLTF: before trimesh sees the JSON, its images and textures are removed and each
  material is replaced by a tagged one carrying only its base colour factor. Per glTF
  material the base colour image (``baseColorTexture``, or the ``EXT_texture_webp``
  source) is checked and becomes ``map_Kd``, multiplied by the base colour factor (in
  linear light, into a PNG copy) where the factor is not white; without an image the
  factor is ``Kd``. The factor's alpha becomes ``d`` for ``alphaMode`` BLEND;
  ``metallicFactor`` and ``roughnessFactor`` (glTF defaults 1) become ``Pm`` and ``Pr``,
  which Blender's importer puts on the Principled BSDF as they are. Not carried: the
  metallic-roughness, normal, occlusion and emissive textures, a texture's alpha
  channel, ``alphaMode`` MASK's cut-out (the surface is opaque), KHR extensions.
- PLY: the ``TextureFile`` named in the header (checked like an MTL map) becomes the
  ``map_Kd`` of one material; Ka/Kd/Ks 0.4 and Ns 1, as trimesh's OBJ export writes it.
- Vertex colours are carried (``Canon.colours``, sRGB-encoded as an OBJ's ``v x y z r g
  b``): PLY and OFF colours as stored (8-bit values that viewers show as sRGB), glTF's
  ``COLOR_0`` converted from linear, as the glTF spec defines it. A PLY's colours are read
  from its body (``headers.ply_colours``: out of range clipped, NaN white, each a note). The worker multiplies
  them with the material's base colour (and texture), as glTF does. A part without
  colours in a mesh with some is white. Face colours are not carried.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import trimesh
from trimesh.resolvers import Resolver

from ..dataset.jsonfile import parse_json
from ..geometry.colour import linear_to_srgb
from .canonical import Canon, CanonMaterial
from .headers import MeshFormatError, check_ply, declared, ply_colours, read_off
from .textures import Rejected, TextureStage, read_contained, tint

MAX_MESH_BYTES = 2 << 30
_GLTF1 = "it is glTF 1.0; only glTF 2.0 is read: convert it (e.g. with gltf-pipeline or Blender)"
_GEOMETRY_EXTENSIONS = {"KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_mesh_quantization"}
_COMPONENT = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}  # accessor componentType -> bytes
_TYPE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_TAG = "__shapenetcoco_material_"
_GLB_MAGIC, _JSON_CHUNK = 0x46546C67, 0x4E4F534A
_SIMPLE = {"Ka": (0.4, 0.4, 0.4), "Ks": (0.4, 0.4, 0.4)}


class SafeResolver(Resolver):
    """Files a mesh refers to, relative to its folder, under ``textures.open_contained``'s rules."""

    def __init__(self, base: str | Path, root: str):
        self.base, self.root = str(base), root

    def get(self, key: str) -> bytes:
        text = unquote(str(key))
        if not text or "\0" in text or os.path.isabs(text) or "://" in text:
            raise Rejected(f"file {key!r} is not a relative path inside the model folder")
        try:
            return read_contained(os.path.normpath(os.path.join(self.base, text)), self.root, MAX_MESH_BYTES)
        except Rejected as exc:
            raise Rejected(f"file {key!r} {exc}") from None

    def write(self, name: str, data) -> None:
        raise Rejected("a mesh may not write files")

    def namespaced(self, namespace: str) -> SafeResolver:
        return SafeResolver(os.path.join(self.base, namespace), self.root)

    def keys(self):
        return iter(())


def _number_list(value, count: int, default: list[float]) -> list[float]:
    try:
        values = [float(v) for v in value][:count]
    except (TypeError, ValueError):
        return default
    return values if len(values) == count and all(abs(v) < 3e38 for v in values) else default


class _Gltf:
    """The JSON of a GLB/GLTF and access to its buffers and images."""

    def __init__(self, data: bytes, suffix: str, resolver: SafeResolver):
        self.resolver = resolver
        self.bin = b""
        self.rest = b""
        if suffix == ".glb":
            if len(data) < 20:
                raise MeshFormatError("not a GLB file (shorter than its 20-byte header)")
            magic, version, _, length, kind = struct.unpack_from("<5I", data, 0)
            if magic == _GLB_MAGIC and version == 1:
                raise MeshFormatError(_GLTF1)
            if magic != _GLB_MAGIC or kind != _JSON_CHUNK:
                raise MeshFormatError("not a GLB file (bad header)")
            self.header = parse_json(data[20:20 + length], "the GLB's JSON chunk", MeshFormatError, expect=dict)
            self.rest = data[20 + length:]
            if len(self.rest) >= 8:
                size = struct.unpack_from("<I", self.rest, 0)[0]
                self.bin = self.rest[8:8 + size]
        else:
            self.header = parse_json(data, "the glTF file", MeshFormatError, expect=dict)
        self._buffers: dict[int, bytes] = {}
        try:
            self._check()
        except (AttributeError, LookupError, TypeError, ValueError) as exc:
            if isinstance(exc, MeshFormatError):
                raise
            raise MeshFormatError(f"its glTF JSON does not follow the glTF 2.0 schema ({type(exc).__name__}: "
                                  f"{exc})") from None

    def _check(self) -> None:
        """Refuse what trimesh would misread or fail on without saying why: glTF 1, geometry
        in an extension that is not read, a material index or a data range that does not exist."""
        version = str((self.header.get("asset") or {}).get("version", "2.0"))
        if not version.startswith("2"):
            raise MeshFormatError(_GLTF1)
        required = [str(x) for x in self.header.get("extensionsRequired", []) or []]
        unread = [x for x in required if x in _GEOMETRY_EXTENSIONS]
        if unread:
            raise MeshFormatError(f"its geometry is stored with {', '.join(unread)}, which is not read: "
                                  "decompress it first (e.g. gltf-transform copy --no-draco)")
        materials = len(self._list("materials"))
        for m, mesh in enumerate(self._list("meshes")):
            for p, primitive in enumerate(mesh.get("primitives", [])):
                index = primitive.get("material")
                if index is not None and not (isinstance(index, int) and 0 <= index < materials):
                    raise MeshFormatError(f"primitive {p} of mesh {m} names material {index!r}, but the file "
                                          f"has {materials} material(s)")
        for i, entry in enumerate(self._list("buffers")):
            declared, held = int(entry.get("byteLength", 0)), len(self.buffer(i))
            if held < declared:
                raise MeshFormatError(f"buffer {i} holds {held} bytes but declares {declared} (a cut file or "
                                      "a short data: URI)")
        views = self._list("bufferViews")
        buffers = len(self._list("buffers"))
        for i, view in enumerate(views):
            buffer = int(view.get("buffer", 0))
            if not 0 <= buffer < buffers:  # a negative index would wrap around in Python
                raise MeshFormatError(f"bufferView {i} names buffer {buffer}, but the file has {buffers}")
            end = int(view.get("byteOffset", 0)) + int(view["byteLength"])
            if end > len(self.buffer(buffer)):
                raise MeshFormatError(f"bufferView {i} reaches byte {end} of buffer {buffer}, which holds "
                                      f"{len(self.buffer(buffer))}")
        for i, accessor in enumerate(self._list("accessors")):
            if "bufferView" not in accessor:
                continue
            if not 0 <= int(accessor["bufferView"]) < len(views):
                raise MeshFormatError(f"accessor {i} names bufferView {accessor['bufferView']}, but the file has "
                                      f"{len(views)}")
            view = views[int(accessor["bufferView"])]
            item = _COMPONENT.get(int(accessor["componentType"]), 4) * _TYPE.get(str(accessor["type"]), 1)
            count = int(accessor["count"])
            stride = int(view.get("byteStride", 0)) or item
            end = int(accessor.get("byteOffset", 0)) + (count - 1) * stride + item if count else 0
            if end > int(view["byteLength"]):
                raise MeshFormatError(f"accessor {i} ({count} x {accessor['type']}) reaches byte {end} of "
                                      f"bufferView {accessor['bufferView']}, which holds {view['byteLength']}")

    def _list(self, key: str) -> list:
        value = self.header.get(key, [])
        return value if isinstance(value, list) else []

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            entry = self._list("buffers")[index]
            uri = entry.get("uri")
            self._buffers[index] = self.bin if uri is None else self.uri_bytes(uri)
        return self._buffers[index]

    def uri_bytes(self, uri: str) -> bytes:
        if uri.startswith("data:"):
            if "base64," not in uri:
                raise MeshFormatError(f"a data: URI ({uri[:40]!r}) is not base64")
            try:
                return base64.b64decode(uri.split("base64,", 1)[1], validate=False)
            except ValueError:
                raise MeshFormatError(f"a data: URI ({uri[:40]!r}) is not valid base64") from None
        return self.resolver.get(uri)

    def image(self, index: int) -> tuple[str, bytes]:
        """(label, bytes) of image ``index``; Rejected where it cannot be read."""
        img = self._list("images")[index]
        uri = str(img.get("uri", ""))
        label = str(img.get("name") or (uri if uri and not uri.startswith("data:") else f"image {index}"))
        if "uri" in img:
            return label, self.uri_bytes(uri)
        view = self._list("bufferViews")[int(img["bufferView"])]
        start = int(view.get("byteOffset", 0))
        return label, self.buffer(int(view.get("buffer", 0)))[start:start + int(view["byteLength"])]

    def base_colour_image(self, material: dict) -> int | None:
        pbr = material.get("pbrMetallicRoughness") or {}
        ref = pbr.get("baseColorTexture")
        if not isinstance(ref, dict) or "index" not in ref:
            return None
        texture = self._list("textures")[int(ref["index"])]
        source = ((texture.get("extensions") or {}).get("EXT_texture_webp") or {}).get("source")
        source = texture.get("source") if source is None else source
        return None if source is None else int(source)

    def stripped(self, suffix: str) -> bytes:
        """The file again with no images or textures and tagged materials (for trimesh)."""
        header = {k: v for k, v in self.header.items() if k not in ("images", "textures", "samplers")}
        header["materials"] = [
            {"name": f"{_TAG}{i}", "pbrMetallicRoughness": {"baseColorFactor": _number_list(
                ((m.get("pbrMetallicRoughness") or {}) if isinstance(m, dict) else {}).get("baseColorFactor",
                                                                                         [1, 1, 1, 1]),
                4, [1.0, 1.0, 1.0, 1.0])}}
            for i, m in enumerate(self._list("materials"))]
        text = json.dumps(header).encode()
        if suffix != ".glb":
            return text
        text += b" " * (-len(text) % 4)
        return struct.pack("<5I", _GLB_MAGIC, 2, 20 + len(text) + len(self.rest), len(text), _JSON_CHUNK) \
            + text + self.rest


def _gltf_materials(gltf: _Gltf, path: Path, stage: TextureStage) -> list[CanonMaterial]:
    out = []
    for i, material in enumerate(gltf._list("materials")):
        material = material if isinstance(material, dict) else {}
        pbr = material.get("pbrMetallicRoughness") or {}
        factor = _number_list(pbr.get("baseColorFactor", [1, 1, 1, 1]), 4, [1.0, 1.0, 1.0, 1.0])
        canon = CanonMaterial(values=dict(_SIMPLE, Kd=tuple(factor[:3])))
        rough = _number_list([pbr.get("roughnessFactor", 1.0)], 1, [1.0])[0]
        metal = _number_list([pbr.get("metallicFactor", 1.0)], 1, [1.0])[0]
        canon.values["Pr"] = (float(np.clip(rough, 0.0, 1.0)),)  # Blender reads Pr/Pm as they are
        canon.values["Pm"] = (float(np.clip(metal, 0.0, 1.0)),)
        if material.get("alphaMode") == "BLEND" and factor[3] < 1:
            canon.values["d"] = (max(0.0, factor[3]),)
        where = f"material {material.get('name') or i!r} of {path.name}"
        try:
            image = gltf.base_colour_image(material)
            if image is not None:
                label, blob = gltf.image(image)
                staged = stage.from_bytes(label, blob, where)
                if staged and any(abs(f - 1.0) > 1e-6 for f in factor[:3]):
                    # Blender's OBJ import ignores Kd beside map_Kd: the product goes into the copy
                    staged = tint(stage, staged, factor[:3]) or staged
                if staged:
                    canon.maps["map_Kd"] = staged
        except Rejected as exc:
            stage.warn(f"texture of {where}: {exc}; dropped, the material keeps its plain colour: copy the "
                       "image into the model folder")
        except (AttributeError, LookupError, TypeError, ValueError) as exc:
            stage.warn(f"texture of {where} is not readable ({type(exc).__name__}: {exc}); dropped, the "
                       "material keeps its plain colour")
        out.append(canon)
    return out


def _ply_texture(data: bytes, path: Path, stage: TextureStage) -> str | None:
    head = data[:1 << 16].split(b"end_header", 1)[0]
    for line in head.split(b"\n"):
        index = line.lower().find(b"texturefile")
        if index >= 0:
            name = os.fsdecode(line[index + 11:].strip())
            where = f"TextureFile of {path.name}"
            if not name or "\0" in name or os.path.isabs(name):
                stage.warn(f"texture {name!r} ({where}) is not a relative path inside the model folder; "
                           "dropped, the mesh renders in the default grey")
                return None
            return stage.from_file(name, os.path.normpath(os.path.join(path.parent, name)), where)
    return None


def _vertex_colours(g, linear: bool) -> np.ndarray | None:
    """(n, 3) float64 sRGB-encoded vertex colours of a trimesh part, or None."""
    raw = None
    attributes = getattr(g.visual, "vertex_attributes", None)
    if attributes is not None and "color" in attributes:  # glTF COLOR_0 beside a texture
        raw = np.asarray(attributes["color"])
    elif isinstance(g.visual, trimesh.visual.ColorVisuals) and g.visual.kind == "vertex":
        raw = np.asarray(g.visual.vertex_colors)
    if raw is None or raw.ndim != 2 or raw.shape[1] < 3 or len(raw) != len(g.vertices):
        return None
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype, 1.0)
    values = np.clip(np.nan_to_num(raw[:, :3].astype(np.float64) / scale, nan=1.0), 0.0, 1.0)
    return linear_to_srgb(values).astype(np.float64) if linear else values


class _Collect(logging.Handler):
    """trimesh's log records while one file loads (they would print to stderr unasked)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage().strip()
        if text and text not in self.lines and "unable to convert colors" not in text:
            self.lines.append(text)


def _placed(loaded) -> list[tuple[trimesh.Trimesh, trimesh.Trimesh]]:
    """(placed, source) per mesh instance of a loaded file: ``placed`` a copy moved by its scene
    node's transform (as ``Scene.dump`` makes it), ``source`` the geometry as loaded, which
    still holds its vertex attributes (a copy of a textured part drops glTF's ``COLOR_0``)."""
    if not isinstance(loaded, trimesh.Scene):
        return [(loaded, loaded)] if isinstance(loaded, trimesh.Trimesh) else []
    out = []
    for node in loaded.graph.nodes_geometry:
        transform, name = loaded.graph[node]
        source = loaded.geometry.get(name)
        if isinstance(source, trimesh.Trimesh):
            placed = source.copy()
            placed.apply_transform(transform)
            out.append((placed, source))
    return out


def _trimesh_load(data: bytes, suffix: str, resolver: SafeResolver, options: dict):
    """trimesh.load of ``data`` with its log records kept as notes instead of printed."""
    log = logging.getLogger("trimesh")
    handler, propagate = _Collect(), log.propagate
    log.addHandler(handler)
    log.propagate = False
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=suffix[1:], resolver=resolver, process=False, **options)
    finally:
        log.removeHandler(handler)
        log.propagate = propagate
    return loaded, [f"the mesh reader says: {line}" for line in handler.lines[:5]]


def _off_canon(data: bytes) -> tuple[Canon, list[str]]:
    off = read_off(data)
    canon = Canon(off.vertices, off.sizes, off.v)
    canon.colours = off.colours
    return canon, off.notes


def load(path: Path, data: bytes, stage: TextureStage | None, *, root: Path | str | None = None
         ) -> tuple[Canon, list[str]]:
    """The canonical mesh of a PLY, GLB/GLTF, OFF or STL file whose bytes are ``data``, and
    notes on what was repaired or ignored. With ``stage`` None the geometry alone is read (no
    material or texture: verify's use); ``root`` bounds the files a glTF may name (default:
    the stage's root, else the mesh's folder). MeshFormatError where the file contradicts
    its header (``meshes/headers.py``)."""
    suffix = path.suffix.lower()
    if suffix == ".off":
        return _off_canon(data)
    root = str(stage.root if stage is not None else os.path.realpath(root or path.parent))
    resolver = SafeResolver(path.parent, root)
    materials: list[CanonMaterial] = []
    options = {}
    notes: list[str] = []
    colours = None
    if suffix in (".glb", ".gltf"):
        gltf = _Gltf(data, suffix, resolver)
        materials = _gltf_materials(gltf, path, stage) if stage is not None else []
        data = gltf.stripped(suffix)
    elif suffix == ".ply":
        header, notes = check_ply(data)
        colours, colour_notes = ply_colours(header, data)
        notes += colour_notes
        texture = _ply_texture(data, path, stage) if stage is not None else None
        if texture:
            materials = [CanonMaterial(values=dict(_SIMPLE, Kd=(0.4, 0.4, 0.4), Ns=(1.0,)),
                                       maps={"map_Kd": texture})]
        options["skip_materials"] = True
    try:
        loaded, said = _trimesh_load(data, suffix, resolver, options)
    except ValueError as exc:
        if suffix == ".ply" and "unexpected length" in str(exc):
            raise MeshFormatError(f"the header declares {declared(header)}, but the body's length does not "
                                  "match them: it is cut, or its counts are wrong") from None
        raise
    notes += said
    parts = [(g, source) for g, source in _placed(loaded) if len(g.faces)]
    vertices, faces, uvs, normals, face_uv, face_vn, face_mat, part_colours = [], [], [], [], [], [], [], []
    nv = nt = nn = 0
    for g, source in parts:
        v = np.asarray(g.vertices, dtype=np.float64)
        f = np.asarray(g.faces, dtype=np.int64)
        uv = getattr(g.visual, "uv", None)
        has_uv = uv is not None and len(uv) == len(v)
        vn = g._cache.cache.get("vertex_normals")  # only normals the file stored (as trimesh's OBJ export)
        has_vn = vn is not None and len(vn) == len(v)
        material = getattr(g.visual, "material", None)
        name = str(getattr(material, "name", "") or "")
        index = int(name[len(_TAG):]) if name.startswith(_TAG) and name[len(_TAG):].isdigit() else -1
        if suffix == ".ply" and materials:
            index = 0
        vertices.append(v)
        part_colours.append(_vertex_colours(source, linear=suffix in (".glb", ".gltf")))
        faces.append(f + nv)
        face_uv.append(f + nt if has_uv else np.full(f.shape, -1, np.int64))
        face_vn.append(f + nn if has_vn else np.full(f.shape, -1, np.int64))
        face_mat.append(np.full(len(f), index if index < len(materials) else -1, np.int64))
        if has_uv:
            uvs.append(np.asarray(uv, dtype=np.float64)[:, :2])
            nt += len(v)
        if has_vn:
            normals.append(np.asarray(vn, dtype=np.float64))
            nn += len(v)
        nv += len(v)
    if not parts:
        return Canon(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)), notes
    tri = np.concatenate(faces)
    canon = Canon(np.concatenate(vertices), np.full(len(tri), 3, np.int64), tri.ravel(),
                  uvs=np.concatenate(uvs) if uvs else np.zeros((0, 2)),
                  normals=np.concatenate(normals) if normals else np.zeros((0, 3)))
    canon.vt = np.concatenate(face_uv).ravel() if uvs else None
    canon.vn = np.concatenate(face_vn).ravel() if normals else None
    if colours is not None and len(colours) == len(canon.vertices):  # a PLY's, read from its body
        canon.colours = colours
    elif any(c is not None for c in part_colours):
        canon.colours = np.concatenate([np.ones((len(v), 3)) if c is None else c
                                        for v, c in zip(vertices, part_colours)])
    mats = np.concatenate(face_mat)
    if (mats >= 0).any():
        canon.material = mats
        canon.materials = materials
    return canon, notes
