"""The generate command end to end: layout, RGB and background, determinism, resume,
broken inputs, bad arguments."""

from __future__ import annotations

import hashlib
import json
from importlib import metadata
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from conftest import INTERRUPTED_ARGS, ROOT, SMALL, instances, render_job, run_cli
from shapenetcoco.pipeline.job import RAW_PEEL, RAW_RGB, raw_name
from shapenetcoco.dataset.exr import read_channels
from shapenetcoco.pipeline import composite
from shapenetcoco.geometry.colour import linear_to_srgb
from shapenetcoco.sources.backgrounds import open_source

CONTRACT = ("Color_00.png", "Color_01.png", "NOXRayTL_00.png", "NOXRayTL_01.png", "Layers.exr",
            "CameraPose.json", "Camera.json")


def checksums(out: Path) -> dict:
    return {f"{r['synset']}/{r['model_id']}": r["files"] for r in instances(out)}


def test_layout_and_records(procedural_dataset):
    out = procedural_dataset
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["seed"] == 5 and meta["variant"] == "coco"
    assert meta["versions"]["bpy"] == metadata.version("bpy")
    assert meta["counts"]["instances"] == 3 and meta["counts"]["views"] == 9
    assert meta["intrinsics"]["width"] == 96
    listed = set()
    for split in ("train", "val", "test"):
        listed |= {(split, line) for line in (out / "splits" / f"{split}.txt").read_text().split()}
    assert len({key for _, key in listed}) == len(listed) == 3  # disjoint and complete
    for record in instances(out):
        assert (record["split"], f"{record['synset']}/{record['model_id']}") in listed
        folder = out / record["split"] / record["synset"] / record["model_id"]
        names = sorted(p.name for p in folder.iterdir())
        assert names == sorted(f"frame_{i:08d}_{t}" for i in range(3) for t in CONTRACT)
        for rel, info in record["files"].items():
            data = (out / rel).read_bytes()
            assert hashlib.sha256(data).hexdigest() == info["sha256"] and len(data) == info["bytes"]
        assert (out / "sources" / record["synset"] / record["model_id"] / "model.obj").is_file()
    assert not (out / ".partial").exists()


def test_color_and_background(procedural_dataset):
    """Object pixels are shaded, pixels away from the object are the recorded background."""
    record = instances(procedural_dataset)[0]
    folder = procedural_dataset / record["split"] / record["synset"] / record["model_id"]
    meta = json.loads((procedural_dataset / "dataset.json").read_text())
    source = open_source(meta["config"]["background"])
    for index in range(record["views"]):
        pose = json.loads((folder / f"frame_{index:08d}_Camera.json").read_text())
        color = np.asarray(Image.open(folder / f"frame_{index:08d}_Color_00.png")).astype(int)
        mask = read_channels(folder / f"frame_{index:08d}_Layers.exr")["mask_00.Y"] > 0.5
        background = source.load(pose["background"], pose["width"], pose["height"])
        expect = np.round(linear_to_srgb(background) * 255).astype(int)
        far = ~ndimage.binary_dilation(mask, iterations=3)
        # all but parts thinner than a pixel, which the antialiased RGB shows and the
        # pixel-centre mask can miss
        assert (np.abs(color[far] - expect[far]).max(-1) <= 1).mean() > 0.995
        inner = ndimage.binary_erosion(mask, iterations=2)
        if inner.sum() > 10:  # the object is drawn over the background
            assert np.abs(color[inner] - expect[inner]).mean() > 3


def test_unity_pose_round_trip(procedural_dataset):
    from shapenetcoco.geometry.cameras import from_unity

    record = instances(procedural_dataset)[0]
    folder = procedural_dataset / record["split"] / record["synset"] / record["model_id"]
    pose = json.loads((folder / "frame_00000000_CameraPose.json").read_text())
    camera = json.loads((folder / "frame_00000000_Camera.json").read_text())
    assert sorted(pose) == ["position", "rotation"]
    np.testing.assert_allclose(from_unity(pose, camera["nocs"]["centre"], camera["nocs"]["diagonal"]),
                               camera["world_to_camera"], atol=1e-9)
    np.testing.assert_allclose(np.linalg.inv(camera["world_to_camera"]), camera["camera_to_world"], atol=1e-9)


def test_same_seed_same_dataset(procedural_dataset, procedural_again, tmp_path):
    # procedural_again: the same seed and settings (its card's command), on two workers
    assert checksums(procedural_again) == checksums(procedural_dataset)
    other = tmp_path / "other"
    run_cli("generate", other, "--limit", "1", "--views", "3", "--seed", "6", "--categories", "cars",
            *SMALL, check=0)
    assert not set(checksums(other)) & set(checksums(procedural_dataset))


def _parent(pid: str) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def test_resume_after_kill_matches_uninterrupted(tmp_path, uninterrupted):
    args, full = INTERRUPTED_ARGS, uninterrupted  # conftest: the run made once, shared with test_kills
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "shapenetcoco.cli", "generate", str(killed), *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    manifest = killed / "manifest.jsonl"
    while time.time() < deadline:
        if manifest.exists() and manifest.read_text().count("\n") >= 1:
            break
        time.sleep(0.05)
    workers = [pid for pid in os.listdir("/proc") if pid.isdigit() and _parent(pid) == proc.pid]
    assert workers, "a Blender worker should be running"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10  # workers notice their parent is gone and exit
    while time.time() < deadline and any(Path(f"/proc/{pid}").exists() for pid in workers):
        time.sleep(0.1)
    assert not any(Path(f"/proc/{pid}").exists() for pid in workers), "orphaned Blender worker"
    done_before = len(instances(killed))
    assert 1 <= done_before < 4, "the kill should land mid-run"
    for record in instances(killed):  # nothing listed is partial
        folder = killed / record["split"] / record["synset"] / record["model_id"]
        assert len(list(folder.iterdir())) == 2 * len(CONTRACT)
    result = run_cli("generate", killed, *args, check=0)
    assert f"skipped {done_before}" in result.stderr
    assert checksums(killed) == checksums(full)
    assert not (killed / ".partial").exists()


@pytest.mark.blender
def test_broken_meshes_fail_alone(tmp_path, real_meshes):
    folder = tmp_path / "meshes"
    folder.mkdir()
    (folder / "garbage.obj").write_bytes(os.urandom(2000))
    (folder / "empty.obj").write_text("")
    (folder / "only_vertices.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (folder / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (folder / "point.obj").write_text("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    (folder / "good.obj").write_text((real_meshes / "planes.obj").read_text())
    out = tmp_path / "out"
    result = run_cli("generate", out, "--meshes", folder, "--category", "chairs", "--views", "1", *SMALL)
    assert result.returncode == 1, result.stderr
    made = {r["model_id"] for r in instances(out)}
    assert made == {"good"}
    failures = {json.loads(l)["model_id"]: json.loads(l)["reason"]
                for l in (out / "failures.jsonl").read_text().splitlines()}
    assert set(failures) == {"garbage", "empty", "only_vertices", "nan", "point"}
    assert "NaN" in failures["nan"] and "zero-size" in failures["point"]
    assert "failed" in result.stderr and "failures.jsonl" in result.stderr


@pytest.mark.parametrize("args, needle", [
    (["--meshes", "/nonexistent", "--category", "chairs"], "--meshes"),
    (["--categories", "dragons"], "--categories"),
    (["--views", "0"], "--views"),
    (["--width", "0"], "--width"),
    (["--variant", "fancy"], "--variant"),
    (["--split", "0.5,0.5,0.5"], "--split"),
    (["--distance", "0.1,0.2"], "--distance"),
    (["--backgrounds", "EMPTY"], "--backgrounds"),
    (["--shapenet", "EMPTY"], "--shapenet"),
    (["--width", "abc"], "--width"),
    (["--no-such-option"], "--no-such-option"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, needle, monkeypatch, capsys):
    """The console script's entry point (cli.run, click's own usage errors included), called in
    this process: no interpreter started per refusal."""
    from shapenetcoco import cli

    empty = tmp_path / "empty"
    empty.mkdir()
    args = [str(empty) if a == "EMPTY" else a for a in args]
    monkeypatch.setattr(sys, "argv", ["shapenetcoco", "generate", str(tmp_path / "out"), *args, "--no-progress"])
    with pytest.raises(SystemExit) as exited:
        cli.run()
    stderr = capsys.readouterr().err
    assert exited.value.code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], stderr
    assert not (tmp_path / "out" / "manifest.jsonl").exists()


@pytest.mark.blender
def test_shapenet_layouts(tmp_path, real_meshes):
    """v1 and v2 folder layouts are found; ids are the model folders."""
    root = tmp_path / "ShapeNetCore"
    v1 = root / "02958343" / "aaa111"
    v2 = root / "02958343" / "bbb222" / "models"
    for folder, name in ((v1, "model.obj"), (v2, "model_normalized.obj")):
        folder.mkdir(parents=True)
        (folder / name).write_text((real_meshes / "planes.obj").read_text())
    out = tmp_path / "out"
    run_cli("generate", out, "--shapenet", root, "--categories", "cars", "--views", "1", *SMALL, check=0)
    assert {r["model_id"] for r in instances(out)} == {"aaa111", "bbb222"}
    assert json.loads((out / "dataset.json").read_text())["config"]["source"]["version"] == "mixed"


@pytest.mark.blender
def test_shapenet_roots_per_category(tmp_path, real_meshes):
    """--shapenet CATEGORIES=DIR twice: chairs from a v1 tree, cars from a v2 tree; each instance
    records its root and version, dataset.json both roots."""
    v1, v2 = tmp_path / "ShapeNetCore.v1", tmp_path / "ShapeNetCore.v2"
    chair = v1 / "03001627" / "chair111" / "model.obj"
    car = v2 / "02958343" / "car222" / "models" / "model_normalized.obj"
    for path in (chair, car):
        path.parent.mkdir(parents=True)
        path.write_text((real_meshes / "planes.obj").read_text())
    (v2 / "03001627" / "not_this_chair" / "models").mkdir(parents=True)  # chairs come from v1 only
    (v2 / "03001627" / "not_this_chair" / "models" / "model_normalized.obj").write_text(chair.read_text())
    out = tmp_path / "out"
    run_cli("generate", out, "--shapenet", f"cars={v2}", "--shapenet", f"chair={v1}", "--categories", "chairs,cars",
            "--views", "1", *SMALL, check=0)
    sources = {r["model_id"]: r["source"] for r in instances(out)}
    assert sources == {  # each root as given, the mesh path below it
        "chair111": {"kind": "shapenet", "path": "03001627/chair111/model.obj", "root": str(v1), "version": "v1"},
        "car222": {"kind": "shapenet", "path": "02958343/car222/models/model_normalized.obj", "root": str(v2),
                   "version": "v2"}}
    assert json.loads((out / "dataset.json").read_text())["config"]["source"] == {"kind": "shapenet", "roots": [
        {"categories": ["chairs"], "root": str(v1), "version": "v1"},
        {"categories": ["cars"], "root": str(v2), "version": "v2"}]}
    run_cli("verify", out, "--json", tmp_path / "report.json", check=0)  # verify reads the mesh from "path"
    report = json.loads((tmp_path / "report.json").read_text())["instances"]
    assert all(report[key]["chamfer_x100"] is not None for key in ("03001627/chair111", "02958343/car222"))


@pytest.mark.parametrize("values, categories, needles", [
    (["chairs,dragons=V1"], "chairs", ["unknown category 'dragons'"]),
    (["dragons=V1"], "chairs", ["is not a folder", "'dragons' is not a category"]),
    (["cars=V2", "car=V1"], "cars", ["cars is mapped twice"]),
    (["V1", "V2"], "cars,chairs", ["at most one plain DIR"]),
    (["cars=V2"], "cars,chairs", ["no root for chairs"]),
    (["airplanes=V2", "V1"], "chairs", ["airplanes is mapped but not in --categories"]),
    (["cars=V2", "chairs=V1", "V1"], "cars,chairs", ["serves no category"]),
    (["cars="], "cars", ["names no folder"]),
    (["cars=MISSING"], "cars", ["is not a folder (the root of cars)"]),
])
def test_shapenet_roots_bad_values(tmp_path, values, categories, needles):
    """Each --shapenet mistake is an ArgError naming --shapenet and the culprit (no Blender)."""
    from shapenetcoco.errors import ArgError
    from shapenetcoco.sources.select import SourceOptions, find_items

    trees = {"V1": tmp_path / "v1" / "03001627" / "c1" / "model.obj",
             "V2": tmp_path / "v2" / "02958343" / "k1" / "models" / "model_normalized.obj"}
    for path in trees.values():
        path.parent.mkdir(parents=True)
        path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    names = {"V1": str(tmp_path / "v1"), "V2": str(tmp_path / "v2"), "MISSING": str(tmp_path / "missing")}
    values = [re.sub("V1|V2|MISSING", lambda m: names[m.group()], v) for v in values]
    with pytest.raises(ArgError) as caught:
        find_items(SourceOptions(shapenet=values, categories=categories, seed=0))
    message = str(caught.value)
    assert message.startswith("--shapenet: ") and "\n" not in message
    assert all(n in message for n in needles), message


def test_shapenet_root_with_equals_sign_is_a_path(tmp_path):
    """'X=DIR' where X is no category is one path; one root keeps dataset.json's old source form."""
    from shapenetcoco.sources.select import SourceOptions, find_items

    root = tmp_path / "odd=name"
    (root / "02958343" / "k1" / "models").mkdir(parents=True)
    (root / "02958343" / "k1" / "models" / "model_normalized.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    items, _, source = find_items(SourceOptions(shapenet=(str(root),), categories="cars", seed=0))
    assert [(i.key, i.root, i.version) for i in items] == [("02958343/k1", root.resolve(), "v2")]
    assert source == {"kind": "shapenet", "root": str(root), "version": "v2"}  # as given
    result = run_cli("generate", tmp_path / "out", "--shapenet", f"cars={root}", "--shapenet", f"car={root}",
                     "--categories", "cars", "--no-progress")
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"shapenetcoco generate: error: --shapenet: cars is mapped twice ('cars={root}' and 'car={root}')"]


@pytest.mark.blender
def test_rgb_alpha_matches_mask(tmp_path, real_meshes):
    """The shaded render's alpha is the peel mask, away from antialiased edge pixels."""
    from shapenetcoco.meshes import prepare
    from shapenetcoco.pipeline import plan, defaults
    from shapenetcoco.pipeline.settings import RenderSettings
    from shapenetcoco.sources.items import MeshItem

    config = RenderSettings.from_preset(defaults.load_preset("plain"), width=96, height=72, fx=617.1 * 0.15,
                                        fy=617.1 * 0.15, cx=47.5 * 0.99, cy=36.0, views=2, samples=4, seed=1)
    item = MeshItem("chairs", "03001627", "chair", path=real_meshes / "children_chair" / "model.obj")
    mesh = prepare.prepare(item, tmp_path, None)
    job, _, _ = plan.build_job(item, mesh, config, str(tmp_path / "raw"))
    render_job(job, tmp_path)
    for view in range(2):
        alpha = composite.read_raw(tmp_path / "raw" / raw_name(RAW_RGB, view))["A"]
        mask = composite.read_raw(tmp_path / "raw" / raw_name(RAW_PEEL, view))["hits.X"] > 0.5
        assert mask.sum() > 100
        assert (alpha[ndimage.binary_erosion(mask, iterations=2)] > 0.99).all()
        assert (alpha[~ndimage.binary_dilation(mask, iterations=2)] < 0.01).all()
        assert ((alpha > 0.5) == mask).mean() > 0.98


@pytest.mark.blender
def test_timeout_is_a_failure_not_a_hang(tmp_path):
    """The Blender phase of a procedural model (prepared in place, no helper) cannot fit in
    --timeout 0.05: the worker is killed, the instance fails as timed out."""
    out = tmp_path / "out"
    result = run_cli("generate", out, "--limit", "1", "--categories", "chairs", "--variant", "plain",
                     "--views", "1", "--timeout", "0.05", *SMALL)
    assert result.returncode == 1
    reason = json.loads((out / "failures.jsonl").read_text().splitlines()[0])["reason"]
    assert "timed out after 0.05 s (--timeout); worker killed" in reason, reason
    assert not instances(out) and not (out / ".partial").exists()


@pytest.mark.blender
def test_mesh_formats_and_bad_photos(tmp_path, real_meshes):
    """PLY, OFF, STL and GLB are converted and rendered; unreadable photos are skipped, recorded."""
    import trimesh

    planes = trimesh.load(str(real_meshes / "planes.obj"), force="mesh", process=False)
    folder = tmp_path / "meshes"
    folder.mkdir()
    for ext in ("ply", "off", "stl", "glb"):
        planes.export(str(folder / f"planes_{ext}.{ext}"))
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "broken.jpg").write_bytes(b"not a jpeg at all")
    Image.fromarray((np.random.default_rng(0).random((80, 100, 3)) * 255).astype(np.uint8)).save(photos / "ok.png")
    out = tmp_path / "out"
    result = run_cli("generate", out, "--meshes", folder, "--category", "chairs", "--views", "3",
                     "--backgrounds", photos, *SMALL)
    assert result.returncode == 0, result.stderr
    records = instances(out)
    assert {r["model_id"] for r in records} == {f"planes_{e}" for e in ("ply", "off", "stl", "glb")}
    poses = [json.loads(p.read_text()) for p in out.rglob("*_Camera.json")]
    assert all(p["background"]["path"] == "ok.png" for p in poses)
    warned = [w for p in poses for w in p["warnings"]]
    skipped = [w for w in warned if w.startswith("skipped background")]
    # 12 draws from two photos: the broken one is drawn (and skipped) with certainty for this seed
    assert skipped and all("broken.jpg" in w for w in skipped) and "broken.jpg" in result.stderr
    # ok.png (100x80) is smaller than most crops' output: upscaling is recorded too
    assert any("ok.png" in w and "upscaled by" in w for w in warned)
    # and the summary counts every warning it printed
    printed = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert printed and f"{len(printed)} warning(s) above" in result.stderr


@pytest.mark.blender
def test_large_units_and_second_run_refused(tmp_path):
    """A model in millimetres (diagonal ~5000) renders (clip range follows the model); a second
    run on the same OUT is refused while the first holds the lock, and a finished run's lock is free."""
    import trimesh

    folder = tmp_path / "mm"
    folder.mkdir()
    trimesh.creation.box(extents=(4000, 1500, 2500)).export(str(folder / "big_box.obj"))
    out = tmp_path / "out"
    run_cli("generate", out, "--meshes", folder, "--category", "cars", "--views", "2", *SMALL, check=0)
    record = instances(out)[0]
    layers = read_channels(out / record["split"] / record["synset"] / "big_box" / "frame_00000000_Layers.exr")
    assert layers["mask_00.Y"].mean() > 0.01 and layers["depth_00.Z"].max() > 2000
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX);"
        "f.write('pid 4242 on testhost'); f.flush(); print('locked', flush=True); time.sleep(60)"),
        str(out / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        busy = run_cli("generate", out, "--meshes", folder, "--category", "cars", "--views", "2", *SMALL)
        assert busy.returncode == 2 and "being written by" in busy.stderr and "4242" in busy.stderr
    finally:
        holder.kill()
        holder.wait()
    again = run_cli("generate", out, "--meshes", folder, "--category", "cars", "--views", "2", *SMALL, check=0)
    assert "skipped 1" in again.stderr
