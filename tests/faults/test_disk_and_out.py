"""A full disk, a read-only or missing OUT parent, files where folders belong, two runs at once."""

from __future__ import annotations

import contextlib
import subprocess
from pathlib import Path

import pytest

from shapenetcoco.dataset.contract import VIEW_FILES
from conftest import SMALL, instances, run_cli
from shapenetcoco.verify import verify

ARGS = ["--limit", "3", "--categories", "cars,chairs", "--views", "2", "--seed", "31", *SMALL]


@contextlib.contextmanager
def tmpfs(path: Path, size: str, readonly: bool = False):
    path.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if readonly else "")
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                           capture_output=True, text=True)
    if mount.returncode != 0:
        pytest.fail(f"these tests mount a tmpfs (they run as root in CI): {mount.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.mark.blender
@pytest.mark.parametrize("workers", ["1", "2"])
def test_disk_full_stops_then_resumes(tmp_path, workers):
    full = tmp_path / "full"
    run_cli("generate", full, *ARGS, check=0)
    size = sum(p.stat().st_size for p in full.rglob("*") if p.is_file())
    # 1.3x the finished dataset: room for the first instance and its raw renders (about 3x an
    # instance's files), not for all of them: the disk fills mid-run
    with tmpfs(tmp_path / "small", f"{int(1.3 * size) // 1024}k") as disk:
        out = disk / "out"
        result = run_cli("generate", out, *ARGS, "--workers", workers)
        assert result.returncode == 3, result.stderr
        assert "full" in result.stderr and "run the same command again" in result.stderr
        listed = instances(out)
        # one worker fills the disk mid-run; two building side by side may fill it before either is done
        assert (1 if workers == "1" else 0) <= len(listed) < 6, (size, result.stderr)
        for record in listed:  # nothing half-written is listed
            folder = out / record["split"] / record["synset"] / record["model_id"]
            assert len(list(folder.iterdir())) == len(VIEW_FILES) * record["views"]
        assert not (out / ".partial").exists() or not any((out / ".partial").iterdir())
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
        again = run_cli("generate", out, *ARGS, "--workers", workers)
        assert again.returncode == 0, again.stderr
        assert {r["model_id"]: r["files"] for r in instances(out)} == \
            {r["model_id"]: r["files"] for r in instances(full)}
        report = verify(out, progress=False)
        assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]


def one_line_exit_2(result, needle: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], result.stderr


def test_read_only_out(tmp_path):
    with tmpfs(tmp_path / "ro", "1m", readonly=True) as disk:
        one_line_exit_2(run_cli("generate", disk / "out", *ARGS), "not writable")


def test_missing_parent_and_files_in_the_way(tmp_path):
    one_line_exit_2(run_cli("generate", tmp_path / "no" / "such" / "out", *ARGS), "does not exist")
    (tmp_path / "file").write_text("x")
    one_line_exit_2(run_cli("generate", tmp_path / "file", *ARGS), "not a folder")
    out = tmp_path / "out"
    out.mkdir()
    (out / "train").write_text("not a folder")
    one_line_exit_2(run_cli("generate", out, *ARGS), "train")
    (out / "train").unlink()
    (out / "manifest.jsonl").mkdir()
    one_line_exit_2(run_cli("generate", out, *ARGS), "manifest.jsonl")
    assert not (out / ".logs").exists()  # refused before any work


@pytest.mark.blender
def test_stale_lock_of_a_dead_run_is_not_a_deadlock(tmp_path):
    """flock dies with its holder: a lock file left by a killed run does not block."""
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text("pid 12345 on deadhost\n")
    run_cli("generate", out, *ARGS[:2], "--categories", "cars", "--views", "1", *SMALL, check=0)
    assert len(instances(out)) == 3
