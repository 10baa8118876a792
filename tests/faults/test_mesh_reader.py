"""One mesh reader for generate and verify (meshes/prepare.read_canon, read_geometry): files
are read one way, polygons split once, declared counts held against the data, colours
checked, and a file that contradicts itself costs one line naming it, never a silent
success and never a traceback. Pure Python unless marked: nothing here renders."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from shapenetcoco import cli
from shapenetcoco.meshes import canonical, prepare
from shapenetcoco.meshes.triangulate import triangulate
from shapenetcoco.sources.items import MeshItem
from test_json_inputs import tree_digest


def made(path: Path, work: Path) -> tuple[prepare.PreparedMesh, canonical.Canon]:
    """Prepare ``path`` as generate does; the prepared mesh and the canonical OBJ read back."""
    item = MeshItem("thing", path.stem, "thing", str(path))
    mesh = prepare.prepare(item, work, None)
    return mesh, canonical.parse_obj(mesh.obj_path.read_bytes()).canon


def refused(path: Path, work: Path, *needles: str) -> str:
    with pytest.raises(prepare.MeshError) as info:
        made(path, work)
    text = str(info.value)
    assert "\n" not in text and str(path) in text, text
    for needle in needles:
        assert needle in text, text
    return text


def generate_fails(meshes: Path, out: Path, *needles: str, args: tuple[str, ...] = ()) -> list[dict]:
    """generate over ``meshes`` where every mesh is refused: exit 1, one ``failed:`` line per
    mesh naming the reason, no traceback, nothing changed beside OUT, failures.jsonl strict JSON."""
    around = tree_digest(meshes.parent / "around") if (meshes.parent / "around").exists() else None
    before = tree_digest(meshes)
    result = CliRunner().invoke(cli.main, ["generate", str(out), "--meshes", str(meshes), "--category", "thing",
                                           "--variant", "plain", "--views", "1", "--no-progress", *args])
    assert result.exit_code == 1, (result.output, result.exception)
    assert "Traceback" not in result.stderr
    failed = [line for line in result.stderr.splitlines() if line.startswith("failed: ")]
    assert len(failed) == len(list(p for p in meshes.iterdir() if p.is_file())), result.stderr
    for needle in needles:
        assert any(needle in line for line in failed), (needle, failed)
    assert tree_digest(meshes) == before
    if around is not None:
        assert tree_digest(meshes.parent / "around") == around
    text = (out / "failures.jsonl").read_bytes().decode("utf-8")  # strict: no lone surrogates
    assert "\\ud" not in text
    return [json.loads(line) for line in text.splitlines()]


# ---------------------------------------------------------------- polygons split once


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(n,) True where 2D ``points`` lie inside the 2D ``polygon`` (even-odd rule)."""
    x, y = points[:, 0:1], points[:, 1:2]
    a, b = polygon, np.roll(polygon, -1, axis=0)
    crosses = ((a[:, 1] > y) != (b[:, 1] > y)) & (x < (b[:, 0] - a[:, 0]) * (y - a[:, 1]) /
                                                  (b[:, 1] - a[:, 1] + 1e-300) + a[:, 0])
    return crosses.sum(axis=1) % 2 == 1


@pytest.mark.parametrize("outline", [
    [(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)],                           # an L
    [(0, 0), (4, 0), (4, 4), (3, 4), (3, 1), (1, 1), (1, 4), (0, 4)],           # a U
    [(0, 0), (2, 0.3), (0.6, 0.6), (0.3, 2)],                                  # a dart (concave quad)
])
def test_concave_polygons_are_split_inside_their_outline(tmp_path, outline):
    """Every triangle lies inside a concave polygon (a fan would cover its notch), the areas
    sum to the polygon's, and verify's reader gives the triangles Blender gets."""
    poly = np.array(outline, dtype=float)
    lines = [f"v {x} {y} 0" for x, y in poly] + ["f " + " ".join(str(i + 1) for i in range(len(poly)))]
    (tmp_path / "p.obj").write_text("\n".join(lines) + "\n")
    mesh, written = made(tmp_path / "p.obj", tmp_path / "w")
    tri = written.v.reshape(-1, 3)
    assert (written.sizes == 3).all() and len(tri) == len(poly) - 2
    centroids = written.vertices[tri].mean(axis=1)[:, :2]
    assert inside_polygon(centroids, poly).all()
    v = written.vertices
    area = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])[:, 2] / 2
    shoelace = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    assert (area > 0).all() and area.sum() == pytest.approx(shoelace)  # winding kept
    assert np.array_equal(prepare.read_geometry(tmp_path / "p.obj")[1], tri)


@pytest.mark.parametrize("corners", [5, 100_000])
def test_non_planar_polygons_get_one_split_for_every_reader(tmp_path, corners):
    """A non-planar polygon (a crown: every other corner raised) of 5 or 100,000 corners: one
    split, the same in the canonical OBJ and in verify's reader, made in linear time."""
    angle = np.linspace(0, 2 * np.pi, corners, endpoint=False)
    z = np.where(np.arange(corners) % 2 == 0, 0.0, 0.3)
    lines = [f"v {float(np.cos(a))!r} {float(np.sin(a))!r} {float(h)!r}" for a, h in zip(angle, z)]
    lines.append("f " + " ".join(map(str, range(1, corners + 1))))
    (tmp_path / "crown.obj").write_text("\n".join(lines) + "\n")
    start = time.perf_counter()
    mesh, written = made(tmp_path / "crown.obj", tmp_path / "w")
    assert time.perf_counter() - start < 30
    assert (written.sizes == 3).all() and len(written.sizes) == corners - 2 == mesh.faces
    vertices, triangles = prepare.read_geometry(tmp_path / "crown.obj")
    assert np.array_equal(triangles, written.v.reshape(-1, 3))


def test_triangulate_keeps_triangles_and_convex_quads_as_blender_splits_them():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 2, 2]], dtype=float)
    corners, face = triangulate(vertices, np.array([4, 3]), np.array([0, 1, 2, 3, 1, 2, 4]))
    assert corners.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6]] and face.tolist() == [0, 0, 1]


# ---------------------------------------------------------------- vertex and face lines


@pytest.mark.parametrize("text, says", [
    ("v 0 0 0\nv 1 2\nv 0 1 0\nf 1 2 3\n", "line 2: vertex '1 2' has 2 number(s), not 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 1\nf 1//1 2//1 3//1\n", "line 4: normal '0 1' has 2 number(s)"),
    ("v 0 0 0\nv 1 0 0 \nv 0 1 zero\nf 1 2 3\n", "line 3: vertex '0 1 zero' is not numbers"),
])
def test_vertex_lines_without_three_numbers_are_refused(tmp_path, text, says):
    (tmp_path / "m.obj").write_text(text)
    refused(tmp_path / "m.obj", tmp_path / "w", says)
    with pytest.raises(prepare.MeshError):  # verify's reader: the same answer
        prepare.read_geometry(tmp_path / "m.obj")


@pytest.mark.parametrize("bad", ["f 1.5 2 3", "f 1 2 x", "f 1/1.0/1 2 3"])
def test_face_lines_that_are_no_indices_are_skipped_and_said(tmp_path, bad):
    (tmp_path / "m.obj").write_text(f"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\n{bad}\nf 2 4 3\n")
    mesh, written = made(tmp_path / "m.obj", tmp_path / "w")
    assert mesh.faces == 2 and any("skipped (the first on line 6" in w for w in mesh.warnings)
    assert len(prepare.read_geometry(tmp_path / "m.obj")[1]) == 2


# ---------------------------------------------------------------- declared counts


def ascii_ply(vertices: list[str], faces: list[str], nv: int, nf: int, extra: str = "") -> bytes:
    head = (f"ply\nformat ascii 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
            f"{extra}element face {nf}\nproperty list uchar int vertex_indices\nend_header\n")
    return (head + "".join(v + "\n" for v in vertices) + "".join(f + "\n" for f in faces)).encode()


TETRA_V = ["0 0 0", "1 0 0", "0 1 0", "0 0 1"]
TETRA_F = ["3 0 1 2", "3 0 1 3", "3 0 2 3", "3 1 2 3"]


@pytest.mark.parametrize("name, data, says", [
    ("more_vertices.ply", ascii_ply(TETRA_V, TETRA_F, 8, 4), "declares 8 vertices and 4 faces (12 rows)"),
    ("more_faces.ply", ascii_ply(TETRA_V, TETRA_F[:2], 4, 12), "declares 4 vertices and 12 faces"),
    ("shifted.ply", ascii_ply(TETRA_V[:2], TETRA_F + TETRA_F[:2], 4, 4), "vertex row 3 of 4"),
    ("huge.off", b"OFF\n4 999999999 0\n" + "\n".join(TETRA_V).encode() + b"\n3 0 1 2\n", "999999999 faces"),
    ("few.off", b"OFF\n9 1 0\n" + "\n".join(TETRA_V).encode() + b"\n3 0 1 2\n", "declares 9 vertices"),
    ("face.off", b"OFF\n4 1 0\n" + "\n".join(TETRA_V).encode() + b"\n4 0 1 2\n", "face 1 declares 4 corners"),
])
def test_counts_the_file_contradicts_are_refused(tmp_path, name, data, says):
    (tmp_path / name).write_bytes(data)
    refused(tmp_path / name, tmp_path / "w", says)


def test_a_cut_binary_ply_is_refused(tmp_path):
    import trimesh

    data = trimesh.creation.icosphere(subdivisions=2).export(file_type="ply")
    (tmp_path / "cut.ply").write_bytes(data[:len(data) // 2])
    refused(tmp_path / "cut.ply", tmp_path / "w", "declares", "it is cut")


def test_rows_beyond_the_declared_ones_are_a_recorded_warning(tmp_path):
    (tmp_path / "extra.ply").write_bytes(ascii_ply(TETRA_V, TETRA_F + ["3 0 1 2"], 4, 4))
    mesh, _ = made(tmp_path / "extra.ply", tmp_path / "w")
    assert mesh.faces == 4 and any("1 line(s) after the 8 rows" in w for w in mesh.warnings)


def test_bad_meshes_fail_one_line_each_through_generate(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (tmp_path / "around").mkdir()
    (tmp_path / "around" / "keep.txt").write_text("not the tool's")
    (meshes / "a.ply").write_bytes(ascii_ply(TETRA_V, TETRA_F, 8, 4))
    (meshes / "b.off").write_bytes(b"OFF\n4 999999999 0\n" + "\n".join(TETRA_V).encode() + b"\n3 0 1 2\n")
    (meshes / "c.obj").write_text("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n")
    failures = generate_fails(meshes, tmp_path / "out", "a.ply", "b.off", "c.obj")
    assert {f["model_id"] for f in failures} == {"a", "b", "c"}


# ---------------------------------------------------------------- file names


@pytest.mark.parametrize("raw", [b"caf\xe9.obj", b"\xff\xfe.obj"])
def test_a_mesh_name_that_is_not_utf8_fails_named_losslessly(tmp_path, raw):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    path = Path(bytes(meshes).decode() + "/" + raw.decode("utf-8", "surrogateescape"))
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    failures = generate_fails(meshes, tmp_path / "out", "not UTF-8")
    shown = raw.decode("utf-8", "backslashreplace")
    assert shown in failures[0]["reason"] and failures[0]["source"]["path"] == shown


# ---------------------------------------------------------------- colours


def coloured_ply(values: list[str], kind: str) -> bytes:
    extra = "".join(f"property {kind} {c}\n" for c in ("red", "green", "blue"))
    vertices = [f"{v} {c}" for v, c in zip(TETRA_V, values)]
    return ascii_ply(vertices, TETRA_F, 4, 4, extra)


@pytest.mark.parametrize("values, kind, expect, says", [
    (["300 -5 10", "255 255 255", "0 0 0", "128 128 128"], "uchar", [1.0, 0.0, 10 / 255], "outside 0..255"),
    (["nan 0.5 1", "1 1 1", "0 0 0", "0.5 0.5 0.5"], "float", [1.0, 0.5, 1.0], "not numbers"),
    (["2.5 -1 0.25", "1 1 1", "0 0 0", "0.5 0.5 0.5"], "float", [1.0, 0.0, 0.25], "outside 0..1"),
])
def test_ply_colours_are_clipped_not_wrapped_and_said(tmp_path, capfd, values, kind, expect, says):
    (tmp_path / "c.ply").write_bytes(coloured_ply(values, kind))
    mesh, written = made(tmp_path / "c.ply", tmp_path / "w")
    assert written.colours[0] == pytest.approx(expect, abs=1e-6)
    assert any(says in w for w in mesh.warnings), mesh.warnings
    assert "unable to convert" not in capfd.readouterr().err  # the mesh reader's own log stays quiet


def test_binary_ply_float_nan_colour_is_white(tmp_path):
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nproperty float red\nproperty float green\nproperty float blue\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n").encode()
    rows = [(0, 0, 0, np.nan, 0.25, 1.0), (1, 0, 0, 0, 0, 0), (0, 1, 0, 1, 1, 1)]
    body = b"".join(struct.pack("<6f", *r) for r in rows) + struct.pack("<B3i", 3, 0, 1, 2)
    (tmp_path / "n.ply").write_bytes(head + body)
    mesh, written = made(tmp_path / "n.ply", tmp_path / "w")
    assert written.colours[0] == pytest.approx([1.0, 0.25, 1.0])


# ---------------------------------------------------------------- glTF messages


def gltf(tmp_path: Path, name: str, *, material: int | None = None, short: bool = False,
         view: int = 0) -> Path:
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype="<f4").tobytes()
    indices = np.array([0, 1, 2], dtype="<u2").tobytes() + b"\0\0"
    blob = positions + indices
    import base64

    uri = "data:application/octet-stream;base64," + base64.b64encode(blob[:20] if short else blob).decode()
    primitive = {"attributes": {"POSITION": 0}, "indices": 1}
    if material is not None:
        primitive["material"] = material
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [primitive]}], "materials": [{"name": "only"}],
           "buffers": [{"byteLength": len(blob), "uri": uri}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                           {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
           "accessors": [{"bufferView": view, "componentType": 5126, "count": 3, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 0]},
                         {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"}]}
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("kwargs, says", [
    ({"material": 3}, "primitive 0 of mesh 0 names material 3, but the file has 1 material(s)"),
    ({"material": -1}, "names material -1"),
    ({"short": True}, "buffer 0 holds 20 bytes but declares 44"),
    ({"view": -1}, "accessor 0 names bufferView -1, but the file has 2"),
])
def test_gltf_faults_are_named_for_what_they_are(tmp_path, kwargs, says):
    text = refused(gltf(tmp_path, "m.gltf", **kwargs), tmp_path / "w", says)
    assert "truncated file" not in text and "AssertionError" not in text


def test_a_good_gltf_of_the_same_builder_is_made(tmp_path):
    mesh, _ = made(gltf(tmp_path, "ok.gltf", material=0), tmp_path / "w")
    assert mesh.faces == 1


# ---------------------------------------------------------------- materials


def quads_with_materials(path: Path, n: int, defined: bool) -> Path:
    side = int(np.ceil(np.sqrt(n)))
    lines = ["mtllib m.mtl"] if defined else []
    for i in range(n):
        x, y = i % side, i // side
        lines += [f"v {x} {y} 0", f"v {x + 1} {y} 0", f"v {x + 1} {y + 1} 0.3", f"v {x} {y + 1} 0"]
    for i in range(n):
        b = 4 * i + 1
        lines += [f"usemtl m{i}", f"f {b} {b + 1} {b + 2} {b + 3}"]
    path.write_text("\n".join(lines) + "\n")
    if defined:
        (path.parent / "m.mtl").write_text("".join(f"newmtl m{i}\nKd {i / n:.6f} 0.5 0.5\n" for i in range(n)))
    return path


def test_undefined_and_identical_materials_are_merged(tmp_path):
    quads_with_materials(tmp_path / "u.obj", 2000, defined=False)
    mesh, written = made(tmp_path / "u.obj", tmp_path / "w")
    assert written.material is not None and len(set(written.material.tolist())) == 1
    assert mesh.obj_path.with_name("model.mtl").read_text().count("newmtl") == 1


def test_distinct_materials_are_capped_with_a_warning(tmp_path):
    quads_with_materials(tmp_path / "d.obj", 2000, defined=True)
    mesh, _ = made(tmp_path / "d.obj", tmp_path / "w")
    assert mesh.obj_path.with_name("model.mtl").read_text().count("newmtl") == canonical.MAX_MATERIALS
    assert any(f"over the cap of {canonical.MAX_MATERIALS}" in w for w in mesh.warnings)


@pytest.mark.blender
@pytest.mark.parametrize("defined", [False, True])
def test_setup_of_2000_materials_stays_bounded(tmp_path, defined):
    """Resources: an OBJ of 2,000 materials (each face its own) is set up in Blender within
    SETUP_BOUND seconds per view (it took 30 s and more when each became a slot)."""
    from conftest import SMALL, run_cli

    SETUP_BOUND = 10.0
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    quads_with_materials(meshes / "many.obj", 2000, defined=defined)
    result = run_cli("generate", tmp_path / "out", "--meshes", meshes, "--category", "thing", "--variant", "plain",
                     "--views", "1", *SMALL, check=0)
    phases = dict(part.split() for part in result.stderr.split("seconds per view: ", 1)[1].splitlines()[0]
                  .split(", "))
    assert float(phases["setup"]) < SETUP_BOUND, phases


# ---------------------------------------------------------------- preparation under the limits


def big_obj(path: Path, n: int) -> Path:
    """An OBJ of ``n`` vertices and ``2 n`` triangles (about 34 bytes per vertex)."""
    rng = np.random.default_rng(0)
    v = np.round(rng.random((n, 3)), 6)
    f = rng.integers(1, n + 1, (2 * n, 3))
    with open(path, "w") as fh:
        np.savetxt(fh, v, fmt="v %.6f %.6f %.6f")
        np.savetxt(fh, f, fmt="f %d %d %d")
    return path


def test_preparation_is_stopped_at_the_timeout_and_the_next_mesh_is_made(tmp_path):
    from shapenetcoco.pipeline.limits import prepare_within

    slow = MeshItem("thing", "slow", "thing", str(big_obj(tmp_path / "slow.obj", 300_000)))
    start = time.perf_counter()
    with pytest.raises(prepare.MeshError, match=r"timed out after 0.2 s \(--timeout\) preparing it"):
        prepare_within(slow, tmp_path / "w1", None, timeout=0.2, memory_mb=None)
    assert time.perf_counter() - start < 10
    (tmp_path / "ok.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    ok = MeshItem("thing", "ok", "thing", str(tmp_path / "ok.obj"))
    assert prepare_within(ok, tmp_path / "w2", None, timeout=60, memory_mb=None).faces == 1


def test_preparation_over_the_memory_limit_is_one_failure_line(tmp_path):
    """Resources: a 30 MB OBJ needs about 700 MB of address space to prepare; under
    --memory-limit 400 it fails in one line naming the limit and the other mesh is still
    prepared (generate's Blender phase is never reached for either here)."""
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    big_obj(meshes / "big.obj", 900_000)
    (meshes / "tiny.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 x\n")
    from shapenetcoco.pipeline.limits import prepare_within

    tiny = MeshItem("thing", "tiny", "thing", str(meshes / "tiny.obj"))
    assert prepare_within(tiny, tmp_path / "w", None, timeout=60, memory_mb=400).faces == 1
    (meshes / "tiny.obj").unlink()
    generate_fails(meshes, tmp_path / "out", "needs more than --memory-limit 400 MB", args=("--memory-limit", "400"))


# ---------------------------------------------------------------- what verify's reader is bounded by


def test_verify_reads_a_gltf_whose_buffer_lies_elsewhere_in_the_meshes_folder(tmp_path):
    """generate bounds a glTF's files by the --meshes DIR; verify's reader uses the same root
    (the recorded one, or verify's --meshes), not the mesh's own folder."""
    from shapenetcoco.verify import reading_record
    from shapenetcoco.verify.mesh import InstanceMesh

    root = tmp_path / "meshes"
    (root / "a").mkdir(parents=True)
    (root / "bufs").mkdir()
    path = gltf(root / "a", "model.gltf")
    doc = json.loads(path.read_text())
    import base64

    blob = base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])
    (root / "bufs" / "b.bin").write_bytes(blob)
    doc["buffers"][0]["uri"] = "../bufs/b.bin"
    path.write_text(json.dumps(doc))
    item = MeshItem("thing", "a", "thing", str(path), asset_root=str(root))
    assert prepare.prepare(item, tmp_path / "w", None).faces == 1  # generate
    record = reading_record({"synset": "thing", "model_id": "a", "split": "train",
                             "source": {"kind": "meshes", "root": str(root), "path": "a/model.gltf"}})
    mesh = InstanceMesh(tmp_path / "out", record, None)
    assert mesh.get() is not None and len(mesh.get().faces) == 1, mesh.reason
    assert InstanceMesh(tmp_path / "out", record, root).get() is not None  # with verify --meshes


# ---------------------------------------------------------------- OFF colours


@pytest.mark.parametrize("text, expect, says", [
    (b"CNOFF\n3 1 0\n0 0 0  0 0 1  255 0 0 255\n1 0 0  0 0 1  255 0 0 255\n0 1 0  0 0 1  255 0 0 255\n3 0 1 2\n",
     [1.0, 0.0, 0.0], None),                                           # colours after the normals
    (b"COFF\n3 1 0\n0 0 0 255 0 0\n1 0 0 nan 0 0\n0 1 0 255 0 0\n3 0 1 2\n", [1.0, 0.0, 0.0], "not numbers"),
])
def test_off_colours_are_read_from_their_own_columns(text, expect, says):
    from shapenetcoco.meshes.headers import read_off

    off = read_off(text)
    assert off.colours[0] == pytest.approx(expect)
    assert (says is None and not off.notes) or any(says in n for n in off.notes), off.notes


def test_four_dimensional_off_is_refused(tmp_path):
    (tmp_path / "h.off").write_bytes(b"4OFF\n3 1 0\n0 0 0 2\n2 0 0 2\n0 2 0 2\n3 0 1 2\n")
    refused(tmp_path / "h.off", tmp_path / "w", "4OFF", "not read")
