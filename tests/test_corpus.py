"""A corpus of real foreign meshes, end to end: Debian's ``assimp-testmodels`` (the Assimp
project's own test files, BSD-3-Clause; fetched by conftest.assimp_models, never committed),
every OBJ, PLY, OFF, STL, glTF and GLB among them, valid and broken, concave and non-planar
polygons included.

Each file is either made (prepared, rendered, listed) and then passes verify, which reads it
with the same reader, or fails with a reason naming it; no exception escapes and no other
instance is stopped.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import SMALL, assimp_models, run_cli
from shapenetcoco.meshes import canonical, prepare
from shapenetcoco.sources import catalog, meshfolder

MESH_SUFFIXES = meshfolder.MESH_SUFFIXES
#: files of the corpus known to hold a mesh that renders (a floor, not the exact count: a
#: newer package may add files, but these must keep being made)
MUST_MAKE = {"OBJ_concave_polygon", "OBJ_box_UTF16BE", "OBJ_box_longline", "OBJ_spider", "OFF_Wuson",
             "PLY_cube_binary", "PLY_float-color", "STL_Spider_binary", "glTF2_BoxTextured-glTF-Binary_BoxTextured",
             "glTF2_2CylinderEngine-glTF-Binary_2CylinderEngine"}
#: and files that must fail, with a word of their reason
MUST_FAIL = {"invalid_OutOfMemory": "declares", "PLY_pond.0": "declares", "glTF_TwoBoxes": "glTF 1.0",
             "glTF2_draco_2CylinderEngine": "KHR_draco_mesh_compression", "OBJ_point_cloud": "no faces",
             "glTF2_IncorrectVertexArrays_Cube": "bufferView", "glTF2_BoxWithInfinites-glTF-Binary_BoxWithInfinites":
             "infinite"}


def corpus_copy(dest: Path) -> Path:
    """The corpus copied to ``dest``, a file whose model id another already has (``empty.obj``
    beside ``empty.off``) renamed ``<stem>_<ext>`` so that every file is one instance."""
    shutil.copytree(assimp_models(), dest, symlinks=True)
    seen: set[str] = set()
    for path in sorted(dest.rglob("*")):
        if path.is_file() and path.suffix.lower() in MESH_SUFFIXES:
            key = meshfolder.model_id_of(path.relative_to(dest)).lower()
            if key in seen:
                path.rename(path.with_name(f"{path.stem}_{path.suffix[1:].lower()}{path.suffix}"))
            seen.add(key)
    return dest


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    return corpus_copy(tmp_path_factory.mktemp("assimp") / "models")


def test_every_file_is_prepared_or_refused_with_a_reason(corpus, tmp_path):
    """Pure Python: each file prepares into a canonical OBJ of triangles that the reader
    verify uses gives back exactly, or is one MeshError line naming it."""
    items = meshfolder.list_models(corpus, catalog.category_for("corpus"))
    assert len(items) >= 95
    made, failed = set(), {}
    for item in items:
        work = tmp_path / item.model_id
        try:
            mesh = prepare.prepare(item, work, None)
        except prepare.MeshError as exc:
            text = str(exc)
            assert "\n" not in text and str(item.path) in text, text
            failed[item.model_id] = text
            continue
        made.add(item.model_id)
        written = canonical.parse_obj(mesh.obj_path.read_bytes()).canon
        assert (written.sizes == 3).all()  # Blender gets triangles only
        vertices, triangles = prepare.read_geometry(Path(item.path), item.orientation)
        assert np.array_equal(written.v.reshape(-1, 3), triangles)
        assert np.array_equal(written.vertices, vertices)
    assert MUST_MAKE <= made, MUST_MAKE - made
    for model_id, word in MUST_FAIL.items():
        assert word in failed[model_id], failed[model_id]
    assert len(made) >= 55


@pytest.mark.blender
def test_corpus_end_to_end_made_and_verified_or_failed(corpus, tmp_path):
    """generate over the whole corpus: every file is listed made or failed (with a reason),
    and verify, which reads each mesh with generate's reader, passes on everything made."""
    out = tmp_path / "out"
    result = run_cli("generate", out, "--meshes", corpus, "--category", "corpus", "--variant", "plain",
                     "--views", "1", *SMALL, check=None, timeout=1500)
    assert result.returncode == 1, result.stderr[-3000:]  # some files of the corpus are broken on purpose
    assert "Traceback" not in result.stderr
    made = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    failures = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    found = meshfolder.list_models(corpus, catalog.category_for("corpus"))
    assert len(made) + len(failures) == len(found)
    assert all(f["reason"].strip() for f in failures)
    assert MUST_MAKE <= {m["model_id"] for m in made}
    assert sum(line.startswith("failed: ") for line in result.stderr.splitlines()) == min(len(failures), 10)
    check = run_cli("verify", out, "--meshes", corpus, check=None, timeout=1500)
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-2000:]
