"""Your own objects (README "Your own objects", docs/own_objects.md): any category for a mesh
folder (``--category NAME``, ``NAME=SYNSET``, ``--categories-file``), a BOP dataset's models
(``--bop DIR``, millimetres, ``--per-object``), and the model-space coordinates of a view.

The argument and parsing tests run without Blender; the ones that render are marked ``blender``
(small images, 1-2 views). The generate command is named through ``cli.generate.name`` so that
conftest's module scan leaves the fast tests in the fast run.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import SMALL, cli_error, instances, run_cli
from shapenetcoco.sources import catalog
from shapenetcoco import cli
from shapenetcoco.dataset import contract
from shapenetcoco.errors import ArgError
from shapenetcoco.sources.select import SourceOptions, find_items, open_backgrounds

GEN = cli.generate.name
BOX = ("v -0.5 -0.3 -0.4\nv 0.5 -0.3 -0.4\nv 0.5 0.3 -0.4\nv -0.5 0.3 -0.4\n"
       "v -0.5 -0.3 0.4\nv 0.5 -0.3 0.4\nv 0.5 0.3 0.4\nv -0.5 0.3 0.4\n"
       "f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\n"
       "f 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n")
COLOURS = {1: (40, 160, 60), 2: (200, 60, 30)}


def write_bop_ply(path: Path, mesh: trimesh.Trimesh, colour) -> None:
    """An ASCII PLY as the BOP toolkit writes them: x y z, nx ny nz, red green blue per vertex."""
    v, n = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}",
             *(f"property float {a}" for a in ("x", "y", "z", "nx", "ny", "nz")),
             *(f"property uchar {c}" for c in ("red", "green", "blue")),
             f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{x:.6f}" for x in (*p, *q)) + " " + " ".join(map(str, colour)) for p, q in zip(v, n)]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")


def bop_tree(root: Path, folder: str = "models") -> Path:
    """A BOP dataset in millimetres: a mug-sized cylinder (diagonal ~150 mm) and a box
    (150 x 80 x 60 mm), each with its vertex colour, and their models_info.json."""
    models = root / folder
    models.mkdir(parents=True)
    shapes = {1: trimesh.creation.cylinder(radius=40.0, height=95.0, sections=24),
              2: trimesh.creation.box(extents=(150.0, 80.0, 60.0))}
    info = {}
    for obj_id, mesh in shapes.items():
        mesh.apply_translation((5.0, -3.0, 20.0))  # BOP models need not be centred
        write_bop_ply(models / f"obj_{obj_id:06d}.ply", mesh, COLOURS[obj_id])
        lo, hi = mesh.bounds
        info[str(obj_id)] = {"diameter": float(np.linalg.norm(hi - lo)),
                             **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
                             **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")}}
    (models / "models_info.json").write_text(json.dumps(info, indent=1))
    return root


# ---------------------------------------------------------------- categories (no Blender)


def test_any_name_gets_a_stable_folder():
    cars = catalog.category_for("car")  # a name of the table keeps its synset and COCO names
    assert (cars.name, cars.synset, cars.builtin) == ("cars", "02958343", True) and "truck" in cars.coco_names
    assert catalog.category_for("cars=02958343") == cars
    mug = catalog.category_for("mug")
    assert (mug.name, mug.synset, mug.id_kind, mug.builtin) == ("mug", "mug", "slug", False)
    assert catalog.category_for("Coffee Mugs!").synset == "coffee_mugs"
    assert catalog.category_for("Bücher").synset == "bucher"
    given = catalog.category_for("mug=03797390")
    assert (given.name, given.synset, given.id_kind) == ("mug", "03797390", "synset")
    bare = catalog.category_for("03797390")  # the message always said "or a synset id"
    assert (bare.name, bare.synset, bare.id_kind) == ("03797390", "03797390", "synset")
    assert catalog.record_fields(cars) == {} and catalog.record_fields(mug) == {"id_kind": "slug"}


@pytest.mark.parametrize("text, needle", [
    ("cars=03797390", "cars has the synset 02958343, not 03797390"),
    ("mug=02958343", "02958343 is the synset of cars"),
    ("mug=abc", "'abc' after '=' is not a synset id"),
    ("☕", "no letter or digit"),
    ("=03797390", "names no category"),
])
def test_category_refusals(tmp_path, text, needle):
    meshes = tmp_path / "m"
    meshes.mkdir()
    (meshes / "a.obj").write_text(BOX)
    line = cli_error(GEN, tmp_path / "out", "--meshes", meshes, "--category", text)
    assert line.startswith(f"shapenetcoco {GEN}: error: --category: ") and needle in line, line


def test_categories_file_adds_names_aliases_and_coco_exclusions(tmp_path):
    cats = tmp_path / "cats.json"
    cats.write_text(json.dumps({"categories": [
        {"name": "mugs", "synset": "03797390", "aliases": ["mug", "cup"], "coco_names": ["cup"]},
        {"name": "toys", "coco_names": ["teddy bear"], "_comment": "no synset: a slug"}]}))
    meshes = tmp_path / "m"
    meshes.mkdir()
    (meshes / "a.obj").write_text(BOX)
    items, found, source = find_items(SourceOptions(meshes=meshes, category="cup", categories="cars",
                                                    categories_file=cats))
    assert [i.key for i in items] == ["03797390/a"] and items[0].id_kind == "synset"
    assert (found[0].name, found[0].coco_names) == ("mugs", ("cup",))
    assert source == {"kind": "meshes", "root": str(meshes), "category": "mugs", "synset": "03797390",
                      "id_kind": "synset", "up": "y", "front": "-z"}
    toys = find_items(SourceOptions(meshes=meshes, category="toys", categories="cars", categories_file=cats))[1][0]
    assert (toys.synset, toys.id_kind) == ("toys", "slug")
    # --coco-annotations avoids the photos that show the file's COCO names
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        Image.fromarray(np.full((40, 48, 3), 60 * k, np.uint8)).save(photos / f"{k}.jpg")
    ann = tmp_path / "instances.json"
    ann.write_text(json.dumps({"images": [{"id": k, "file_name": f"{k}.jpg"} for k in range(3)],
                               "annotations": [{"id": 0, "image_id": 1, "category_id": 47}],
                               "categories": [{"id": 47, "name": "cup"}, {"id": 88, "name": "teddy bear"}]}))
    sources = open_backgrounds(str(photos), ann, found)
    assert sources["mugs"].files == ["0.jpg", "2.jpg"]


@pytest.mark.parametrize("content, needle", [
    ("{", "not valid JSON (line 1"),
    ("[]", "expected {\"categories\""),
    ('[{"name": "mugs", "synset": "123"}]', "'mugs': 'synset' '123' is not a synset id"),
    ('[{"name": "mugs", "coco_name": ["cup"]}]', "entry 1: unknown key 'coco_name'"),
    ('[{"name": ""}]', "entry 1: 'name' must be a non-empty string"),
    ('[{"name": "mugs", "aliases": "cup"}]', "'aliases' must be a list of non-empty strings"),
    ('[{"name": "mugs"}, {"name": "cups", "aliases": ["mugs"]}]', "'mugs' is also used by 'mugs'"),
    ('[{"name": "cars", "synset": "03797390"}]', "cars has the synset 02958343 in manifests/categories.json"),
    ('[{"name": "autos", "synset": "02958343"}]', "02958343 is the synset of cars"),
])
def test_bad_categories_file_is_one_line_naming_it(tmp_path, content, needle):
    cats = tmp_path / "cats.json"
    cats.write_text(content)
    line = cli_error(GEN, tmp_path / "out", "--categories-file", cats)
    assert line.startswith(f"shapenetcoco {GEN}: error: --categories-file: {cats}") and needle in line, line


def test_missing_categories_file(tmp_path):
    line = cli_error(GEN, tmp_path / "out", "--categories-file", tmp_path / "nope.json")
    assert line == f"shapenetcoco {GEN}: error: --categories-file: {tmp_path / 'nope.json'} is not a file"


def test_categories_file_and_bare_synsets_serve_shapenet(tmp_path):
    root = tmp_path / "ShapeNetCore.v2"
    mesh = root / "03797390" / "m1" / "models" / "model_normalized.obj"
    mesh.parent.mkdir(parents=True)
    mesh.write_text(BOX)
    items, cats, _ = find_items(SourceOptions(shapenet=str(root), categories="03797390", seed=0))
    assert [i.key for i in items] == ["03797390/m1"] and items[0].id_kind == "synset"
    cats_file = tmp_path / "cats.json"
    cats_file.write_text('[{"name": "mugs", "synset": "03797390"}]')
    items, cats, _ = find_items(SourceOptions(shapenet=[f"mugs={root}"], categories="mugs", categories_file=cats_file))
    assert [(i.category, i.key) for i in items] == [("mugs", "03797390/m1")]
    with pytest.raises(ArgError, match="--categories: unknown category 'mugs'.*--categories-file"):
        find_items(SourceOptions(shapenet=str(root), categories="mugs", seed=0))


# ---------------------------------------------------------------- BOP (no Blender)


def test_bop_layouts(tmp_path):
    ycbv = bop_tree(tmp_path / "ycbv")
    items, cats, source = find_items(SourceOptions(categories="cars", seed=0, bop=ycbv))
    assert [i.key for i in items] == ["ycbv/obj_000001", "ycbv/obj_000002"]
    assert [(c.name, c.synset, c.id_kind) for c in cats] == [("ycbv", "ycbv", "slug")]
    assert source == {"kind": "bop", "root": str(ycbv), "models": "models", "dataset": "ycbv", "units": "mm",
                      "category": "ycbv", "synset": "ycbv", "id_kind": "slug", "up": "y", "front": "-z"}
    # models/ is read before models_eval/; a models folder itself names the dataset by its parent
    bop_tree(ycbv, "models_eval")
    assert find_items(SourceOptions(categories="cars", seed=0, bop=ycbv))[2]["models"] == "models"
    items, cats, source = find_items(SourceOptions(categories="cars", limit=1, seed=0, bop=ycbv / "models_eval"))
    assert [i.key for i in items] == ["ycbv/obj_000001"] and source["models"] == "."  # --limit 1
    per = find_items(SourceOptions(categories="cars", seed=0, bop=ycbv, per_object=True))
    assert [i.key for i in per[0]] == ["ycbv_obj_000001/obj_000001", "ycbv_obj_000002/obj_000002"]
    assert per[2]["per_object"] is True and "category" not in per[2]
    mugs = find_items(SourceOptions(category="mugs=03797390", categories="cars", seed=0, bop=ycbv))
    assert {i.key for i in mugs[0]} == {"03797390/obj_000001", "03797390/obj_000002"}


def test_bop_sizes_are_compared_with_the_meshes(tmp_path):
    """A model whose file disagrees with models_info.json (here: stored in metres, listed in
    millimetres) is still made, with a warning naming both sizes; agreeing models get none."""
    from shapenetcoco.meshes import prepare

    root = bop_tree(tmp_path / "ycbv")
    box = root / "models" / "obj_000002.ply"
    items = find_items(SourceOptions(categories="cars", seed=0, bop=root))[0]
    assert [prepare.prepare(i, tmp_path / f"w{n}", None).warnings for n, i in enumerate(items)] == [(), ()]
    metres = trimesh.creation.box(extents=(0.150, 0.080, 0.060))
    write_bop_ply(box, metres, COLOURS[2])
    for n, up in enumerate(("y", "z")):  # compared in the file's axes, whatever --up
        items = find_items(SourceOptions(categories="cars", seed=0, bop=root, up=up))[0]
        warnings = prepare.prepare(items[1], tmp_path / f"m{n}", None).warnings
        assert warnings == (f"the mesh spans 0.15 x 0.08 x 0.06 but {root / 'models' / 'models_info.json'} "
                            "(object 2, mm) declares 150 x 80 x 60 (1000 times the mesh): the records give the "
                            "declared units; check the file's units",), warnings
    # without size_x/y/z the diagonal is held to the diameter: [D, sqrt(3) D]
    diagonal = float(np.linalg.norm((0.150, 0.080, 0.060)))  # 0.1803: a box's diameter
    assert prepare.size_mismatch(metres.vertices, 1000 * diagonal, None, "x").startswith(
        "the mesh spans 0.15 x 0.08 x 0.06 but x declares diameter 180.3 (1000 times")
    assert prepare.size_mismatch(metres.vertices, diagonal, None, "x") is None
    assert prepare.size_mismatch(metres.vertices, diagonal / 3 ** 0.5, None, "x") is None
    assert prepare.size_mismatch(metres.vertices, diagonal / 1.8, None, "x") is not None
    assert prepare.size_mismatch(metres.vertices, diagonal * 1.05, None, "x") is not None
    # the same size along other axes: not a unit problem
    assert prepare.size_mismatch(metres.vertices, diagonal, (0.08, 0.15, 0.06), "x") == (
        "the mesh spans 0.15 x 0.08 x 0.06 but x declares 0.08 x 0.15 x 0.06: the sides differ (axes swapped, or "
        "another model than the one listed?)")


@pytest.mark.parametrize("case, needle", [
    ("no_info", "{root}/models/models_info.json is missing"),
    ("bad_json", "{root}/models/models_info.json: not valid JSON (line 1"),
    ("bad_key", "{root}/models/models_info.json: key 'obj_1' is not an object id"),
    ("digit_key", "{root}/models/models_info.json: key '\u00b2' is not an object id"),
    ("wide_key", "{root}/models/models_info.json: key '\uff11' is not an object id"),
    ("no_diameter", "{root}/models/models_info.json: object 1 has no positive 'diameter'"),
    ("not_object", "{root}/models/models_info.json: expected an object of object ids"),
    ("no_model", "{root}/models/obj_000002.ply is missing (object 2 of {root}/models/models_info.json)"),
    ("empty", "{root} holds no models/ or models_eval/ folder and no models_info.json"),
    ("missing", "{root} is not a folder"),
])
def test_bad_bop_tree_is_one_line_naming_the_path(tmp_path, case, needle):
    root = tmp_path / "ds"
    if case != "missing":
        root.mkdir()
    if case not in ("empty", "missing"):
        bop_tree(root)
    info = root / "models" / "models_info.json"
    if case == "no_info":
        info.unlink()
    elif case == "bad_json":
        info.write_text('{"1": ')
    elif case == "bad_key":
        info.write_text('{"obj_1": {"diameter": 10}}')
    elif case == "digit_key":  # a digit to str.isdigit, not to int()
        info.write_text('{"\u00b2": {"diameter": 10}}')
    elif case == "wide_key":  # a full-width 1: int() reads it, an object id is ASCII
        info.write_text('{"\uff11": {"diameter": 10}}')
    elif case == "no_diameter":
        info.write_text('{"1": {"min_x": 0}}')
    elif case == "not_object":
        info.write_text("[1, 2]")
    elif case == "no_model":
        (root / "models" / "obj_000002.ply").unlink()
    line = cli_error(GEN, tmp_path / "out", "--bop", root)
    assert line.startswith(f"shapenetcoco {GEN}: error: --bop: " + needle.format(root=root)), line


@pytest.mark.parametrize("args, line", [
    (["--bop", "BOP", "--meshes", "BOP"], "--bop: give only one of --bop, --meshes and --shapenet (got --bop and "
                                          "--meshes)"),
    (["--bop", "BOP", "--shapenet", "BOP"], "--bop: give only one of --bop, --meshes and --shapenet (got --bop "
                                            "and --shapenet)"),
    (["--per-object"], "--per-object: only with --bop"),
    (["--bop", "BOP", "--per-object", "--category", "x"],
     "--category: not with --per-object (each object is its own category, ds_obj_NNNNNN)"),
])
def test_bop_option_combinations(tmp_path, args, line):
    root = bop_tree(tmp_path / "ds")
    args = [str(root) if a == "BOP" else a for a in args]
    assert cli_error(GEN, tmp_path / "out", *args) == f"shapenetcoco {GEN}: error: {line}"


# ---------------------------------------------------------------- rendered (Blender)


def verify_json(out: Path, tmp_path: Path) -> dict:
    report = tmp_path / f"{out.name}_report.json"
    result = run_cli("verify", out, "--json", report, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(report.read_text())


@pytest.mark.blender
@pytest.mark.parametrize("category, folder, kind", [("mug", "mug", "slug"), ("mug=03797390", "03797390", "synset")])
def test_mesh_folder_of_any_category(tmp_path, category, folder, kind):
    meshes = tmp_path / "my_mugs"
    meshes.mkdir()
    (meshes / "tall.obj").write_text(BOX)
    out = tmp_path / "out"
    run_cli(GEN, out, "--meshes", meshes, "--category", category, "--variant", "plain", "--views", "1", *SMALL,
            check=0)
    verify_json(out, tmp_path)
    (record,) = instances(out)
    assert (record["category"], record["synset"], record["id_kind"]) == ("mug", folder, kind)
    assert (out / record["split"] / folder / "tall" / contract.frame_name(0, contract.LAYERS.suffix)).is_file()
    assert all((out / split / folder).is_dir() for split in contract.SPLITS)
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["categories"] == {"mug": {"synset": folder, "id_kind": kind}}
    assert {k: meta["config"]["source"][k] for k in ("category", "synset", "id_kind")} == \
        {"category": "mug", "synset": folder, "id_kind": kind}


@pytest.mark.blender
def test_bop_dataset_in_millimetres(tmp_path):
    ycbv = bop_tree(tmp_path / "ycbv")
    out = tmp_path / "out"
    args = [GEN, out, "--bop", ycbv, "--variant", "plain", "--views", "2", *SMALL]
    run_cli(*args, check=0)
    report = verify_json(out, tmp_path)
    records = {r["model_id"]: r for r in instances(out)}
    assert set(records) == {"obj_000001", "obj_000002"}
    for obj_id, (model_id, record) in enumerate(sorted(records.items()), 1):
        key = contract.record_key(record)
        assert report["instances"][key]["chamfer_x100"] is not None  # the Chamfer check found the PLY
        assert record["source"] == {"kind": "bop", "root": str(ycbv), "path": f"models/{model_id}.ply",
                                    "object_id": obj_id, "units": "mm", "up": "y", "front": "-z"}
        assert (record["category"], record["synset"], record["id_kind"]) == ("ycbv", "ycbv", "slug")
        assert 100 < record["nocs"]["diagonal"] < 300  # millimetres, as the file
        folder = out / record["split"] / "ycbv" / model_id
        # the vertex colour is the peeled albedo; the object coordinates are the file's, in mm
        mask = np.asarray(Image.open(contract.frame_path(folder, 0, contract.NOCS_00))).min(-1) < 255
        peel = np.asarray(Image.open(contract.frame_path(folder, 0, contract.COLOR_01)))[mask]
        assert np.abs(np.median(peel, axis=0) - COLOURS[obj_id]).max() <= 3
        points = contract.object_coordinates(contract.load_view(folder, 0), hit="last")
        points = points[np.isfinite(points).all(-1)]
        mesh = trimesh.load(str(ycbv / "models" / f"{model_id}.ply"), process=False)
        lo, hi = mesh.bounds
        slack = 1e-4 * record["nocs"]["diagonal"]
        assert len(points) > 50 and (points >= lo - slack).all() and (points <= hi + slack).all()
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["config"]["source"]["units"] == "mm" and meta["config"]["source"]["kind"] == "bop"
    again = run_cli(*args, check=0)  # the same command resumes: the recorded sources match
    assert "made 0, skipped 2" in again.stderr


@pytest.mark.blender
def test_bop_per_object_categories(tmp_path):
    ycbv = bop_tree(tmp_path / "ycbv")
    out = tmp_path / "out"
    run_cli(GEN, out, "--bop", ycbv, "--per-object", "--variant", "plain", "--views", "1", *SMALL, check=0)
    verify_json(out, tmp_path)
    records = instances(out)
    assert sorted((r["category"], r["synset"], r["model_id"]) for r in records) == [
        ("ycbv_obj_000001", "ycbv_obj_000001", "obj_000001"), ("ycbv_obj_000002", "ycbv_obj_000002", "obj_000002")]
    meta = json.loads((out / "dataset.json").read_text())
    assert sorted(meta["categories"]) == ["ycbv_obj_000001", "ycbv_obj_000002"]
    assert meta["counts"]["per_category"] == {"ycbv_obj_000001": 1, "ycbv_obj_000002": 1}
    assert all((out / s / c).is_dir() for s in contract.SPLITS for c in meta["categories"])
