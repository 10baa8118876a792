"""Every JSON file a user gives or a dataset holds is read by one bounded reader
(``dataset/jsonfile.py``): too deep, too large, the wrong type or broken, it costs one line
naming the file (exit 2 where generate or merge refuse it; a FAIL line in verify, a line in
preview), never a traceback, and nothing around it changes.

Pure Python, no Blender: every refusal comes before a render.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import trimesh
from click.testing import CliRunner
from PIL import Image

from shapenetcoco import cli
from shapenetcoco.dataset import jsonfile

DEEP = "[" * 100_000 + "]" * 100_000           # RecursionError in a plain json.loads
NESTED = '{"a": ' * 80 + "1" + "}" * 80          # parses, but deeper than MAX_DEPTH


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file below ``root`` (and the folders, as empty names)."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        out[rel] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "dir"
    return out


def invoke(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args])


def one_line(result, code: int, *needles: str) -> str:
    assert result.exit_code == code, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def cube(path: Path) -> Path:
    trimesh.creation.box(extents=(1, 1, 1)).export(str(path))
    return path


# ---------------------------------------------------------------- the reader itself


@pytest.mark.parametrize("text, says", [(DEEP, "nested deeper"), (NESTED, "nested deeper"),
                                        ('{"a": 1', "not valid JSON"), ("[1, 2]", "expected a JSON object"),
                                        (b"\xff\xfe{}", "not UTF-8")])
def test_the_reader_names_the_file_and_the_fault(tmp_path, text, says):
    path = tmp_path / "x.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(jsonfile.JsonFileError) as caught:
        jsonfile.read_json(path, expect=dict)
    assert str(path) in str(caught.value) and says in str(caught.value)


def test_the_reader_is_bounded_in_size_and_refuses_what_is_not_a_file(tmp_path, monkeypatch):
    path = tmp_path / "big.json"
    path.write_text(json.dumps({"k": "x" * 5000}))
    monkeypatch.setitem(jsonfile.LIMITS, "table", 1000)
    with pytest.raises(jsonfile.JsonFileError, match="over the 1000 bytes"):
        jsonfile.read_json(path)
    import os

    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)  # would block a plain open() forever
    with pytest.raises(jsonfile.JsonFileError, match="not a regular file"):
        jsonfile.read_json(fifo)
    assert jsonfile.depth({"a": [1, {"b": []}]}) == 4 and jsonfile.depth(5) == 0


# ---------------------------------------------------------------- generate's inputs


@pytest.mark.parametrize("text", [DEEP, '{"categories": [' * 40 + "]" * 40 + "}"])
def test_categories_file(tmp_path, text):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    cube(meshes / "a.ply")
    cats = tmp_path / "cats.json"
    cats.write_text(text)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--meshes", meshes, "--category", "mugs",
                    "--categories-file", cats, "--no-progress"), 2, "--categories-file", "cats.json")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("text", [DEEP, NESTED])
def test_bop_models_info(tmp_path, text):
    models = tmp_path / "ycbv" / "models"
    models.mkdir(parents=True)
    cube(models / "obj_000001.ply")
    (models / "models_info.json").write_text(text)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--bop", tmp_path / "ycbv", "--no-progress"), 2,
             "models_info.json")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("text", [DEEP, NESTED])
def test_coco_annotations(tmp_path, text):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (64, 64), (90, 40, 20)).save(photos / "a.jpg")
    ann = tmp_path / "instances.json"
    ann.write_text(text)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--backgrounds", photos, "--coco-annotations", ann,
                    "--no-progress"), 2, "instances.json")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("text", [DEEP, "[1, 2, 3]"])
def test_a_photo_folders_licence_table(tmp_path, text):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (64, 64), (90, 40, 20)).save(photos / "a.jpg")
    (photos / "LICENSES.json").write_text(text)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--backgrounds", photos, "--no-progress"), 2, "LICENSES.json")
    assert tree_digest(tmp_path) == before


def dataset_with_record(tmp_path: Path, record_text: str) -> Path:
    """An OUT that looks like ours but whose dataset.json is ``record_text``."""
    out = tmp_path / "out"
    (out / "splits").mkdir(parents=True)
    (out / "manifest.jsonl").write_text("")
    (out / "dataset.json").write_text(record_text)
    return out


@pytest.mark.parametrize("record", [DEEP, json.dumps({"format": "shapenetcoco-v2", "config": [1, 2]})])
def test_generate_on_a_damaged_dataset_json(tmp_path, record):
    out = dataset_with_record(tmp_path, record)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", out, "--limit", "1", "--categories", "cars", "--no-progress"), 2, "dataset.json")
    assert tree_digest(tmp_path) == before, "a refused run left something behind (its .lock?)"


@pytest.mark.parametrize("record", [DEEP, NESTED])
def test_verify_and_preview_on_a_damaged_dataset_json(tmp_path, record):
    out = dataset_with_record(tmp_path, record)
    before = tree_digest(tmp_path)
    result = invoke("verify", out, "--no-progress")
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and "FAIL structure: dataset.json" in result.output, result.output
    assert "nested deeper" in result.output
    shown = invoke("preview", out, "-o", tmp_path / "grid.png")
    assert shown.exit_code in (1, 2) and "Traceback" not in shown.output, shown.output
    assert "dataset.json" in shown.stderr and len(shown.stderr.strip().splitlines()) == 1, shown.stderr
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("record", [DEEP, json.dumps({"format": "shapenetcoco-v2", "config": "none"})])
def test_merge_a_shard_with_a_damaged_dataset_json(tmp_path, record):
    shard = dataset_with_record(tmp_path, record)
    before = tree_digest(tmp_path)
    one_line(invoke("merge", tmp_path / "merged", shard), 2, "dataset.json")
    assert tree_digest(tmp_path) == before
