"""merge held to generate's rules for its output: OUT apart from the shards (refused in one line
before any work), room checked first, instances staged and renamed, a full disk stopping with
exit 3 and the same command finishing it as a merge on a roomy disk would, the shards never
changed by a merge that fails (``--move`` deletes only once OUT is complete), and shards of
other versions refused unless ``--mixed-versions`` records them.

Two real shards are rendered once per module (``merge_shards``); each test merges copies.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SMALL, run_cli
from shapenetcoco.dataset import merge as merge_module
from shapenetcoco.dataset import merge_files
from shapenetcoco.verify import verify
from test_disk_and_out import tmpfs
from test_json_inputs import invoke, one_line, tree_digest

ARGS = ["--limit", "2", "--categories", "cars,chairs", "--views", "1", "--seed", "7", *SMALL]
PAGE = 4096


@pytest.fixture(scope="module")
def merge_shards(tmp_path_factory) -> dict:
    """Two shards of four instances (made with ``--shard i/2``) and the file tree (sha256 per
    file) of their merge on a roomy disk, with the bytes that tree takes."""
    root = tmp_path_factory.mktemp("merge_shards")
    shards = [root / f"shard{i}" for i in range(2)]
    for i, shard in enumerate(shards):
        run_cli("generate", shard, *ARGS, "--shard", f"{i}/2", check=0)
    roomy = root / "roomy"
    assert invoke("merge", roomy, *shards).exit_code == 0
    sizes = [p.stat().st_size for p in roomy.rglob("*") if p.is_file()]
    listed = [json.loads(line) for line in (roomy / "manifest.jsonl").read_text().splitlines()]
    assert len(listed) == 4 and all(len(lines(s)) >= 1 for s in shards)
    return {"shards": shards, "roomy": tree_digest(roomy), "bytes": sum(-(-s // PAGE) * PAGE for s in sizes)}


def lines(out: Path) -> list[dict]:
    path = out / "manifest.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def copies(merge_shards: dict, where: Path) -> list[Path]:
    """Fresh copies of the module's shards under ``where``."""
    where.mkdir(parents=True, exist_ok=True)
    out = []
    for shard in merge_shards["shards"]:
        shutil.copytree(shard, where / shard.name, symlinks=True)
        out.append(where / shard.name)
    return out


def outside(root: Path, allowed: Path) -> dict[str, str]:
    """tree_digest of ``root`` without ``allowed`` (the OUT a merge may write) and what is in it."""
    skip = str(allowed.relative_to(root))
    return {k: v for k, v in tree_digest(root).items() if k != skip and not k.startswith(skip + "/")}


def assert_intact(shards: list[Path], before: dict[Path, dict]) -> None:
    """Every shard holds the bytes it held before and passes verify --quick."""
    for shard in shards:
        assert tree_digest(shard) == before[shard], f"{shard} changed"
        report = verify(shard, quick=True, progress=False)
        assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]


def assert_moved(shards: list[Path]) -> None:
    """After a finished --move: no file a shard's manifest lists is left in it."""
    for shard in shards:
        for record in lines(shard):
            assert not any((shard / rel).exists() for rel in record["files"]), f"{shard} still holds files"


def fill(disk: Path, leave: int) -> Path:
    """A filler file that leaves ``leave`` bytes free on ``disk`` (a tmpfs: whole pages)."""
    info = os.statvfs(disk)
    filler = disk / "filler"
    filler.write_bytes(b"\0" * (info.f_bavail * info.f_frsize - leave))
    return filler


# ---------------------------------------------------------------- 1. OUT apart from the shards


@pytest.mark.parametrize("move", [[], ["--move"]], ids=["copy", "move"])
@pytest.mark.parametrize("case, needle", [("inside", "lies inside the shard"), ("file", "is not a folder"),
                                          ("same", "is the shard"), ("contains", "contains the shard"),
                                          ("twice", "given twice"), ("twice_by_link", "given twice")])
def test_out_and_shards_kept_apart(merge_shards, tmp_path, case, needle, move):
    """Refused in one line, exit 2, before any work: nothing anywhere changes, the shards verify."""
    work = tmp_path / "work"
    shards = copies(merge_shards, work)
    (work / "file.txt").write_text("a user's file\n")
    (work / "alias").symlink_to(shards[1], target_is_directory=True)
    out, given = {"inside": (shards[0] / "merged", shards), "file": (work / "file.txt", shards),
                  "same": (shards[1], shards), "contains": (work, shards),
                  "twice": (tmp_path / "merged", [*shards, shards[0]]),
                  "twice_by_link": (tmp_path / "merged", [*shards, work / "alias"])}[case]
    before = tree_digest(tmp_path)
    shard_digests = {s: tree_digest(s) for s in shards}
    one_line(invoke("merge", out, *given, *move), 2, needle)
    assert tree_digest(tmp_path) == before
    assert_intact(shards, shard_digests)


def test_a_finished_out_and_a_foreign_one_are_refused(merge_shards, tmp_path):
    shards = copies(merge_shards, tmp_path / "in")
    done = tmp_path / "done"
    assert invoke("merge", done, *shards).exit_code == 0
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine\n")
    before = tree_digest(tmp_path)
    one_line(invoke("merge", done, *shards), 2, "not empty", "finished dataset")
    one_line(invoke("merge", foreign, *shards, "--move"), 2, "not empty")
    assert tree_digest(tmp_path) == before


# ---------------------------------------------------------------- 2. a full disk


@pytest.mark.parametrize("move", [[], ["--move"]], ids=["copy", "move"])
def test_a_disk_too_small_is_refused_before_any_work_then_finishes(merge_shards, tmp_path, move):
    """OUT on a tmpfs of half the merge (another filesystem: --move copies too): exit 3 before
    anything is written; once the disk is bigger the same command gives the roomy merge."""
    shards = copies(merge_shards, tmp_path / "in")
    digests = {s: tree_digest(s) for s in shards}
    with tmpfs(tmp_path / "disk", f"{merge_shards['bytes'] // 2 // 1024}k") as disk:
        out = disk / "out"
        before = tree_digest(tmp_path)
        one_line(invoke("merge", out, *shards, *move), 3, "free", "nothing was written", "run the same command again")
        assert not out.exists() and tree_digest(tmp_path) == before
        assert_intact(shards, digests)
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
        assert invoke("merge", out, *shards, *move).exit_code == 0
        assert tree_digest(out) == merge_shards["roomy"]
        if move:
            assert_moved(shards)
        else:
            assert_intact(shards, digests)


@pytest.mark.parametrize("move", [[], ["--move"]], ids=["copy", "move"])
def test_a_disk_that_fills_on_the_way_stops_then_the_same_command_finishes(merge_shards, tmp_path, monkeypatch,
                                                                            move):
    """The room check passes (another writer takes the space meanwhile: bytes_needed is 0) and the
    tmpfs fills part-way: exit 3 in one line, OUT lists only complete instances, nothing staged is
    left, the shards are whole (a new merge of them works); after the disk grows the same
    command finishes with the roomy merge's files."""
    shards = copies(merge_shards, tmp_path / "in")
    digests = {s: tree_digest(s) for s in shards}
    with tmpfs(tmp_path / "disk", f"{int(0.6 * merge_shards['bytes']) // 1024}k") as disk:
        out = disk / "out"
        before = outside(tmp_path, out)
        monkeypatch.setattr(merge_module, "bytes_needed", lambda *args: 0)
        one_line(invoke("merge", out, *shards, *move), 3, "is full", "no shard was changed",
                 "run the same command again")
        monkeypatch.undo()
        listed = lines(out)
        assert 1 <= len(listed) < 4, listed
        for record in listed:  # nothing half-written is listed
            for rel, meta in record["files"].items():
                assert hashlib.sha256((out / rel).read_bytes()).hexdigest() == meta["sha256"], rel
        assert sorted(p.name for p in (out / ".partial").iterdir()) == [".shapenetcoco-partial"]
        assert outside(tmp_path, out) == before
        assert_intact(shards, digests)
        if not move:  # the shards merge elsewhere as before
            assert invoke("merge", tmp_path / "elsewhere", *shards).exit_code == 0
            assert tree_digest(tmp_path / "elsewhere") == merge_shards["roomy"]
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
        assert invoke("merge", out, *shards, *move).exit_code == 0
        assert tree_digest(out) == merge_shards["roomy"]
        if move:
            assert_moved(shards)


def test_move_on_the_shards_filesystem_needs_no_room_for_the_files(merge_shards, tmp_path):
    """Shards and OUT on one tmpfs with room for the index but not for copies: a plain merge is
    refused up front (exit 3), --move links and finishes, and only then empties the shards."""
    with tmpfs(tmp_path / "disk", "8m") as disk:
        shards = copies(merge_shards, disk / "in")
        digests = {s: tree_digest(s) for s in shards}
        fill(disk, merge_files.MARGIN_BYTES + 100 * PAGE)
        before = tree_digest(tmp_path)
        one_line(invoke("merge", disk / "out", *shards), 3, "free", "nothing was written")
        assert tree_digest(tmp_path) == before
        assert_intact(shards, digests)
        assert invoke("merge", disk / "out", *shards, "--move").exit_code == 0
        assert tree_digest(disk / "out") == merge_shards["roomy"]
        assert_moved(shards)
        report = verify(disk / "out", quick=True, progress=False)
        assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]


@pytest.mark.parametrize("pages", [2, 4])
def test_move_on_a_full_shared_disk_stops_then_finishes_once_a_file_is_deleted(merge_shards, tmp_path,
                                                                                monkeypatch, pages):
    """One tmpfs for the shards and OUT with a few pages left: the links need none, the manifest
    lines (2 pages) or the index (4) do not fit; exit 3, the shards whole; once the filler is
    deleted the same command finishes."""
    with tmpfs(tmp_path / "disk", "8m") as disk:
        shards = copies(merge_shards, disk / "in")
        digests = {s: tree_digest(s) for s in shards}
        filler = fill(disk, pages * PAGE)
        out = disk / "out"
        before = outside(tmp_path, out)
        monkeypatch.setattr(merge_module, "bytes_needed", lambda *args: 0)
        one_line(invoke("merge", out, *shards, "--move"), 3, "is full", "run the same command again")
        monkeypatch.undo()
        assert outside(tmp_path, out) == before
        assert_intact(shards, digests)
        filler.unlink()
        assert invoke("merge", out, *shards, "--move").exit_code == 0
        assert tree_digest(out) == merge_shards["roomy"]
        assert_moved(shards)


KILLED = """
import os, signal, sys
from shapenetcoco.cli import main
from shapenetcoco.dataset import manifest, merge_files

module = manifest if sys.argv[1] == "append_line" else merge_files
original, at, calls = getattr(module, sys.argv[1]), int(sys.argv[2]), []

def killed(*args, **kwargs):
    calls.append(1)
    if len(calls) == at:
        os.kill(os.getpid(), signal.SIGKILL)
    return original(*args, **kwargs)

setattr(module, sys.argv[1], killed)
main(["merge", *sys.argv[3:]])
"""


@pytest.mark.parametrize("where, at, move", [("append_line", 2, []), ("copy_checked", 15, []),
                                             ("append_line", 3, ["--move"])],
                         ids=["unlisted", "mid-copy", "move-unlisted"])
def test_a_killed_merge_resumes_to_the_same_files(merge_shards, tmp_path, where, at, move):
    """SIGKILL before an installed instance is listed, or while one is being copied: the shards
    are whole, and the same command finishes with the roomy merge's files."""
    shards = copies(merge_shards, tmp_path / "in")
    digests = {s: tree_digest(s) for s in shards}
    out = tmp_path / "out"
    killed = subprocess.run([sys.executable, "-c", KILLED, where, str(at), str(out), *map(str, shards), *move],
                            capture_output=True, text=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert_intact(shards, digests)
    assert 1 <= len(lines(out)) < 4
    assert invoke("merge", out, *shards, *move).exit_code == 0
    assert tree_digest(out) == merge_shards["roomy"]
    if move:
        assert_moved(shards)


def test_a_damaged_shard_file_is_caught_while_copying(merge_shards, tmp_path):
    """A file of the right size but other bytes: exit 2 naming it; the shard is not changed."""
    shards = copies(merge_shards, tmp_path / "in")
    record = lines(shards[1])[0]
    rel = next(r for r in record["files"] if r.endswith("Layers.exr"))
    data = bytearray((shards[1] / rel).read_bytes())
    data[-1] ^= 0xFF
    (shards[1] / rel).write_bytes(bytes(data))
    before = outside(tmp_path, tmp_path / "out")
    one_line(invoke("merge", tmp_path / "out", *shards), 2, rel.split("/")[-1], "does not match", "damaged")
    assert outside(tmp_path, tmp_path / "out") == before
    assert not any(contract_key(r) == contract_key(record) for r in lines(tmp_path / "out"))


def contract_key(record: dict) -> str:
    return f"{record['synset']}/{record['model_id']}"


# ---------------------------------------------------------------- 3. versions


def set_version(shard: Path, field: str, value: str) -> str:
    """Rewrite a shard's dataset.json as if ``field`` had been ``value``; returns the old value."""
    path = shard / "dataset.json"
    meta = json.loads(path.read_text())
    old = meta["versions"][field]
    meta["versions"][field] = value
    if field == "shapenetcoco":
        meta["generator"]["version"] = value
    path.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return old


@pytest.mark.parametrize("field, value", [("bpy", "4.2.0"), ("shapenetcoco", "0.0.9")])
def test_shards_of_other_versions_are_refused_naming_both(merge_shards, tmp_path, field, value):
    shards = copies(merge_shards, tmp_path / "in")
    old = set_version(shards[1], field, value)
    digests = {s: tree_digest(s) for s in shards}
    before = tree_digest(tmp_path)
    one_line(invoke("merge", tmp_path / "out", *shards, "--move"), 2, f"{field} {value} against {old}",
             "--mixed-versions")
    assert tree_digest(tmp_path) == before
    assert_intact(shards, digests)


def test_mixed_versions_merge_records_every_shard(merge_shards, tmp_path):
    shards = copies(merge_shards, tmp_path / "in")
    old = set_version(shards[1], "bpy", "4.2.0")
    digests = {s: tree_digest(s) for s in shards}
    out = tmp_path / "out"
    assert invoke("merge", out, *shards, "--mixed-versions").exit_code == 0
    versions = json.loads((out / "dataset.json").read_text())["versions"]
    assert versions["bpy"] == old
    assert [(s["versions"]["bpy"], s["instances"]) for s in versions["shards"]] == \
        [(old, len(lines(shards[0]))), ("4.2.0", len(lines(shards[1])))]
    assert_intact(shards, digests)
    report = verify(out, quick=True, progress=False)
    assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]


def test_mixed_versions_changes_nothing_when_the_versions_agree(merge_shards, tmp_path):
    shards = copies(merge_shards, tmp_path / "in")
    assert invoke("merge", tmp_path / "out", *shards, "--mixed-versions").exit_code == 0
    assert tree_digest(tmp_path / "out") == merge_shards["roomy"]


@pytest.mark.parametrize("damage", ["instance folder a file", "failures.jsonl not UTF-8", ".partial a file"])
def test_a_damaged_shard_is_one_line_not_a_traceback(merge_shards, tmp_path, damage):
    """A shard whose layout is damaged in ways a plain missing file is not: one line naming
    it (exit 2), nothing written, the other shard untouched."""
    shards = copies(merge_shards, tmp_path / "in")
    first = shards[0]
    if damage == "instance folder a file":
        record = lines(first)[0]
        folder = first / record["split"] / record["synset"] / record["model_id"]
        shutil.rmtree(folder)
        folder.write_text("not a folder")
    elif damage == "failures.jsonl not UTF-8":
        (first / "failures.jsonl").write_bytes(b"\xff\xfe broken\n")
    else:
        (first / ".partial").write_text("a file")
    before = {s: tree_digest(s) for s in shards}
    out = tmp_path / "merged"
    result = invoke("merge", out, *shards)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not out.exists() or not any(out.iterdir()) or not (out / "manifest.jsonl").exists()
    assert {s: tree_digest(s) for s in shards} == before
