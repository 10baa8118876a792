"""Options that were once silently dropped or misread, and messages that misled: each now
costs one line naming the option or the file, exit 2, and leaves everything around it as it
was. Pure Python, no Blender: every refusal comes before a render."""

from __future__ import annotations

import os

import pytest
from click.testing import CliRunner

from shapenetcoco import cli
from test_json_inputs import one_line, tree_digest


def invoke(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args])


@pytest.mark.parametrize("distance", ["1e308", "2,5000"])
def test_a_distance_no_camera_can_render_is_refused(tmp_path, distance):
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--distance", distance, "--no-progress"), 2,
             "--distance", "at most 1000")
    assert tree_digest(tmp_path) == before


def shapenet_root(tmp_path):
    model = tmp_path / "ShapeNetCore.v2" / "02958343" / "m1" / "models"
    model.mkdir(parents=True)
    (model / "model_normalized.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return tmp_path / "ShapeNetCore.v2"


@pytest.mark.parametrize("with_shapenet", [True, False])
def test_category_beside_shapenet_or_the_default_is_refused(tmp_path, with_shapenet):
    args = ["--shapenet", shapenet_root(tmp_path)] if with_shapenet else []
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", *args, "--category", "mugs", "--no-progress"), 2,
             "--category", "only with --meshes or --bop")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("content", [b"train \xff\xfe\n", b"[train]\nproc-1\n\xc3\x28\n"])
def test_a_split_file_in_bad_utf8_is_named(tmp_path, content):
    split = tmp_path / "splits.txt"
    split.write_bytes(content)
    before = tree_digest(tmp_path)
    one_line(invoke("generate", tmp_path / "out", "--limit", "1", "--split-file", split, "--no-progress"), 2,
             "--split-file", "splits.txt", "not UTF-8")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_chamfer_names_what_a_path_is(tmp_path, kind):
    target = tmp_path / ("points.npy" if kind == "fifo" else "not_an_instance")
    if kind == "fifo":
        os.mkfifo(target)
        says = "is not a regular file"
    else:
        target.mkdir()
        says = "not an instance folder"
    one_line(invoke("chamfer", target, target), 2, str(target), says)
