"""OUT is ours or empty; paths read from files stay in their root; Ctrl-C stops at once.

Each test is one way a careless or hostile use could destroy or read what is not the
tool's: a user's folder given as OUT, OUT inside (or around) the meshes, a dataset
whose dataset.json was deleted, a non-UTF-8 OUT, manifest keys that point out of a
shard, an interrupted run with several workers, and a work folder whose `mesh` the
staging did not make.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh

from conftest import ROOT, SMALL, instances, run_cli
from shapenetcoco.meshes import prepare
from shapenetcoco.sources.items import MeshItem

TINY = ["--limit", "1", "--categories", "cars", "--views", "1", *SMALL]


def one_line_error(result, *needles) -> str:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_a_users_folder_is_refused_and_left_alone(tmp_path):
    user = tmp_path / "U"
    (user / "train" / "photos" / "2024").mkdir(parents=True)
    (user / "train" / "photos" / "2024" / "img.jpg").write_text("x")
    (user / "notes.txt").write_text("mine")
    line = one_line_error(run_cli("generate", user, *TINY), "not a shapenetcoco dataset", "notes.txt", "train/")
    assert "new or empty folder" in line
    assert (user / "train" / "photos" / "2024" / "img.jpg").read_text() == "x"
    assert sorted(os.listdir(user)) == ["notes.txt", "train"]


@pytest.mark.blender
def test_a_dataset_without_dataset_json_is_not_resumed(tmp_path):
    out = tmp_path / "out"
    run_cli("generate", out, *TINY, check=0)
    (out / "dataset.json").unlink()
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    one_line_error(run_cli("generate", out, *TINY), "without its dataset.json")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


@pytest.mark.blender
def test_out_inside_or_around_the_meshes_is_refused(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(str(meshes / "box.obj"))
    args = ["--category", "chairs", "--views", "1", *SMALL]
    one_line_error(run_cli("generate", meshes, "--meshes", meshes, *args), "not a shapenetcoco dataset")
    one_line_error(run_cli("generate", meshes / "out", "--meshes", meshes, *args), "lies inside the --meshes folder")
    assert sorted(os.listdir(meshes)) == ["box.obj"]
    dataset = tmp_path / "dataset"
    run_cli("generate", dataset, *TINY, check=0)  # a dataset that holds meshes (its sources/)
    sources = next((dataset / "sources").glob("*"))
    one_line_error(run_cli("generate", dataset, "--meshes", sources, *args), "contains the --meshes folder")


def test_a_non_utf8_out_is_refused_up_front(tmp_path):
    name = os.fsdecode(bytes(tmp_path) + b"/out-\xff")
    proc = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "generate", name, *TINY], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    one_line_error(proc, "OUT", "UTF-8")


def shard_with_key(tmp_path, key: str, data: bytes) -> Path:
    shard = tmp_path / "shard"
    run_cli("generate", shard, *TINY, check=0)
    lines = [json.loads(line) for line in (shard / "manifest.jsonl").read_text().splitlines()]
    lines[0]["files"][key] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (shard / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return shard


@pytest.mark.blender
def test_merge_checks_every_key_before_copying(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_bytes(b"secret")
    for key, data in (("train/../../outside/secret.txt", b"secret"), ("/dev/zero", b"")):
        work = tmp_path / hashlib.sha256(key.encode()).hexdigest()[:8]
        work.mkdir()
        shard = shard_with_key(work, key, data)
        for move in ([], ["--move"]):
            merged = work / f"merged{len(move)}"
            result = run_cli("merge", merged, shard, *move, timeout=60)
            assert result.returncode == 2 and "nothing was copied" in result.stderr, result.stderr
            assert not merged.exists() or not any(merged.iterdir())
        assert (outside / "secret.txt").read_bytes() == b"secret"
        assert instances(shard)  # the shard itself is untouched


@pytest.mark.blender
def test_ctrl_c_with_two_workers_stops_at_once_and_resumes(tmp_path):
    """Slow renders (no denoiser, many samples; one view each, all the interrupt needs) on two
    workers; SIGINT mid-render: the run ends within 5 s, lists only complete instances, records
    no failure; the same command then finishes with the files of an uninterrupted run."""
    args = ["--limit", "2", "--categories", "cars", "--views", "1", "--width", "200", "--height", "150",
            "--samples", "2048", "--denoise", "none", "--seed", "4", "--workers", "2", "--no-progress"]
    out = tmp_path / "out"
    # a shell's background job (`.ci/run &`) passes SIGINT down ignored, and Python then installs
    # no KeyboardInterrupt handler: give the driver SIGINT's default, as a terminal's Ctrl-C finds it
    proc = subprocess.Popen([sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # wait until both workers render
        partial = out / ".partial"
        if partial.is_dir() and len([p for p in partial.iterdir() if (p / "job.json").exists()]) >= 2:
            break
        time.sleep(0.2)
    time.sleep(1.5)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    took = time.monotonic() - sent
    assert took < 5.0, f"took {took:.1f} s to stop\n{stderr}"
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    assert not (out / "failures.jsonl").exists() or not (out / "failures.jsonl").read_text().strip()
    assert not (out / ".partial").exists() or not any((out / ".partial").iterdir())
    run_cli("generate", out, *args, check=0)
    fresh = tmp_path / "fresh"
    run_cli("generate", fresh, *args, check=0)
    assert {r["model_id"]: r["files"] for r in instances(out)} == {r["model_id"]: r["files"] for r in instances(fresh)}


def test_mesh_staging_removes_only_a_folder_it_staged(tmp_path):
    """prepare.prepare stages a mesh into WORK/mesh. A second prepare replaces a folder that
    the first one staged (it holds the mark); a folder, file or link of anyone else's in that
    place is refused with a message naming it, and left as it was."""
    obj = tmp_path / "box.obj"
    trimesh.creation.box(extents=(1.0, 0.6, 0.8)).export(obj)
    item = MeshItem("chairs", "03001627", "box", path=obj)
    work = tmp_path / "work"
    first = prepare.prepare(item, work, None)
    (work / "mesh" / "leftover.txt").write_text("from the first prepare's folder")
    second = prepare.prepare(item, work, None)
    assert second.obj_path.read_bytes() == first.obj_path.read_bytes()
    assert not (work / "mesh" / "leftover.txt").exists()
    for kind in ("folder", "file", "link"):
        other = tmp_path / f"other_{kind}"
        mesh = other / "mesh"
        other.mkdir()
        if kind == "folder":
            mesh.mkdir()
            (mesh / "thesis.tex").write_text("mine")
        elif kind == "file":
            mesh.write_text("mine")
        else:
            (other / "target").mkdir()
            ((other / "target") / prepare.MESH_MARK).write_text("a forged mark behind a link")
            mesh.symlink_to(other / "target", target_is_directory=True)
        before = sorted(str(p.relative_to(other)) for p in other.rglob("*"))
        with pytest.raises(FileExistsError, match="was not staged by shapenetcoco"):
            prepare.prepare(item, other, None)
        assert sorted(str(p.relative_to(other)) for p in other.rglob("*")) == before


@pytest.mark.parametrize("kind", ["folder", "file", "link"])
def test_a_partial_folder_of_anyone_else_is_refused_not_deleted(tmp_path, kind):
    """OUT/.partial is removed only when it holds the mark a run writes into the one it makes;
    a folder, file or link of anyone else's there (or of a version before the mark) is refused
    in one line before anything is built, and left as it was."""
    out = tmp_path / "out"
    out.mkdir()
    partial = out / ".partial"
    if kind == "folder":
        (partial / "notes").mkdir(parents=True)
        (partial / "notes" / "thesis.tex").write_text("mine")
    elif kind == "file":
        partial.write_text("mine")
    else:
        (tmp_path / "elsewhere").mkdir()
        (tmp_path / "elsewhere" / ".shapenetcoco-partial").write_text("a forged mark behind a link")
        partial.symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    done = run_cli("generate", out, "--limit", 1, "--categories", "cars", "--views", 1, *SMALL)
    assert done.returncode == 2, done.stderr
    needle = "is a file where generate keeps a folder" if kind == "file" else "was not made by this version"
    assert f"error: OUT: {partial} {needle}" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before
    assert not (out / "manifest.jsonl").exists()


@pytest.mark.blender
def test_a_partial_folder_a_killed_run_left_is_cleared(tmp_path):
    """The .partial of a killed run (mark and half-built instances) is removed by the next run."""
    out = tmp_path / "out"
    (out / ".partial" / "02958343_x" / "raw").mkdir(parents=True)
    (out / ".partial" / ".shapenetcoco-partial").touch()
    run_cli("generate", out, "--limit", 1, "--categories", "cars", "--views", 1, *SMALL, check=0)
    assert not (out / ".partial").exists() and len(instances(out)) == 1


def test_an_empty_partial_folder_is_a_killed_runs_own(tmp_path):
    """A run killed between making OUT/.partial and marking it leaves it empty: the next run
    takes it (nothing in it to lose), while anything in an unmarked one is refused."""
    from shapenetcoco.dataset.out import clear_partial, foreign_partial

    partial = tmp_path / ".partial"
    partial.mkdir()
    assert foreign_partial(tmp_path) is None
    clear_partial(tmp_path)
    assert not partial.exists()
    partial.mkdir()
    (partial / "notes.txt").write_text("mine")
    assert "was not made by this version" in foreign_partial(tmp_path)


def test_install_never_replaces_a_sources_folder_it_cannot_prove_its_own(tmp_path):
    """OUT/sources/<key>/ is removed only by the sweep, when its job file proves a run made it;
    one without (a user's files) stops that instance, untouched, and is never listed."""
    from shapenetcoco import options
    from shapenetcoco.pipeline.build import Built, partial_dir
    from shapenetcoco.pipeline.driver import Generator
    from shapenetcoco.sources.select import SourceOptions, find_items

    items, cats, source = find_items(SourceOptions(categories="cars", limit=1))
    item = items[0]
    gen = Generator(tmp_path / "out", options.render_settings("plain").replace(source=source), items,
                    {item.key: "train"}, progress=False, synsets=(item.synset,))
    gen.prepare_out()

    def built() -> Built:
        partial = partial_dir(gen.out, item.key)
        (partial / "instance").mkdir(parents=True)
        (partial / "instance" / "frame_00000000_Camera.json").write_text("{}")
        (partial / "source").mkdir()
        (partial / "source" / "model.obj").write_text("v 0 0 0\n")
        (partial / "job.stored.json").write_text("{}")
        return Built(str(partial), {"split": "train", "synset": item.synset, "model_id": item.model_id}, {})

    theirs = gen.out / "sources" / item.synset / item.model_id
    theirs.mkdir(parents=True)
    (theirs / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds files shapenetcoco did not write"):
        gen.install(built())
    assert (theirs / "notes.txt").read_text() == "mine" and sorted(os.listdir(theirs)) == ["notes.txt"]
    assert (gen.out / "manifest.jsonl").read_text() == ""
    shutil.rmtree(partial_dir(gen.out, item.key))
    shutil.rmtree(theirs)
    gen.install(built())  # the folder gone: the instance goes in, job first
    assert (theirs / "model.obj").is_file() and (gen.out / "jobs" / item.synset / f"{item.model_id}.json").is_file()
    assert len((gen.out / "manifest.jsonl").read_text().splitlines()) == 1
    gen.lock_file.close()
