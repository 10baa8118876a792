"""Category names and split files held to one standard: each is used or refused, and said.

- ShapeNet names: every WordNet name of ShapeNetCore's 55 synsets (the shipped taxonomy, and
  a ``--shapenet`` root's own ``taxonomy.json`` first) is a category of ``--categories``; the
  13 table categories keep their names, aliases and COCO names; an unknown name is refused
  with the nearest names; a root's ``taxonomy.json`` that cannot be used is a warning.
- ``--category`` (and the other one-value category and split options) given twice is refused.
- A ``--categories-file`` entry giving a table category new COCO names keeps its synset.
- A ``--split-file``: the instances it leaves out and the ids ``--limit`` cut are said; a model
  under its bare id and its full key in two splits is refused.

Refusals: exit 2, one stderr line, no traceback, nothing around changed. Pure Python (the CLI
stops before rendering) except the one camera render, marked blender.
"""

from __future__ import annotations

import json
import os
import warnings

import pytest
import trimesh

from conftest import SMALL, instances, run_cli
from shapenetcoco.errors import ArgError, UserError
from shapenetcoco.sources import catalog
from shapenetcoco.sources.select import SourceOptions, find_items, select
from test_json_inputs import DEEP, invoke, one_line, tree_digest

CAMERA, WASHER, MOTORCYCLE = "02942699", "04554684", "03790512"
TABLE = json.loads((catalog.MANIFESTS / "categories.json").read_text())["categories"]


def shapenet_root(root, models: dict[str, list[str]]):
    """A ShapeNetCore v2 layout: ``root/<synset>/<id>/models/model_normalized.obj``, a box each."""
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.8))
    for synset, model_ids in models.items():
        for model_id in model_ids:
            folder = root / synset / model_id / "models"
            folder.mkdir(parents=True)
            box.export(str(folder / "model_normalized.obj"))
    return root


def quiet_find(**options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return find_items(SourceOptions(seed=0, **options))


class Stop(UserError):
    """Raised in place of the driver: the CLI has said everything it says before a render."""


@pytest.fixture
def stop_before_render(monkeypatch):
    """generate runs its selection, prints its warnings, then stops with one error line (exit
    2) where it would start the driver: nothing is rendered and OUT is not made."""
    def refuse(*args, **kwargs):
        raise Stop("stopped before rendering (test)")

    monkeypatch.setattr("shapenetcoco.pipeline.driver.Generator", refuse)


def stderr_lines(result) -> list[str]:
    assert "Traceback" not in result.stderr, result.stderr
    return result.stderr.strip().splitlines()


# ---------------------------------------------------------------- 1. ShapeNet names


@pytest.mark.parametrize("name, synset", [("camera", CAMERA), ("washer", WASHER), ("motorcycle", MOTORCYCLE),
                                          ("Photographic Camera", CAMERA), ("washing machine", WASHER),
                                          ("trash bin", "02747177"), ("ashcan", "02747177"), ("bike", MOTORCYCLE)])
def test_every_shapenet_name_is_a_category(name, synset):
    cat = catalog.resolve_category(name)
    assert cat.synset == synset and cat.id_kind == "synset" and not cat.builtin
    entry = next(e for e in catalog.shapenet_taxonomy() if e.synset == synset)
    assert cat.name == entry.names[0] and cat.aliases == entry.names[1:]


def test_the_shipped_taxonomy_is_shapenetcores_55_synsets():
    taxonomy = catalog.shapenet_taxonomy()
    assert len(taxonomy) == 55 and len({e.synset for e in taxonomy}) == 55
    by_id = {e.synset: e.names for e in taxonomy}
    assert by_id["02691156"] == ("airplane", "aeroplane", "plane")
    assert by_id["04530566"] == ("vessel", "watercraft") and by_id["03211117"] == ("display", "video display")
    table_names = {n.lower() for c in catalog.categories().values() for n in (c.name, *c.aliases)}
    for entry in taxonomy:  # every name reaches its synset, unless the table claims it ("phone")
        for name in entry.names:
            assert catalog.resolve_category(name).synset == entry.synset or name in table_names, name


@pytest.mark.parametrize("table_entry", TABLE, ids=[c["name"] for c in TABLE])
def test_the_table_categories_keep_their_names_and_records(table_entry):
    """Each of the 13 is the table's category by its name, aliases and synset, and by every
    ShapeNet name of its synset: records carry no id_kind, as before."""
    expected = catalog.Category(table_entry["name"], table_entry["synset"], tuple(table_entry["aliases"]),
                                tuple(table_entry["coco_names"]))
    entry = next(e for e in catalog.shapenet_taxonomy() if e.synset == expected.synset)
    for name in (expected.name, *expected.aliases, expected.synset, *entry.names):
        cat = catalog.resolve_category(name)
        if name == "phone":  # earphone's name too; the table's telephones keep it
            assert cat.name == "telephones"
            continue
        assert cat == expected and cat.builtin and catalog.record_fields(cat) == {}, name


def test_shapenet_names_pick_their_folders(tmp_path):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["c1"], WASHER: ["w1"], MOTORCYCLE: ["m1"]})
    items, cats, _ = quiet_find(shapenet=str(root), categories="camera,washer,motorcycle")
    assert [i.key for i in items] == [f"{CAMERA}/c1", f"{WASHER}/w1", f"{MOTORCYCLE}/m1"]
    assert [(c.name, c.id_kind) for c in cats] == [("camera", "synset"), ("washer", "synset"),
                                                    ("motorcycle", "synset")]
    items, _, _ = quiet_find(shapenet=[f"camera={root}", f"washing machine={root}"], categories="camera,washer")
    assert {i.synset for i in items} == {CAMERA, WASHER}
    items, cats, _ = quiet_find(shapenet=str(root), categories=CAMERA)  # a bare synset: named by it, as before
    assert [(c.name, c.synset) for c in cats] == [(CAMERA, CAMERA)]


def test_a_roots_own_taxonomy_is_read_first(tmp_path):
    """ShapeNet's format: a list of {synsetId, name, children, numInstances}; the top-level
    synsets (no entry's child) are categories, before the shipped names."""
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {"99999999": ["g1"], CAMERA: ["c1"]})
    (root / "taxonomy.json").write_text(json.dumps([
        {"synsetId": "99999999", "name": "gizmo,widget", "children": ["99999998"], "numInstances": 1},
        {"synsetId": "99999998", "name": "small gizmo", "children": [], "numInstances": 1}]))
    items, cats, _ = quiet_find(shapenet=str(root), categories="widget,camera")
    assert [i.key for i in items] == ["99999999/g1", f"{CAMERA}/c1"] and cats[0].name == "gizmo"
    with pytest.raises(ArgError, match="unknown category 'small gizmo'"):  # a child has no folder
        quiet_find(shapenet=str(root), categories="small gizmo")


@pytest.mark.parametrize("name, near", [("camra", "camera"), ("washr", "washer"), ("motorcyle", "motorcycle"),
                                        ("chiars", "chairs")])
def test_an_unknown_name_is_refused_with_the_nearest(tmp_path, name, near):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["c1"]})
    before = tree_digest(tmp_path)
    line = one_line(invoke("generate", tmp_path / "out", "--shapenet", root, "--categories", f"cars,{name}",
                           "--no-progress"), 2, "--categories", f"unknown category {name!r}", "did you mean", near)
    assert "--categories-file" in line
    assert tree_digest(tmp_path) == before


def test_an_unknown_name_in_a_shapenet_mapping_is_refused_with_the_nearest(tmp_path):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["c1"]})
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--shapenet", f"camera,washr={root}", "--categories",
                    "camera,washer", "--no-progress"), 2, "--shapenet", "unknown category 'washr'", "washer")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("content, says", [
    (DEEP, "nested deeper"),
    ('{"synsetId": "02942699"}', "expected a JSON list"),
    ('[{"synsetId": "2942699", "name": "camera"}]', "is not a synset id"),
    ('[{"synsetId": "02942699", "name": "camera", "children": ["02942699"]}]', "no top-level synset"),
    ('[{"synsetId": "02942699", "name": "a=b"}]', "without '='"),
    ("fifo", "not a regular file"),
])
def test_a_bad_root_taxonomy_is_one_warning_and_the_shipped_names_serve(tmp_path, content, says):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["c1"]})
    path = root / "taxonomy.json"
    if content == "fifo":
        os.mkfifo(path)  # a plain open() would wait forever
    else:
        path.write_text(content)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        items, _, _ = find_items(SourceOptions(shapenet=str(root), categories="camera"))
    assert [i.key for i in items] == [f"{CAMERA}/c1"]
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and str(path) in messages[0] and says in messages[0], messages
    assert "not used" in messages[0]


def test_a_bad_root_taxonomy_is_one_warning_line_of_generate(tmp_path, stop_before_render):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["c1"]})
    (root / "taxonomy.json").write_text("[1, 2")
    before = tree_digest(tmp_path)
    result = invoke("generate", tmp_path / "out", "--shapenet", root, "--categories", "camera", "--device", "cpu",
                    "--no-progress")
    lines = stderr_lines(result)
    assert result.exit_code == 2 and len(lines) == 2, result.stderr
    assert lines[0].startswith("warning: ") and "taxonomy.json: not valid JSON" in lines[0]
    assert "stopped before rendering" in lines[1]
    assert tree_digest(tmp_path) == before


def test_a_category_without_models_in_its_root_is_said(tmp_path):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["c1"]})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        items, _, _ = find_items(SourceOptions(shapenet=str(root), categories="camera,washer"))
    assert [i.synset for i in items] == [CAMERA]
    assert [str(w.message) for w in caught] == [f"--shapenet: {root / WASHER} is missing: washer has no instances"]


@pytest.mark.blender
def test_categories_camera_renders_shapenets_camera_synset(tmp_path):
    """A real generate: --categories camera takes <root>/02942699/ and records it."""
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {CAMERA: ["cam1"]})
    out = tmp_path / "out"
    run_cli("generate", out, "--shapenet", root, "--categories", "camera", "--variant", "plain", "--views", "1",
            "--workers", "1", *SMALL, check=0)
    (record,) = instances(out)
    assert (record["synset"], record["model_id"], record["category"], record["id_kind"]) == (
        CAMERA, "cam1", "camera", "synset")
    dataset = json.loads((out / "dataset.json").read_text())
    assert dataset["categories"] == {"camera": {"synset": CAMERA, "id_kind": "synset"}}
    assert any(f"{CAMERA}/cam1" in line for line in (out / "splits" / f"{record['split']}.txt").read_text().split())


# ---------------------------------------------------------------- 2. one-value options given twice


@pytest.mark.parametrize("source, twice, says", [
    ("meshes", ["--category", "mugs", "--category", "cups"], "'mugs', 'cups'"),
    ("bop", ["--category", "ycbv", "--category", "tless"], "one category"),
    ("meshes", ["--category", "mugs", "--category", "mugs"], "given 2 times"),
    ("shapenet", ["--categories", "cars", "--categories", "camera"], "comma-separated"),
    ("shapenet", ["--split-file", "S", "--split-file", "S"], "one file"),
    ("shapenet", ["--split", "1,0,0", "--split", "0,1,0"], "given 2 times"),
])
def test_a_one_value_option_given_twice_is_refused(tmp_path, source, twice, says):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(str(meshes / "a.ply"))
    models = tmp_path / "ycbv" / "models"
    models.mkdir(parents=True)
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {"02958343": ["k1"]})
    (tmp_path / "s.txt").write_text("train k1\n")
    where = {"meshes": ["--meshes", meshes], "bop": ["--bop", tmp_path / "ycbv"], "shapenet": ["--shapenet", root]}
    args = [tmp_path / "s.txt" if a == "S" else a for a in twice]
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", *where[source], *args, "--no-progress"), 2,
             f"{twice[0]}: given 2 times", says)
    assert tree_digest(tmp_path) == before


def test_a_one_value_option_given_once_or_not_at_all_is_used(tmp_path):
    from shapenetcoco import cli

    ctx = cli.generate.make_context("generate", ["OUT", "--category", "mugs", "--split", "1,0,0"])
    assert ctx.params["category"] == "mugs" and ctx.params["split_text"] == "1,0,0"
    ctx = cli.generate.make_context("generate", ["OUT"])
    assert ctx.params["category"] is None and ctx.params["categories"] == "cars,chairs,airplanes"
    assert ctx.params["split_text"] == "0.8,0.1,0.1" and ctx.params["split_file"] is None


# ---------------------------------------------------------------- 3. a table category in --categories-file


@pytest.mark.parametrize("entry, table_name, given", [
    ({"name": "cars", "coco_names": ["car", "truck"]}, "cars", "cars"),
    ({"name": "cars", "coco_names": ["car", "truck"]}, "cars", "car"),      # the table's alias: the file's entry
    ({"name": "Sofas", "coco_names": ["couch"], "aliases": ["settee"]}, "sofas", "settee"),
    ({"name": "couch", "coco_names": ["couch"]}, "sofas", "couch"),         # named by a table alias
])
def test_a_table_category_takes_new_coco_names_without_its_synset(tmp_path, entry, table_name, given):
    synset = catalog.categories()[table_name].synset
    cats_file = tmp_path / "cats.json"
    cats_file.write_text(json.dumps({"categories": [entry]}))
    (cat,) = catalog.load_categories_file(cats_file)
    assert (cat.synset, cat.id_kind, cat.coco_names) == (synset, "synset", tuple(entry["coco_names"]))
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {synset: ["k1"]})
    items, cats, _ = quiet_find(shapenet=str(root), categories=given, categories_file=cats_file)
    assert [i.key for i in items] == [f"{synset}/k1"] and cats == [cat]
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(str(meshes / "a.ply"))
    items, cats, _ = quiet_find(meshes=meshes, category=given, categories_file=cats_file)
    assert [i.key for i in items] == [f"{synset}/a"] and cats == [cat]


@pytest.mark.parametrize("entry, says", [
    ({"name": "cars", "synset": "03797390"}, "cars has the synset 02958343"),
    ({"name": "mugs", "synset": "02958343"}, "02958343 is the synset of cars"),
])
def test_a_table_category_still_keeps_its_synset(tmp_path, entry, says):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(str(meshes / "a.ply"))
    cats_file = tmp_path / "cats.json"
    cats_file.write_text(json.dumps([entry]))
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--meshes", meshes, "--category", entry["name"],
                    "--categories-file", cats_file, "--no-progress"), 2, "--categories-file", "cats.json", says)
    assert tree_digest(tmp_path) == before


# ---------------------------------------------------------------- 4. split files


def split_selection(tmp_path, text: str, limit=None, models=("a", "b", "c")):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {"02958343": list(models)})
    split = tmp_path / "split.txt"
    split.write_text(text)
    return select(SourceOptions(shapenet=str(root), categories="cars", limit=limit), backgrounds="white",
                  split_text="0.8,0.1,0.1", split_file=split)


@pytest.mark.parametrize("text", ["train a\nval 02958343/b\n", "[train]\na\n[val]\n02958343/b\n"])
def test_a_split_file_listing_some_instances_says_so(tmp_path, text):
    chosen = split_selection(tmp_path, text)
    assert [i.model_id for i in chosen.items] == ["a", "b"]
    assert chosen.split_of == {"02958343/a": "train", "02958343/b": "val"}
    (note,) = chosen.warnings
    assert note.startswith("warning: --split-file lists 2 of the 3 instances found; the other 1 ")
    assert "not rendered (first: 02958343/c)" in note


def test_a_split_file_listing_every_instance_says_nothing(tmp_path):
    chosen = split_selection(tmp_path, "train a\nval b\ntest 02958343/c\n")
    assert len(chosen.items) == 3 and chosen.warnings == []


def test_generate_prints_what_a_split_file_leaves_out(tmp_path, stop_before_render):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {"02958343": ["a", "b", "c"]})
    split = tmp_path / "split.txt"
    split.write_text("train a\ntrain nobody\n")
    before = tree_digest(tmp_path)
    result = invoke("generate", tmp_path / "out", "--shapenet", root, "--categories", "cars", "--split-file", split,
                    "--device", "cpu", "--no-progress")
    lines = stderr_lines(result)
    assert result.exit_code == 2 and len(lines) == 3, result.stderr
    assert "lists 1 of the 3 instances found; the other 2" in lines[0] and "02958343/b" in lines[0]
    assert "1 id(s) not among the instances found (first: nobody)" in lines[1]
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("text, line, first, second", [
    ("train a\nval 02958343/a\n", 2, "02958343/a (val)", "a (train)"),
    ("val 02958343/a\ntrain b\ntest a\n", 3, "a (test)", "02958343/a (val)"),
    ("[train]\n02958343/a\n[test]\na\n", 4, "a (test)", "02958343/a (train)"),
])
def test_one_model_under_its_bare_id_and_full_key_in_two_splits_is_refused(tmp_path, text, line, first, second):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {"02958343": ["a", "b"]})
    split = tmp_path / "split.txt"
    split.write_text(text)
    before = tree_digest(tmp_path)
    message = one_line(invoke("generate", tmp_path / "out", "--shapenet", root, "--categories", "cars",
                              "--split-file", split, "--no-progress"), 2, "--split-file", f"split.txt:{line}: ",
                       first, second)
    assert "one split" in message
    assert tree_digest(tmp_path) == before


def test_one_model_under_both_ids_in_one_split_is_fine(tmp_path):
    chosen = split_selection(tmp_path, "train a\ntrain 02958343/a\nval b\nval c\n")
    assert chosen.split_of == {"02958343/a": "train", "02958343/b": "val", "02958343/c": "val"}


@pytest.mark.parametrize("text, count, first", [("train a\nval b\ntest zzz\n", 1, "b"),
                                                ("train 02958343/a\nval 02958343/c\ntest b\ntest zzz\n", 2,
                                                 "02958343/c")])
def test_ids_cut_by_limit_are_said_to_be_cut(tmp_path, text, count, first):
    chosen = split_selection(tmp_path, text, limit=1)
    assert [i.model_id for i in chosen.items] == ["a"]
    notes = chosen.warnings
    assert len(notes) == 2, notes
    assert f"names {count} id(s) that --limit 1 cut (first: {first}); they are not rendered" in notes[0]
    assert "raise --limit" in notes[0]
    assert "not among the instances found (first: zzz)" in notes[1]


@pytest.mark.parametrize("text", ["val b\ntest c\n", "[test]\n02958343/c\n"])
def test_a_split_file_naming_only_ids_the_limit_cut_is_refused_saying_so(tmp_path, text):
    root = shapenet_root(tmp_path / "ShapeNetCore.v2", {"02958343": ["a", "b", "c"]})
    split = tmp_path / "split.txt"
    split.write_text(text)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--shapenet", root, "--categories", "cars", "--limit", "1",
                    "--split-file", split, "--no-progress"), 2,
             "--split-file: names none of the 1 instances found (--limit 1)", "that --limit cut", "raise --limit")
    assert tree_digest(tmp_path) == before
