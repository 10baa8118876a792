"""Hostile meshes, textures, photos and metadata: each ends in a clear message or a warning,
never a crash, and the other instances are made."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from conftest import SMALL, instances, run_cli

CUBE = trimesh.creation.box(extents=(1.0, 0.6, 0.8))


def write_obj(path: Path, vertices, faces, header: str = "") -> Path:
    lines = [header] if header else []
    lines += [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += ["vt 0 0\nvt 1 0\nvt 0 1" if i == 0 else "" for i in range(1)]
    lines += [f"f {a + 1}/1 {b + 1}/2 {c + 1}/3" for a, b, c in faces]
    path.write_text("\n".join(l for l in lines if l) + "\n")
    return path


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("hostile")
    m = root / "meshes"
    m.mkdir()
    good = write_obj(m / "good.obj", CUBE.vertices, CUBE.faces)
    (m / "empty.obj").write_text("")
    text = good.read_text()
    (m / "truncated.obj").write_text(text[: len(text) * 2 // 3].rsplit("\n", 1)[0] + "\nf 1 2 9")
    (m / "garbage.obj").write_bytes(np.random.default_rng(0).bytes(4096))
    write_obj(m / "nan.obj", [(0, 0, 0), (1, 0, float("nan")), (0, 1, 0)], [(0, 1, 2)])
    write_obj(m / "inf.obj", [(0, 0, 0), (1, 0, float("inf")), (0, 1, 0)], [(0, 1, 2)])
    write_obj(m / "degenerate.obj", [(0, 0, 0), (1, 1, 1), (2, 2, 2), (3, 3, 3)], [(0, 1, 2), (1, 2, 3)])
    write_obj(m / "single_triangle.obj", [(0, 0, 0), (1, 0.1, 0.2), (0.2, 1, 0.1)], [(0, 1, 2)])
    plane = trimesh.creation.box(extents=(1, 1, 1))
    flat = np.array(plane.vertices)
    flat[:, 1] = 0.0  # zero-volume bounding box
    write_obj(m / "flat_plane.obj", flat, plane.faces)
    write_obj(m / "duplicated_faces.obj", CUBE.vertices, np.vstack([CUBE.faces, CUBE.faces]))
    write_obj(m / "inverted_normals.obj", CUBE.vertices, CUBE.faces[:, ::-1])
    write_obj(m / "chaise en bois é.obj", CUBE.vertices, CUBE.faces)
    # textures: missing, absolute, ../, corrupt, gigantic, and one good
    tex = m / "textured"
    tex.mkdir()
    Image.fromarray(np.full((16, 16, 3), 200, np.uint8)).save(tex / "ok.png")
    (tex / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"broken" * 10)
    Image.new("1", (12000, 12000)).save(tex / "huge.png")  # 144 MP, tiny file
    (root / "outside.png").write_bytes((tex / "ok.png").read_bytes())
    (tex / "model.mtl").write_text(
        "newmtl a\nKd 0.8 0.2 0.2\nmap_Kd ok.png\n"
        "newmtl b\nmap_Kd missing.png\n"
        "newmtl c\nmap_Kd /etc/hostname\n"
        "newmtl d\nmap_Kd ../../outside.png\n"
        "newmtl e\nmap_Kd -bm 0.5 corrupt.png\n"
        "newmtl f\nmap_Kd huge.png\n")
    faces = CUBE.faces
    body = ["mtllib model.mtl"] + [f"v {x} {y} {z}" for x, y, z in CUBE.vertices] + ["vt 0 0", "vt 1 0", "vt 0 1"]
    for i, (a, b, c) in enumerate(faces):
        if i % 2 == 0:
            body.append(f"usemtl {'abcdef'[(i // 2) % 6]}")
        body.append(f"f {a + 1}/1 {b + 1}/2 {c + 1}/3")
    (tex / "textured.obj").write_text("\n".join(body) + "\n")
    loop = m / "loop"
    loop.mkdir()
    os.symlink(loop, loop / "again")  # a symlink loop
    out = root / "out"
    start = time.time()
    result = run_cli("generate", out, "--meshes", m, "--category", "chairs", "--views", "2", *SMALL)
    return out, {"result": result, "seconds": time.time() - start}


def test_hostile_meshes_fail_alone(hostile):
    out, run = hostile
    assert run["result"].returncode == 1, run["result"].stderr
    made = {r["model_id"] for r in instances(out)}
    assert made == {"good", "single_triangle", "flat_plane", "duplicated_faces", "inverted_normals",
                    "chaise_en_bois", "textured"}  # ids are made ASCII-safe
    reasons = {json.loads(l)["model_id"]: json.loads(l)["reason"]
               for l in (out / "failures.jsonl").read_text().splitlines()}
    assert set(reasons) == {"empty", "truncated", "garbage", "nan", "inf", "degenerate"}
    assert "no faces" in reasons["empty"] and "NaN or infinite" in reasons["nan"] and "NaN or infinite" in reasons["inf"]
    assert "zero-area" in reasons["degenerate"] and "missing vertices" in reasons["truncated"]
    assert run["seconds"] < 120  # the symlink loop did not hang the scan


def test_flat_plane_nocs_is_finite(hostile):
    out, _ = hostile
    from shapenetcoco.dataset.exr import read_channels

    record = next(r for r in instances(out) if r["model_id"] == "flat_plane")
    folder = out / record["split"] / record["synset"] / record["model_id"]
    nocs = np.stack([read_channels(folder / "frame_00000000_Layers.exr")[f"nocs_00.{c}"] for c in "RGB"], -1)
    assert np.isfinite(nocs).all() and nocs.min() >= 0 and nocs.max() <= 1
    assert record["nocs"]["diagonal"] > 0


def test_bad_textures_dropped_with_warnings(hostile):
    out, run = hostile
    record = next(r for r in instances(out) if r["model_id"] == "textured")
    warnings = " | ".join(record["warnings"])
    for needle in ("missing.png' is missing", "absolute texture path", "outside the model folder",
                   "corrupt.png' is unreadable", "huge.png' is 12000x12000"):
        assert needle in warnings, warnings
    assert "ok.png" not in warnings
    assert "textured: absolute texture path" in run["result"].stderr


def test_huge_mesh_is_bounded_by_timeout(tmp_path):
    """A 1.2-million-face OBJ: reading and checking it (in the mesh-preparing helper, which
    --timeout covers as it covers the Blender phase) cannot fit in --timeout 1, so it fails as
    timed out, the helper is killed and the run ends; no Blender worker is needed for that."""
    folder = tmp_path / "meshes"
    folder.mkdir()
    rng = np.random.default_rng(0)
    vertices = np.round(rng.random((600_000, 3)), 6)
    faces = rng.integers(1, len(vertices) + 1, (1_200_000, 3))
    with open(folder / "huge.obj", "w") as f:
        np.savetxt(f, vertices, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, faces, fmt="f %d %d %d")
    out = tmp_path / "out"
    start = time.time()
    result = run_cli("generate", out, "--meshes", folder, "--category", "chairs", "--variant", "plain", "--views",
                     "1", "--timeout", "1", "--memory-limit", "4000", *SMALL)
    assert result.returncode == 1, result.stderr
    assert not instances(out)
    reason = json.loads((out / "failures.jsonl").read_text().splitlines()[0])["reason"]
    assert "timed out after 1 s (--timeout) preparing it" in reason, reason
    assert time.time() - start < 240
    assert not (out / ".partial").exists()


@pytest.mark.blender
def test_hostile_photos_skipped_and_recorded(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    Image.fromarray((rng.random((90, 120, 3)) * 255).astype(np.uint8)).save(photos / "good.jpg")
    (photos / "truncated.jpg").write_bytes((photos / "good.jpg").read_bytes()[:300])
    Image.fromarray((rng.random((90, 120, 4)) * 255).astype(np.uint8)).convert("CMYK").save(photos / "cmyk.jpg")
    Image.fromarray((rng.random((90, 120)) * 65535).astype(np.uint16)).save(photos / "deep16.png")
    Image.fromarray((rng.random((90, 120)) * 255).astype(np.uint8)).save(photos / "grey.png")
    pal = Image.fromarray((rng.random((90, 120)) * 255).astype(np.uint8)).convert("P")
    pal.info["transparency"] = 0
    pal.save(photos / "palette.png")
    Image.new("RGB", (8, 8)).save(photos / "tiny.png")
    Image.new("1", (20000, 20000)).save(photos / "bomb.png")  # 400 MP, refused by the pixel budget
    (photos / "notes.jpg").write_text("not an image at all")
    out = tmp_path / "out"
    meshes = tmp_path / "m"
    meshes.mkdir()
    write_obj(meshes / "cube.obj", CUBE.vertices, CUBE.faces)
    result = run_cli("generate", out, "--meshes", meshes, "--category", "chairs", "--views", "20",
                     "--backgrounds", photos, *SMALL)
    assert result.returncode == 0, result.stderr
    poses = [json.loads(p.read_text()) for p in out.rglob("*_Camera.json")]
    used = {p["background"]["path"] for p in poses}
    assert used <= {"good.jpg", "cmyk.jpg", "deep16.png", "grey.png", "palette.png"}
    warned = " ".join(w for p in poses for w in p["warnings"])
    assert warned and "skipped background" in result.stderr
    for bad in ("truncated.jpg", "tiny.png", "bomb.png", "notes.jpg"):
        assert bad not in used


@pytest.mark.blender
def test_split_file_problems(tmp_path):
    meshes = tmp_path / "m"
    meshes.mkdir()
    for name in ("a", "b"):
        write_obj(meshes / f"{name}.obj", CUBE.vertices, CUBE.faces)
    base = ["generate", tmp_path / "out", "--meshes", meshes, "--category", "chairs", "--views", "1", *SMALL]
    split = tmp_path / "split.txt"
    split.write_text("train a\nval b\ntrain nobody\n")
    result = run_cli(*base, "--split-file", split)
    assert result.returncode == 0 and "not among the instances" in result.stderr
    for text, needle in (("train a\nval a\n", "both train and val"), ("train ../../etc\n", "not a plain id"),
                         ("holiday a\n", "expected")):
        split.write_text(text)
        bad = run_cli(*base[:2], "--meshes", meshes, "--category", "chairs", "--split-file", split, "--no-progress")
        assert bad.returncode == 2 and needle in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_malformed_coco_annotations(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (64, 64), (9, 9, 9)).save(photos / "a.jpg")
    ann = tmp_path / "instances.json"
    ann.write_text('{"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [{"image_id": ')
    result = run_cli("generate", tmp_path / "out", "--backgrounds", photos, "--coco-annotations", ann,
                     "--no-progress")
    assert result.returncode == 2 and "instances.json" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------- property-based parsers


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=40))
def test_fractions_parser_only_raises_split_error(text):
    from shapenetcoco.dataset.splits import SplitError, parse_fractions

    try:
        values = parse_fractions(text)
    except SplitError:
        return
    assert len(values) == 3 and all(0 <= v <= 1 for v in values) and abs(sum(values) - 1) <= 1e-6


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.text(alphabet=st.characters(blacklist_categories=["Cs"]), max_size=30), max_size=8))
def test_split_file_parser_only_raises_split_error(tmp_path, lines):
    from shapenetcoco.dataset.splits import SPLITS, SplitError, read_split_file

    path = tmp_path / "s.txt"
    path.write_text("\n".join(lines), encoding="utf-8")
    try:
        mapping = read_split_file(path)
    except SplitError:
        return
    assert all(v in SPLITS for v in mapping.values())
    assert all(".." not in k.split("/") and not k.startswith("/") for k in mapping)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30))
def test_range_parser_only_raises_arg_error(text):
    from shapenetcoco.errors import ArgError
    from shapenetcoco.options import parse_range

    try:
        lo, hi = parse_range("--distance", text)
    except ArgError:
        return
    assert np.isfinite([lo, hi]).all() and lo <= hi


def valid_job(tmp_path: Path) -> dict:
    mesh = write_obj(tmp_path / "m.obj", CUBE.vertices, CUBE.faces)
    return {"version": 1, "mesh": {"path": str(mesh)}, "nocs": {"centre": [0, 0, 0], "diagonal": 1.5},
            "render": {"width": 32, "height": 24, "samples": 4, "layers": 1, "seed": 3, "denoise": "fast",
                       "max_bounces": 2, "clip_start": 0.1, "clip_end": 10.0},
            "views": [{"index": 0, "K": [[30, 0, 15.5], [0, 30, 11.5], [0, 0, 1]],
                       "world_to_camera": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 3], [0, 0, 0, 1]],
                       "lights": [{"matrix_world": np.eye(4).tolist(), "energy": 10, "size": 1}]}],
            "raw_dir": str(tmp_path / "raw")}


def mutate(job: dict, path: list, value) -> dict:
    import copy

    job = copy.deepcopy(job)
    target = job
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return job


FIELDS = [["version"], ["mesh", "path"], ["nocs", "diagonal"], ["nocs", "centre"], ["render", "width"],
          ["render", "samples"], ["render", "layers"], ["render", "seed"], ["render", "clip_end"],
          ["render", "denoise"], ["views"], ["views", 0, "K"], ["views", 0, "world_to_camera"],
          ["views", 0, "lights", 0, "energy"], ["raw_dir"]]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(FIELDS), st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                                          st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                                          st.lists(st.floats(-1e3, 1e3), max_size=5)))
def test_job_validation_only_raises_job_error(tmp_path, field, value):
    from shapenetcoco.pipeline.job import JobError, check_job

    try:
        check_job(mutate(valid_job(tmp_path), field, value))
    except JobError:
        pass


@pytest.mark.parametrize("field, value, needle", [
    (["version"], 2, "version"), (["mesh", "path"], "/no/such.obj", "mesh.path"),
    (["nocs", "diagonal"], 0.0, "nocs.diagonal"), (["nocs", "centre"], [0, 0], "nocs.centre"),
    (["nocs", "centre"], [0, float("nan"), 0], "nocs.centre[1]"), (["render", "width"], 0, "render.width"),
    (["render", "width"], 32.5, "render.width"), (["render", "samples"], True, "render.samples"),
    (["render", "layers"], 65, "render.layers"), (["render", "clip_end"], 0.05, "render.clip_end"),
    (["render", "denoise"], "magic", "render.denoise"), (["views"], [], "views"),
    (["views", 0, "K"], [[30, 0, 15.5], [0, 31, 11.5], [0, 0, 1]], "views[0].K"),
    (["views", 0, "K"], [[30, 0, 99], [0, 30, 11.5], [0, 0, 1]], "principal point"),
    (["views", 0, "world_to_camera"], (2 * np.eye(4)).tolist(), "rigid"),
    (["views", 0, "lights", 0, "energy"], -1, "energy"), (["raw_dir"], "", "raw_dir"),
    (["render", "width"], float("nan"), "render.width"), (["render", "samples"], float("inf"), "render.samples"),
])
def test_job_validation_rejects_out_of_range(tmp_path, field, value, needle):
    from shapenetcoco.pipeline.job import JobError, check_job

    job = valid_job(tmp_path)
    check_job(job)
    with pytest.raises(JobError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        check_job(mutate(job, field, value))
