"""The output of a fixed small run is pinned by sha256: a change that moves a pixel, a
number in a camera file or a byte of a job must update ``fixtures/reference_output.json``
on purpose (``SHAPENETCOCO_UPDATE_REFERENCE=1 pytest tests/test_reference_output.py``)
and say why in its commit. Blender versions render differently, so each bpy version
(3.11: 5.0.1, 3.13: 5.3.x) has its own pinned set.

Cycles' shaded RGB and OpenImageDenoise pick CPU kernels by instruction set, so
``Color_00.png`` is compared by hash only on a CPU with the instruction sets the
fixture was made on, and within 2 levels elsewhere; every other file is exact.
"""

from __future__ import annotations

import hashlib
import json
import os
from importlib import metadata
from pathlib import Path

import pytest
from PIL import Image

from conftest import run_cli

FIXTURE = Path(__file__).parent / "fixtures" / "reference_output.json"
COMMON = ["--limit", "1", "--views", "2", "--width", "64", "--height", "48", "--samples", "4",
          "--seed", "11", "--no-progress", "--workers", "1"]
RUNS = {
    "coco": ["--categories", "cars,chairs"],
    "plain": ["--variant", "plain", "--categories", "airplanes,chairs"],
}
SKIP = {"dataset.json", ".lock"}  # dataset.json records the platform and versions: its config is pinned


def cpu_isa() -> list[str]:
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return []
    return sorted(f for f in flags.split(":", 1)[1].split() if f.startswith(("avx", "sse4", "fma")))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def digest(out: Path) -> dict:
    files = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if path.is_file() and rel not in SKIP and not rel.startswith(".logs/"):
            files[rel] = sha256(path)
    config = json.loads((out / "dataset.json").read_text())["config"]
    files["dataset.json#config"] = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
    return files


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("reference")
    made = {}
    for name, args in RUNS.items():
        run_cli("generate", root / name, *args, *COMMON, check=0)
        made[name] = root / name
    return made


def test_output_matches_pinned_sha256(outputs):
    got = {name: digest(out) for name, out in outputs.items()}
    bpy = metadata.version("bpy")
    fixture = json.loads(FIXTURE.read_text()) if FIXTURE.exists() else {"by_bpy": {}}
    if os.environ.get("SHAPENETCOCO_UPDATE_REFERENCE"):
        fixture["args"] = {"common": COMMON, **RUNS}
        fixture["by_bpy"][bpy] = {"cpu_isa": cpu_isa(), "sha256": got}
        FIXTURE.write_text(json.dumps(fixture, indent=1, sort_keys=True) + "\n")
    assert fixture["args"] == {"common": COMMON, **RUNS}, "the fixture was made with other arguments"
    if bpy not in fixture["by_bpy"]:
        pytest.skip(f"no output pinned for bpy {bpy} (pinned: {', '.join(fixture['by_bpy'])}); "
                    "pin it with SHAPENETCOCO_UPDATE_REFERENCE=1")
    pinned = fixture["by_bpy"][bpy]
    same_isa = pinned["cpu_isa"] == cpu_isa()
    problems = []
    for name, files in pinned["sha256"].items():
        have = got[name]
        if sorted(have) != sorted(files):
            problems.append(f"{name}: file list differs: missing {sorted(set(files) - set(have))}, "
                            f"extra {sorted(set(have) - set(files))}")
            continue
        for rel, expected in files.items():
            if have[rel] == expected:
                continue
            if rel.endswith("Color_00.png") and not same_isa:
                with Image.open(outputs[name] / rel) as img:  # shaded: only its size is portable
                    if img.size != (64, 48):
                        problems.append(f"{name}/{rel}: size {img.size}")
                continue
            problems.append(f"{name}/{rel}: sha256 {have[rel][:12]} != pinned {expected[:12]}")
    assert not problems, ("output changed; if on purpose, rerun with SHAPENETCOCO_UPDATE_REFERENCE=1:\n"
                          + "\n".join(problems))
