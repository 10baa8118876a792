"""The wheel carries everything a run needs, and unsupported Pythons get pip's own message.

bpy publishes wheels for CPython 3.11 (Blender 5.0) and 3.13 (Blender 5.1-5.3) only;
``requires-python`` excludes 3.12 so that pip says so, instead of failing on bpy.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(ROOT)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return next(out.glob("shapenetcoco-*.whl"))


def test_wheel_carries_scripts_and_manifests(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("shapenetcoco/blender_scripts/worker.py", "shapenetcoco/blender_scripts/scene_setup.py",
                   "shapenetcoco/blender_scripts/pinning.py", "shapenetcoco/manifests/categories.json",
                   "shapenetcoco/manifests/shapenetcore_taxonomy.json",
                   "shapenetcoco/manifests/variants/coco.json", "shapenetcoco/manifests/variants/plain.json",
                   "shapenetcoco/py.typed", "shapenetcoco/dataset/contract.py"):
        assert needed in names, f"{needed} is not in {wheel.name}"
    assert not any(n.startswith(("tests/", "benchmarks/", "blender_scripts/", "manifests/")) for n in names)


def python312() -> str | None:
    """A working CPython 3.12 (pyenv's shim may exist without the version installed)."""
    candidates = [str(p) for p in sorted(Path.home().glob(".pyenv/versions/3.12*/bin/python3.12"))]
    candidates += [shutil.which("python3.12") or ""]
    for candidate in filter(None, candidates):
        probe = subprocess.run([candidate, "-c", "import sys; print(sys.version_info[:2])"],
                               capture_output=True, text=True)
        if probe.returncode == 0 and probe.stdout.strip() == "(3, 12)":
            return candidate
    return None


def test_python_312_gets_pips_python_version_message(wheel, tmp_path):
    interpreter = python312()
    if interpreter is None:
        pytest.skip("no CPython 3.12 on this machine (the check needs one)")
    subprocess.run([interpreter, "-m", "venv", str(tmp_path / "v")], check=True, timeout=300)
    proc = subprocess.run([str(tmp_path / "v" / "bin" / "pip"), "install", "--no-deps", str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "requires a different Python" in proc.stderr, proc.stderr
    assert "bpy" not in proc.stderr
