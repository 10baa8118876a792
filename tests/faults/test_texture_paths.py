"""Texture paths cannot reach Blender unchecked: Blender only ever imports the canonical OBJ and
MTL that meshes/prepare.py writes (shapenetcoco/meshes/canonical.py), whatever spelling the input uses.

The property test feeds ``prepare.prepare`` OBJ/MTL spellings on which Blender's importer and
a Python parser disagree (map options with values, several names on one ``mtllib`` line, no
``mtllib`` beside a ``model.mtl``, quotes, tabs, control bytes, absolute paths, ``..``, links
out of the folder, FIFOs, devices) and reads the result the way Blender's importer does.
The last tests render with Blender.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from PIL import Image

from conftest import SMALL, instances, run_cli
from shapenetcoco.geometry.colour import linear_to_srgb, srgb_to_linear
from shapenetcoco.meshes.prepare import MESH_MARK

CUBE = trimesh.creation.box(extents=(1.0, 0.6, 0.8))
IMAGE_EXT = r"(png|jpg|tga|bmp|tif|webp|exr|hdr)"


def prepare(obj: Path, work: Path, root: Path | None = None):
    from shapenetcoco.meshes import prepare
    from shapenetcoco.sources.items import MeshItem

    return prepare.prepare(MeshItem("chairs", "03001627", "m", path=obj, asset_root=root), work, None)


def cube_obj(path: Path, header: str = "", materials=("m0",)) -> Path:
    """The cube with texture coordinates; face i uses materials[i % len]."""
    lines = [header] if header else []
    lines += [f"v {x} {y} {z}" for x, y, z in CUBE.vertices] + ["vt 0 0", "vt 1 0", "vt 0 1"]
    for i, (a, b, c) in enumerate(CUBE.faces):
        if materials:
            lines.append(f"usemtl {materials[i % len(materials)]}")
        lines.append(f"f {a + 1}/1 {b + 1}/2 {c + 1}/3")
    path.write_bytes("\n".join(lines).encode("utf-8", "surrogateescape") + b"\n")
    return path


def solid(path: Path, colour, size=(4, 4), fmt=None) -> Path:
    Image.new("RGB", size, colour).save(path, format=fmt)
    return path


# ------------------------------------------------------------------ Blender's reading, re-implemented

BLENDER_MAPS = ("map_Kd", "map_Ks", "map_Ns", "map_d", "refl", "map_refl", "map_Ke", "bump", "map_Bump",
                "map_bump", "map_Pr", "map_Pm", "map_Ps")
BLENDER_OPTIONS = {"-o": 3, "-s": 3, "-bm": 1, "-type": 1, "-blendu": 1, "-blendv": 1, "-boost": 1, "-cc": 1,
                   "-clamp": 1, "-imfchan": 1, "-mm": 2, "-t": 3, "-texres": 1}


def blender_obj_mtls(obj: Path) -> list[Path]:
    """The MTL files Blender's importer reads for ``obj``: each mtllib line's whole text, then
    ``<stem>.mtl`` if it exists."""
    names = []
    for line in obj.read_bytes().split(b"\n"):
        if line.split()[:1] == [b"mtllib"]:
            names.append(os.fsdecode(line.strip()[6:].strip()))
    paths = [obj.parent / n for n in names]
    if obj.with_suffix(".mtl").exists():
        paths.append(obj.with_suffix(".mtl"))
    return paths


def blender_map_paths(mtl: Path) -> list[tuple[str, str]]:
    """[(keyword, path after Blender's options)] of every map statement in ``mtl``."""
    found = []
    for raw in mtl.read_bytes().split(b"\n"):
        text = os.fsdecode(raw).strip()
        key = text.split(None, 1)[0] if text else ""
        if key not in BLENDER_MAPS:
            continue
        rest = text[len(key):]
        while True:
            words = rest.split(None, 1)
            if not words or words[0] not in BLENDER_OPTIONS:
                break
            rest = words[1] if len(words) > 1 else ""
            for _ in range(BLENDER_OPTIONS[words[0]]):
                rest = rest.split(None, 1)[1] if len(rest.split(None, 1)) > 1 else ""
        found.append((key, rest.strip()))
    return found


def assert_blender_reads_only_ours(result, work: Path, good_bytes: set[bytes], good_pixels: list) -> None:
    mesh = work / "mesh"
    assert result.obj_path == mesh / "model.obj"
    for p in mesh.iterdir():
        assert p.is_file() and not p.is_symlink(), p
        assert re.fullmatch(rf"model\.obj|model\.mtl|tex_\d{{3}}\.{IMAGE_EXT}|{re.escape(MESH_MARK)}",
                            p.name), p.name
    obj_lines = (mesh / "model.obj").read_text(encoding="ascii").splitlines()
    assert [l for l in obj_lines if l.startswith("mtllib")] == ["mtllib model.mtl"]
    for line in obj_lines:
        assert re.fullmatch(r"#.*|mtllib model\.mtl|v( \S+){3}|vt( \S+){2}|vn( \S+){3}|f( [\d/]+){3,}|"
                            r"usemtl mat_\d{3,}|s (1|off)", line), line
    assert set(blender_obj_mtls(mesh / "model.obj")) == {mesh / "model.mtl"}
    text = (mesh / "model.mtl").read_text(encoding="ascii")
    for line in text.splitlines():
        assert re.fullmatch(rf"#.*|newmtl mat_\d{{3,}}|(Ka|Kd|Ks|Ke|Kt)( \S+){{3}}|(Ns|Ni|d|illum|Pr|Pm|Ps|Pc|"
                            rf"Pcr|aniso|anisor) \S+|map_\w+ tex_\d{{3}}\.{IMAGE_EXT}|", line), line
    for key, name in blender_map_paths(mesh / "model.mtl"):
        path = mesh / name
        assert path.is_file() and not path.is_symlink() and path.resolve().parent == mesh.resolve(), name
        data = path.read_bytes()
        if data not in good_bytes:  # a conversion: same pixels as a good non-Blender image
            with Image.open(path) as im:
                assert im.format == "PNG"
                pixels = np.asarray(im.convert("RGBA"))
            assert any(p.shape == pixels.shape and (p == pixels).all() for p in good_pixels), name


# ------------------------------------------------------------------ the property test

GOOD = {"tex.png": (200, 30, 30), "0 tex.png": (30, 200, 30), "name with spaces.png": (30, 30, 200),
        "sub/deep.jpg": (90, 90, 90), "under_score.png": (10, 20, 30), "t\x01ctl.png": (40, 50, 60)}
NAMES = ["tex.png", "0 tex.png", "name with spaces.png", "sub/deep.jpg", "sub\\deep.jpg", "under_score.png",
         "under score.png", "t\x01ctl.png", "anim.gif", "bad.png", "huge.png", "link_out.png", "link_in.png",
         "link_loop.png", "fifo.png", "dev.png", "dir.png", "../outside/secret.png", "../outside/../model/tex.png",
         "/etc/hostname", "OUTSIDE_ABS", "missing.png", '"tex.png"', '"name with spaces.png"',
         "C:\\textures\\tex.png", "sub/../../outside/secret.png", "", "tex.png\x00x"]
OPTIONS = ["-o 0 0 0", "-o 0 0 0 0", "-o 1", "-s 1 1", "-s 2 2 2", "-bm 0.5", "-clamp on", "-blendu off",
           "-imfchan r", "-mm 0 1", "-t 1 1 1", "-texres 512", "-type sphere", "-boost 2", "-cc on", "-foo", "-s"]
KEYS = ["map_Kd", "map_kd", "map_Ks", "bump", "map_Bump", "map_bump", "map_d", "refl", "map_refl", "norm",
        "disp", "map_Ke", "map_Pr", "map_Ka", "decal"]
WS = st.sampled_from([" ", "\t", "  ", " \t ", "\t\t"])
MTL_FILES = ["a.mtl", "b c.mtl", "b.mtl", "c.mtl", "model.mtl", "sub/s.mtl"]
MTLLIB_NAMES = MTL_FILES + ["missing.mtl", "../outside/x.mtl", "/abs/x.mtl", "link_mtl.mtl", "fifo.mtl"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    base = tmp_path_factory.mktemp("texpaths")
    model, outside = base / "model", base / "outside"
    (model / "sub").mkdir(parents=True)
    outside.mkdir()
    good_bytes, good_pixels = set(), []
    for name, colour in GOOD.items():
        solid(model / name, colour)
        good_bytes.add((model / name).read_bytes())
    frames = [Image.new("P", (6, 5), i) for i in (3, 7)]
    frames[0].save(model / "anim.gif", save_all=True, append_images=frames[1:])
    with Image.open(model / "anim.gif") as im:
        good_pixels.append(np.asarray(im.convert("RGBA")))
    (model / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"broken" * 10)
    Image.new("1", (9000, 8000)).save(model / "huge.png")  # 72 MP, a small file
    solid(outside / "secret.png", (255, 255, 0))
    (outside / "x.mtl").write_text("newmtl m0\nmap_Kd secret.png\n")
    os.symlink(outside / "secret.png", model / "link_out.png")
    os.symlink(model / "tex.png", model / "link_in.png")
    os.symlink(model / "link_loop.png", model / "link_loop.png")
    os.symlink("/dev/zero", model / "dev.png")
    os.mkfifo(model / "fifo.png")
    os.mkfifo(model / "fifo.mtl")
    (model / "dir.png").mkdir()
    os.symlink(outside / "x.mtl", model / "link_mtl.mtl")
    return base, good_bytes, good_pixels


map_line = st.tuples(st.sampled_from(KEYS), st.lists(st.sampled_from(OPTIONS), max_size=3), st.sampled_from(NAMES),
                     WS, WS)
material = st.tuples(st.lists(map_line, min_size=1, max_size=3),
                     st.sampled_from(["", "Kd 0.1 0.2 0.3", "Kd 0.5", "Ns nan", "d 0.5\nillum 2", "Tr 0.3"]))
mtl_file = st.dictionaries(st.sampled_from(["m0", "m1", "m 2", "m\x01"]), material, min_size=1, max_size=3)
# the libraries an OBJ names: mostly ones that exist (a.mtl is always written), some that do not
mtllib_names = st.lists(st.one_of(st.just("a.mtl"), st.sampled_from(MTLLIB_NAMES)), min_size=1, max_size=3)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(first=mtl_file, mtls=st.dictionaries(st.sampled_from(MTL_FILES), mtl_file, max_size=2),
       mtllib=st.one_of(st.none(), mtllib_names), sep=WS, quote=st.booleans(),
       used=st.lists(st.sampled_from(["m0", "m0", "m1", "m 2", "m\x01", "nowhere"]), min_size=1, max_size=4))
def test_blender_only_reads_checked_copies(folder, tmp_path_factory, first, mtls, mtllib, sep, quote, used):
    base, good_bytes, good_pixels = folder
    model = base / "model"
    for old in list(model.glob("*.mtl")) + list((model / "sub").glob("*.mtl")):
        if old.is_file() and not old.is_symlink():
            old.unlink()
    outside_abs = str(base / "outside" / "secret.png")
    mtls = {"a.mtl" if mtllib else "model.mtl": first, **mtls}
    for name, materials in mtls.items():
        lines = []
        for mat, (maps, extra) in materials.items():
            lines += [f"newmtl{sep}{mat}", extra]
            for key, options, texture, ws1, ws2 in maps:
                texture = outside_abs if texture == "OUTSIDE_ABS" else texture
                lines.append(ws1.join([key, *options]) + ws2 + texture)
        (model / name).write_bytes("\n".join(lines).encode("utf-8", "surrogateescape") + b"\n")
    header = ""
    if mtllib is not None:
        joined = sep.join(mtllib)
        header = f'mtllib{sep}"{joined}"' if quote else f"mtllib{sep}{joined}"
    obj = cube_obj(model / "model.obj", header, used)
    work = tmp_path_factory.mktemp("work")
    result = prepare(obj, work, model)
    assert_blender_reads_only_ours(result, work, good_bytes, good_pixels)
    assert all("\n" not in w for w in result.warnings)
    assert result.faces == len(CUBE.faces)
    event(f"maps used: {min(3, (work / 'mesh' / 'model.mtl').read_text().count(' tex_'))}")
    for w in result.warnings:
        event(re.sub(r"'.*?'|\(.*?\)|/\S+", "", w)[:60])


@pytest.mark.parametrize("rest, name", [
    ("tex.png", "tex.png"), ("-o 0 0 0 0 tex.png", "0 tex.png"), ("-o 0.5 tex.png", "tex.png"),
    ("-s 1 1 1 -bm 0.2 a b.png", "a b.png"), ("-clamp on\t-imfchan r x.png", "x.png"), ("-mm 0 1 x.png", "x.png"),
    ('"q u.png"', "q u.png"), ("-t 1 x.png", ""), ("-foo x.png", "-foo x.png"), ("  x.png  ", "x.png"),
])
def test_map_statements_read_like_blender(rest, name):
    from shapenetcoco.meshes.mtl import split_map

    assert split_map(rest)[0] == name


def test_hostile_spellings_warn(tmp_path):
    """Each spelling of the probe: what is used, what is dropped, and the warning."""
    model, outside = tmp_path / "model", tmp_path / "outside"
    model.mkdir()
    outside.mkdir()
    solid(model / "tex.png", (200, 30, 30))
    solid(outside / "secret.png", (255, 255, 0))
    os.symlink(outside / "secret.png", model / "0 tex.png")  # what Blender would open for "-o 0 0 0 0 tex.png"
    Image.new("P", (4, 4), 5).save(model / "pic.gif")
    (model / "model.mtl").write_text(  # no mtllib: Blender reads model.mtl anyway
        "newmtl a\nmap_Kd -o 0 0 0 0 tex.png\n"
        "newmtl b\nmap_Kd ../outside/secret.png\n"
        "newmtl c\nmap_Kd -s 2 2 1 tex.png\n"
        "newmtl d\nmap_Kd pic.gif\n")
    obj = cube_obj(model / "model.obj", "", ["a", "b", "c", "d"])
    result = prepare(obj, tmp_path / "work", model)
    warnings = " | ".join(result.warnings)
    assert "texture '0 tex.png' lies outside the model folder" in warnings
    assert "texture '../outside/secret.png' lies outside the model folder" in warnings
    assert "map options '-s 2 2 1' ignored" in warnings
    mtl = (tmp_path / "work" / "mesh" / "model.mtl").read_text()
    assert mtl.count("map_Kd") == 2  # c: tex.png (options dropped), d: the GIF as PNG
    staged = sorted((tmp_path / "work" / "mesh").glob("tex_*"))
    assert [p.suffix for p in staged] == [".png", ".png"]
    assert staged[0].read_bytes() == (model / "tex.png").read_bytes()
    with Image.open(staged[1]) as im, Image.open(model / "pic.gif") as gif:
        assert im.format == "PNG" and (np.asarray(im.convert("RGB")) == np.asarray(gif.convert("RGB"))).all()


def test_several_mtllib_names_and_missing_library(tmp_path):
    solid(tmp_path / "t1.png", (1, 2, 3))
    solid(tmp_path / "t2.png", (4, 5, 6))
    (tmp_path / "a.mtl").write_text("newmtl a\nmap_Kd t1.png\n")
    (tmp_path / "b.mtl").write_text("newmtl b\nmap_Kd t2.png\n")
    obj = cube_obj(tmp_path / "x.obj", "mtllib a.mtl  b.mtl\tgone.mtl", ["a", "b"])
    result = prepare(obj, tmp_path / "work")
    assert len(list((tmp_path / "work" / "mesh").glob("tex_*.png"))) == 2
    assert any("material library 'gone.mtl' is missing" in w for w in result.warnings), result.warnings


@pytest.mark.parametrize("kind, needle", [
    ("fifo", "is a FIFO (named pipe), not a mesh"), ("device", "is a device file, not a mesh"),
    ("loop", "is a symlink loop, not a mesh"), ("folder", "is a folder, not a mesh"),
    ("broken", "does not exist (a broken link)"),
])
def test_mesh_file_must_be_a_regular_file(tmp_path, kind, needle):
    from shapenetcoco.meshes.prepare import MeshError

    path = tmp_path / "bad.obj"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "device":
        os.symlink("/dev/zero", path)
    elif kind == "loop":
        os.symlink(path, path)
    elif kind == "folder":
        path.mkdir()
    else:
        os.symlink(tmp_path / "gone.obj", path)
    with pytest.raises(MeshError) as caught:
        prepare(path, tmp_path / "work")
    assert needle in str(caught.value) and "\n" not in str(caught.value)


def test_link_to_a_regular_mesh_is_followed(tmp_path):
    real = cube_obj(tmp_path / "real.obj", materials=())
    os.symlink(real, tmp_path / "link.obj")
    assert prepare(tmp_path / "link.obj", tmp_path / "work").faces == len(CUBE.faces)


def test_canonical_geometry_equals_the_input(tmp_path):
    """Quads split into the shared triangles, negative indices, line continuations, vt/vn per corner."""
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 1.5 0.25\nvt 0 0\nvt 1 0\nvt 1 1\nvn 0 0 1\n"
            "f 1/1/1 2/2/1 3/3/1 4/3/1\nf -2 -3 \\\n -1\ns 1\nf 1//1 2//1 5//1\n")
    (tmp_path / "q.obj").write_text(text)
    result = prepare(tmp_path / "q.obj", tmp_path / "work")
    faces = [l for l in result.obj_path.read_text().splitlines() if l.startswith("f ")]
    assert faces == ["f 1/1/1 2/2/1 3/3/1", "f 1/1/1 3/3/1 4/3/1", "f 4 3 5", "f 1//1 2//1 5//1"]
    assert result.faces == 4  # triangles
    np.testing.assert_allclose(result.centre, [0.5, 0.75, 0.125])
    mesh = trimesh.load(str(result.obj_path), force="mesh", process=False, skip_materials=True)
    assert np.asarray(mesh.vertices).max(axis=0).tolist() == [1.0, 1.5, 0.25]


def test_fast_and_general_obj_readers_agree():
    """The numpy reader (plain files) and the line-by-line reader give the same mesh, with
    corner formats mixed between faces, CRLF line ends, usemtl and s between faces."""
    from shapenetcoco.meshes import canonical

    text = (b"mtllib a.mtl\r\nv 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nv 1 1 1\r\nvt 0 0\r\nvt 1 1\r\nvn 0 0 1\r\n"
            b"f 1/1 2/2 3/1\r\nusemtl x y\r\nf 1//1 2//1 4//1\r\ns 1\r\nf 1/1/1 2/2/1 3/1/1 4/1/1\r\n"
            b"usemtl z\r\nf 1 2 3\r\nf 1/9 2/1 3/1\r\n")
    lines = text.split(b"\n")
    fast, general = canonical._parse_fast(lines), canonical._parse_lines(lines)
    assert fast is not None
    for key in ("vertices", "sizes", "v", "uvs", "normals", "vt", "vn", "material", "smooth"):
        a, b = getattr(fast.canon, key), getattr(general.canon, key)
        assert (a is None and b is None) or np.array_equal(a, b), key
    assert fast.material_names == general.material_names == [b"x y", b"z"]
    assert fast.canon.vt.tolist()[-3:] == [-1, -1, -1]  # vt 9 does not exist: no UVs on that face
    assert canonical._parse_fast(b"v 0 0 0\nf 1/1 2/2/2 3\n".split(b"\n")) is None  # mixed in one face


# ------------------------------------------------------------------ GLB / GLTF / PLY


def glb_bytes(vertices, faces, uv, image: bytes | None, mime="image/png", uri: str | None = None,
              factor=(0.2, 0.4, 0.9, 1.0)) -> tuple[dict, bytes]:
    """(glTF JSON, BIN) of one textured primitive; the image embedded, or referenced by ``uri``."""
    pos = np.asarray(vertices, "<f4").tobytes()
    tex = np.asarray(uv, "<f4").tobytes()
    idx = np.asarray(faces, "<u4").tobytes()
    blob = pos + tex + idx
    views = [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
             {"buffer": 0, "byteOffset": len(pos), "byteLength": len(tex)},
             {"buffer": 0, "byteOffset": len(pos) + len(tex), "byteLength": len(idx)}]
    header = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
              "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2,
                                          "material": 0}]}],
              "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
                             "min": np.min(vertices, 0).tolist(), "max": np.max(vertices, 0).tolist()},
                            {"bufferView": 1, "componentType": 5126, "count": len(uv), "type": "VEC2"},
                            {"bufferView": 2, "componentType": 5125, "count": int(np.size(faces)),
                             "type": "SCALAR"}],
              "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": list(factor),
                                                                      "baseColorTexture": {"index": 0}}}],
              "textures": [{"source": 0}], "bufferViews": views}
    if uri is not None:
        header["images"] = [{"uri": uri}]
    else:
        pad = b"\0" * (-len(blob) % 4)
        blob += pad
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(image)})
        header["images"] = [{"bufferView": 3, "mimeType": mime}]
        blob += image
    blob += b"\0" * (-len(blob) % 4)
    header["buffers"] = [{"byteLength": len(blob)}]
    return header, blob


def write_glb(path: Path, image: bytes | None, **kw) -> Path:
    rng = np.random.default_rng(0)
    header, blob = glb_bytes(CUBE.vertices, CUBE.faces, rng.random((len(CUBE.vertices), 2)), image, **kw)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    path.write_bytes(struct.pack("<3I", 0x46546C67, 2, 28 + len(text) + len(blob))
                     + struct.pack("<2I", len(text), 0x4E4F534A) + text
                     + struct.pack("<2I", len(blob), 0x004E4942) + blob)
    return path


def png_bytes(image: Image.Image) -> bytes:
    import io

    out = io.BytesIO()
    image.save(out, format="PNG")
    return out.getvalue()


def test_glb_textures_are_checked(tmp_path):
    small = png_bytes(Image.new("RGB", (8, 8), (250, 10, 10)))
    cases = {"small.glb": small, "mp100.glb": png_bytes(Image.new("1", (10000, 10000))),
             "mp400.glb": png_bytes(Image.new("1", (20000, 20000))), "gif.glb": None, "corrupt.glb": b"\x89PNGxx"}
    gif = tmp_path / "g.gif"
    Image.new("P", (5, 5), 9).save(gif)
    cases["gif.glb"] = gif.read_bytes()
    for name, image in cases.items():
        result = prepare(write_glb(tmp_path / name, image), tmp_path / name[:-4])
        staged = list((tmp_path / name[:-4] / "mesh").glob("tex_*"))
        warnings = " | ".join(result.warnings)
        if name == "small.glb":
            # the checked copy, byte for byte, and the PNG Blender reads: texture x base colour factor
            assert sorted(p.name for p in staged) == ["tex_000.png", "tex_001.png"] and not warnings
            assert (tmp_path / "small" / "mesh" / "tex_000.png").read_bytes() == small
            assert "map_Kd tex_001.png" in (tmp_path / "small" / "mesh" / "model.mtl").read_text()
            tinted = np.asarray(Image.open(tmp_path / "small" / "mesh" / "tex_001.png"))[0, 0, :3]
            expected = linear_to_srgb(srgb_to_linear(np.array([250, 10, 10]) / 255) * [0.2, 0.4, 0.9]) * 255
            assert np.abs(tinted - expected).max() <= 0.51
        elif name == "gif.glb":
            assert [p.suffix for p in staged] == [".png", ".png"] and not warnings  # converted, then tinted
        else:
            assert not staged and "dropped, the material keeps its plain colour" in warnings, name
    assert "is 10000x10000 (100 MP), over the 64 MP budget" in " ".join(prepare(
        tmp_path / "mp100.glb", tmp_path / "again").warnings)
    assert "has 400 MP, over the 64 MP budget" in " ".join(prepare(tmp_path / "mp400.glb", tmp_path / "x").warnings)


def test_gltf_references_outside_are_refused(tmp_path):
    from shapenetcoco.meshes.prepare import MeshError

    model = tmp_path / "model"
    model.mkdir()
    solid(tmp_path / "secret.png", (255, 255, 0))
    header, blob = glb_bytes(CUBE.vertices, CUBE.faces, np.zeros((8, 2)), None, uri="../secret.png")
    (model / "m.bin").write_bytes(blob)
    header["buffers"] = [{"byteLength": len(blob), "uri": "m.bin"}]
    (model / "m.gltf").write_text(json.dumps(header))
    result = prepare(model / "m.gltf", tmp_path / "w1")
    assert any("'../secret.png' lies outside the model folder" in w for w in result.warnings), result.warnings
    assert not list((tmp_path / "w1" / "mesh").glob("tex_*"))
    header["buffers"] = [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
                          + base64.b64encode(blob).decode()}]
    header["images"] = [{"uri": "data:image/png;base64," + base64.b64encode(png_bytes(Image.new("RGB", (2, 2))))
                         .decode()}]
    (model / "d.gltf").write_text(json.dumps(header))
    # the checked copy and its product with the base colour factor
    assert len(list(Path(prepare(model / "d.gltf", tmp_path / "w2").obj_path).parent.glob("tex_*"))) == 2
    (tmp_path / "out.bin").write_bytes(blob)
    header["buffers"] = [{"byteLength": len(blob), "uri": "../out.bin"}]
    (model / "b.gltf").write_text(json.dumps(header))
    with pytest.raises(MeshError, match="lies outside the model folder"):
        prepare(model / "b.gltf", tmp_path / "w3")


def test_ply_texture_file_is_checked(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    solid(model / "skin.png", (9, 9, 9))
    solid(tmp_path / "secret.png", (255, 255, 0))
    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(1).random((8, 2)))
    data = trimesh.exchange.ply.export_ply(box, encoding="ascii")
    for name, ref in (("good.ply", "skin.png"), ("bad.ply", "../secret.png")):
        (model / name).write_bytes(data.replace(b"end_header", f"comment TextureFile {ref}\nend_header".encode()))
        result = prepare(model / name, tmp_path / name)
        staged = list((tmp_path / name / "mesh").glob("tex_*"))
        if ref == "skin.png":
            assert [p.read_bytes() for p in staged] == [(model / "skin.png").read_bytes()] and not result.warnings
        else:
            assert not staged and "lies outside the model folder" in " ".join(result.warnings)


# ------------------------------------------------------------------ with Blender


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """One run: a GLB with a 100 MP texture, an OBJ with a GIF texture, an OBJ whose MTL names
    ../outside.png (a green image), a FIFO and a device named like meshes."""
    base = tmp_path_factory.mktemp("texrender")
    meshes = base / "meshes"
    meshes.mkdir()
    write_glb(meshes / "big_texture.glb", png_bytes(Image.new("L", (10000, 10000), 128)))
    Image.new("RGB", (8, 8), (255, 0, 0)).convert("P").save(meshes / "red.gif")
    (meshes / "gif.mtl").write_text("newmtl red\nKd 1 1 1\nmap_Kd red.gif\n")
    cube_obj(meshes / "gif.obj", "mtllib gif.mtl", ["red"])
    solid(base / "outside.png", (0, 255, 0))
    (meshes / "outside.mtl").write_text("newmtl blue\nKd 0.2 0.3 0.9\nmap_Kd ../outside.png\n")
    cube_obj(meshes / "outside.obj", "mtllib outside.mtl", ["blue"])
    os.mkfifo(meshes / "pipe.obj")
    os.symlink("/dev/zero", meshes / "dev.obj")
    out = base / "out"
    result = run_cli("generate", out, "--meshes", meshes, "--category", "chairs", "--views", "1", "--seed", "2",
                     *SMALL)
    return out, result


def albedo(out: Path, record: dict) -> np.ndarray:
    from shapenetcoco.dataset.exr import read_channels

    folder = out / record["split"] / record["synset"] / record["model_id"]
    ch = read_channels(folder / "frame_00000000_Layers.exr")
    mask = ch["mask_00.Y"] > 0.5
    assert mask.sum() > 50
    return np.stack([ch[f"peel_01.{c}"][mask] for c in "RGB"], axis=-1)


def test_render_drops_and_converts_textures(rendered):
    out, result = rendered
    assert result.returncode == 1, result.stderr  # the FIFO and the device failed alone
    records = {r["model_id"]: r for r in instances(out)}
    assert set(records) == {"big_texture", "gif", "outside"}, result.stderr
    failures = {json.loads(l)["model_id"]: json.loads(l)["reason"]
                for l in (out / "failures.jsonl").read_text().splitlines()}
    assert "is a FIFO (named pipe), not a mesh" in failures["pipe"]
    assert "is a device file, not a mesh" in failures["dev"]
    big = " ".join(records["big_texture"].get("warnings", []))
    assert "is 10000x10000 (100 MP), over the 64 MP budget" in big
    np.testing.assert_allclose(np.median(albedo(out, records["big_texture"]), axis=0), [0.2, 0.4, 0.9], atol=0.02)
    assert not records["gif"].get("warnings")
    np.testing.assert_allclose(np.median(albedo(out, records["gif"]), axis=0), [1, 0, 0], atol=0.02)
    warned = " ".join(records["outside"]["warnings"])
    assert "texture '../outside.png' lies outside the model folder" in warned
    np.testing.assert_allclose(np.median(albedo(out, records["outside"]), axis=0), [0.2, 0.3, 0.9], atol=0.02)
    assert "outside: texture '../outside.png' lies outside" in result.stderr
