"""SIGKILL of the main process and of a Blender worker, ten times each, then resume:
the dataset verifies and its checksums equal an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shapenetcoco.dataset.contract import VIEW_FILES
from conftest import INTERRUPTED_ARGS as ARGS, ROOT, SMALL, instances, run_cli
from shapenetcoco.verify import verify

# uninterrupted (conftest): ARGS run once, shared with test_generate's resume test


def checksums(out: Path) -> dict:
    return {f"{r['synset']}/{r['model_id']}": r["files"] for r in instances(out)}


def start(out: Path, args=ARGS) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry))
    return found


def assert_consistent(out: Path) -> None:
    """No torn manifest line; every listed instance complete."""
    manifest = out / "manifest.jsonl"
    if not manifest.exists():
        return
    data = manifest.read_bytes()
    assert not data or data.endswith(b"\n"), "torn manifest line"
    for line in data.splitlines():
        record = json.loads(line)
        folder = out / record["split"] / record["synset"] / record["model_id"]
        assert len(list(folder.iterdir())) == len(VIEW_FILES) * record["views"]


def finish_and_compare(out: Path, uninterrupted: Path, args=ARGS) -> None:
    result = run_cli("generate", out, *args)
    assert result.returncode == 0, result.stderr
    assert checksums(out) == checksums(uninterrupted)
    assert not (out / ".partial").exists()
    report = verify(out, progress=False)
    assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]


def test_sigkill_main_process_ten_times(tmp_path, uninterrupted):
    rng = np.random.default_rng(1)
    out = tmp_path / "out"
    for _ in range(10):
        proc = start(out)
        time.sleep(float(rng.uniform(0.3, 3.0)))
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert_consistent(out)
    finish_and_compare(out, uninterrupted)


@pytest.mark.blender
def test_sigkill_blender_worker_ten_times(tmp_path):
    """Workers killed at random points as they appear; each run goes on without the instance."""
    args = ["--limit", "3", "--categories", "cars,airplanes", "--views", "2", "--seed", "22", *SMALL]
    uninterrupted = tmp_path / "full"
    run_cli("generate", uninterrupted, *args, check=0)
    rng = np.random.default_rng(2)
    out = tmp_path / "out"
    kills, killed = 0, set()
    for _ in range(40):
        if kills >= 10:
            break
        proc = start(out, args)
        while proc.poll() is None and kills < 10:
            fresh = [pid for pid in children(proc.pid) if pid not in killed]
            if not fresh:
                time.sleep(0.02)
                continue
            time.sleep(float(rng.uniform(0.0, 0.8)))
            for pid in fresh:
                try:
                    os.kill(pid, signal.SIGKILL)
                    kills += 1
                except ProcessLookupError:
                    pass
                killed.add(pid)
        assert proc.wait(timeout=120) in (0, 1)  # the run goes on after each crash
        assert_consistent(out)
        failures = out / "failures.jsonl"
        if failures.exists():
            for line in failures.read_text().splitlines():
                assert "crashed" in json.loads(line)["reason"], line
    assert kills >= 10
    finish_and_compare(out, uninterrupted, args)
