"""Mesh discovery (``--meshes`` and ``--shapenet``): stable ids, refused collisions, hostile
trees (links, loops, devices, FIFOs, unreadable folders) listed without an exception, and
datasets inside a mesh root never read as input."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path, PurePosixPath

import pytest

from conftest import SMALL, instances, run_cli
from shapenetcoco.sources import catalog
from shapenetcoco.errors import ArgError
from shapenetcoco.sources import meshfolder, shapenet
from shapenetcoco.sources.items import safe_id
from shapenetcoco.sources.select import SourceOptions, find_items

CHAIRS = catalog.resolve_category("chairs")
CARS = catalog.resolve_category("cars")
TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
# a box: a mesh that renders
BOX = ("v -0.5 -0.3 -0.4\nv 0.5 -0.3 -0.4\nv 0.5 0.3 -0.4\nv -0.5 0.3 -0.4\n"
       "v -0.5 -0.3 0.4\nv 0.5 -0.3 0.4\nv 0.5 0.3 0.4\nv -0.5 0.3 0.4\n"
       "f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\n"
       "f 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n")


def write(root: Path, *rels: str, text: str = TRIANGLE) -> None:
    for rel in rels:
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def ids(root: Path, **kw) -> dict[str, str]:
    """model id -> path relative to root."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        items = meshfolder.list_models(root, CHAIRS, **kw)
    return {i.model_id: i.path.relative_to(root).as_posix() for i in items}


# ---------------------------------------------------------------- ids


@pytest.mark.parametrize("rel, expected", [
    ("chair.obj", "chair"),
    ("chair.PLY", "chair"),
    ("chair/model.obj", "chair"),
    ("chair/Model.OBJ", "chair"),
    ("chair/models/model_normalized.obj", "chair"),
    ("chair/meshes/model.obj", "chair"),
    ("chair/mesh.ply", "chair"),
    ("chair/textured.obj", "chair"),
    ("chair/scene.gltf", "chair"),
    ("chair/chair.obj", "chair"),
    ("Chair/chair.obj", "Chair"),
    ("a/b/chair.obj", "a_b_chair"),
    ("a/b/model.obj", "a_b"),
    ("models/chair.obj", "chair"),
    ("model.obj", "model"),
    ("chairs/x.y.obj", "chairs_x.y"),
    ("chaise en bois é.obj", "chaise_en_bois"),
    (".hidden.obj", "hidden"),
])
def test_documented_ids(rel, expected):
    assert meshfolder.model_id_of(PurePosixPath(rel)) == expected


def test_ids_do_not_depend_on_siblings(tmp_path):
    m = tmp_path / "m"
    write(m, "a/chair.obj")
    before = ids(m)
    assert before == {"a_chair": "a/chair.obj"}
    write(m, "b/chair.obj", "chair.ply", "a/model.obj", "c/d/e.off")
    after = ids(m)
    assert after["a_chair"] == "a/chair.obj"  # the first keeps its id
    assert after == {"a_chair": "a/chair.obj", "b_chair": "b/chair.obj", "chair": "chair.ply",
                     "a": "a/model.obj", "c_d_e": "c/d/e.off"}
    # every id is a function of its own path
    assert all(meshfolder.model_id_of(PurePosixPath(rel)) == mid for mid, rel in after.items())


def test_limit_keeps_the_first_ids(tmp_path):
    m = tmp_path / "m"
    write(m, "c.obj", "a.obj", "b/model.obj")
    assert list(ids(m, limit=2)) == ["a", "b"]


@pytest.mark.parametrize("first, second", [
    ("a/chair.obj", "a/chair.ply"),
    ("a_b/x.obj", "a/b_x.obj"),
    ("a b.obj", "a_b.obj"),
    ("chair.obj", "chair/model.obj"),
    ("chair/model.obj", "chair/models/model_normalized.obj"),
    ("Chair.obj", "chair.obj"),
])
def test_collisions_refused_naming_both(tmp_path, first, second):
    m = tmp_path / "m"
    write(m, first, second)
    with pytest.raises(meshfolder.MeshFolderError) as caught:
        meshfolder.list_models(m, CHAIRS)
    message = str(caught.value)
    assert first in message and second in message and "\n" not in message, message
    with pytest.raises(ArgError) as arg:  # the option is named
        find_items(SourceOptions(meshes=m, category="chairs", categories="", seed=0))
    assert str(arg.value).startswith("--meshes: ") and first in str(arg.value)


def test_collision_refused_on_the_command_line(tmp_path):
    m = tmp_path / "m"
    write(m, "a/chair.obj", "a/chair.ply", text=BOX)
    result = run_cli("generate", tmp_path / "out", "--meshes", m, "--category", "chairs", *SMALL)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--meshes: a/chair.obj and a/chair.ply" in lines[0]
    assert str(m) in lines[0] and "'a_chair'" in lines[0]


def test_odd_names_shown_on_one_line(tmp_path):
    m = tmp_path / "m"
    write(m, "a\nb.obj", "a_b.obj")
    with pytest.raises(meshfolder.MeshFolderError) as caught:
        meshfolder.list_models(m, CHAIRS)
    assert "\n" not in str(caught.value) and "a\\nb.obj" in str(caught.value)


def test_safe_id_keeps_distinct_texts_apart():
    assert safe_id("chair") == "chair" and safe_id("../x") == "x" and safe_id("a/b") == "a_b"
    assert safe_id("é") != safe_id("ü") and safe_id("é").startswith("model-")
    long_a, long_b = "a" * 200, "a" * 199 + "b"
    assert safe_id(long_a) != safe_id(long_b) and len(safe_id(long_a)) == 120
    assert safe_id(safe_id(long_a)) == safe_id(long_a)  # a safe id is its own safe id
    assert safe_id("\udcff.obj")  # undecodable bytes of a file name


# ---------------------------------------------------------------- hostile trees


def hostile_tree(m: Path, file_loop: bool = True) -> list[str]:
    """One good mesh and the entries that must each become a failure; returns their ids."""
    write(m, "good.obj", text=BOX)
    os.symlink(".", m / "loop")  # a folder loop
    os.symlink("/dev/null", m / "null.obj")  # a device
    os.symlink("nowhere.obj", m / "broken.stl")  # a broken link
    os.mkfifo(m / "fifo.obj")  # opening it would block
    (m / "folder.obj").mkdir()  # a folder with a mesh suffix is walked, not listed
    (m / "self").mkdir()
    os.symlink("../self", m / "self" / "again")
    if not file_loop:
        return ["broken", "fifo", "null"]
    os.symlink("y.obj", m / "x.obj")  # a file loop
    os.symlink("x.obj", m / "y.obj")
    return ["broken", "fifo", "null", "x", "y"]


def test_hostile_entries_listed_without_exception(tmp_path):
    m = tmp_path / "m"
    bad = hostile_tree(m)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        items = meshfolder.list_models(m, CHAIRS)
    assert [i.model_id for i in items] == sorted(["good", *bad])
    warned = " ".join(str(w.message) for w in caught)
    assert "symlinked folder" in warned and "loop" in warned and "again" in warned


def test_unreadable_folder_is_a_warning(tmp_path, monkeypatch):
    m = tmp_path / "m"
    write(m, "a/one.obj", "b/two.obj", "c/three.obj")
    real = os.scandir

    def scandir(path="."):
        if Path(path).name == "b":
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    with pytest.warns(UserWarning, match=r"cannot read mesh folder .*b'.*Permission denied"):
        items = meshfolder.list_models(m, CHAIRS)
    assert [i.model_id for i in items] == ["a_one", "c_three"]


def test_entry_whose_type_cannot_be_read_is_not_a_folder():
    """An entry whose stat fails is not walked into (with a mesh suffix it becomes an item)."""

    class Odd:
        name = "odd.obj"

        def is_dir(self, follow_symlinks=True):
            raise OSError(5, "Input/output error")

        def is_symlink(self):
            raise OSError(5, "Input/output error")

    assert meshfolder._is_real_dir(Odd()) is False


def run_hostile(tmp_path: Path, file_loop: bool) -> None:
    m = tmp_path / "m"
    bad = hostile_tree(m, file_loop)
    out = tmp_path / "out"
    result = run_cli("generate", out, "--meshes", m, "--category", "chairs", "--views", "1", *SMALL,
                     timeout=300)
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 1, result.stderr
    assert {r["model_id"] for r in instances(out)} == {"good"}
    lines = [json.loads(l) for l in (out / "failures.jsonl").read_text().splitlines() if l.strip()]
    assert sorted(l["model_id"] for l in lines) == bad


@pytest.mark.blender
def test_hostile_tree_on_the_command_line(tmp_path):
    """Each bad entry (device, broken link, FIFO) is one failures.jsonl line, the good mesh is
    made, exit 1; folder loops are not followed."""
    run_hostile(tmp_path, file_loop=False)


@pytest.mark.blender
def test_file_symlink_loop_on_the_command_line(tmp_path):
    """A symlink loop among the files (x.obj -> y.obj -> x.obj): one failure line each."""
    run_hostile(tmp_path, file_loop=True)


# ---------------------------------------------------------------- our own output


@pytest.mark.parametrize("marker", ["dataset.json", ".partial", ".lock"])
def test_dataset_inside_the_mesh_root_is_not_walked(tmp_path, marker):
    m = tmp_path / "m"
    write(m, "chair.obj")
    ds = m / "out"
    write(ds, ".partial/03001627/x/model.obj", "sources/03001627/y/model.obj")
    if marker == "dataset.json":
        (ds / ".partial").rename(ds / "partial_gone")
        (ds / "dataset.json").write_text(json.dumps({"format": "shapenetcoco-v2", "seed": 0}))
    elif marker == ".lock":
        (ds / ".partial").rename(ds / "partial_gone")
        (ds / ".lock").write_text("")
    with pytest.warns(UserWarning, match="shapenetcoco dataset"):
        found = meshfolder.list_models(m, CHAIRS)
    assert [i.model_id for i in found] == ["chair"]


def test_foreign_dataset_json_is_walked(tmp_path):
    m = tmp_path / "m"
    write(m, "set/chair.obj")
    (m / "set" / "dataset.json").write_text('{"format": "something-else"}')
    assert ids(m) == {"set_chair": "set/chair.obj"}
    (m / "set" / "dataset.json").unlink()
    os.mkfifo(m / "set" / "dataset.json")  # never opened (it would block)
    assert ids(m) == {"set_chair": "set/chair.obj"}


def test_big_dataset_json_is_recognised(tmp_path):
    m = tmp_path / "m"
    write(m, "chair.obj", "out/sources/a/model.obj")
    (m / "out" / "dataset.json").write_text('{"format": "shapenetcoco-v2", "pad": "' + "x" * (5 << 20) + '"}')
    assert ids(m) == {"chair": "chair.obj"}


def test_mesh_root_that_is_a_dataset_is_refused(tmp_path):
    m = tmp_path / "m"
    write(m, "sources/03001627/a/model.obj")
    (m / ".lock").write_text("")
    with pytest.raises(ArgError, match="--meshes: .* is a shapenetcoco dataset"):
        find_items(SourceOptions(meshes=m, category="chairs", categories="", seed=0))


# ---------------------------------------------------------------- ShapeNet


def test_shapenet_listing_survives_hostile_entries(tmp_path, monkeypatch):
    root = tmp_path / "ShapeNetCore"
    syn = root / CARS.synset
    write(syn, "aaa/model.obj", "bbb/models/model_normalized.obj")
    (syn / "ccc").mkdir()
    os.symlink("model.obj", syn / "ccc" / "model.obj")  # a loop: listed, refused when prepared
    (syn / "ddd").mkdir()
    os.symlink("/dev/null", syn / "ddd" / "model.obj")  # a device: listed, refused when prepared
    (syn / "eee" / "models").mkdir(parents=True)
    os.symlink("nowhere", syn / "eee" / "models" / "model_normalized.obj")
    write(syn, "eee/model.obj")  # a regular file of the other layout is preferred
    os.symlink(".", syn / "loop")  # a symlinked folder: skipped with a warning
    os.symlink("self", syn / "self")  # a link to itself
    (syn / "bad id").mkdir()
    write(syn, "bad id/model.obj")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert shapenet.detect_version(root, [CARS.synset]) == "mixed"
        items = shapenet.list_models(root, CARS)
    found = {i.model_id: (i.version, i.path.relative_to(syn).as_posix()) for i in items}
    assert found == {"aaa": ("v1", "aaa/model.obj"), "bbb": ("v2", "bbb/models/model_normalized.obj"),
                     "ccc": ("v1", "ccc/model.obj"), "ddd": ("v1", "ddd/model.obj"),
                     "eee": ("v1", "eee/model.obj")}
    warned = " ".join(str(w.message) for w in caught)
    assert "loop" in warned and "bad id" in warned

    real = os.scandir

    def scandir(path="."):
        if Path(path) == syn:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    with pytest.warns(UserWarning, match="cannot read ShapeNet folder"):
        assert shapenet.list_models(root, CARS) == []
    with pytest.raises(shapenet.ShapeNetError):
        shapenet.detect_version(root, [CARS.synset])
