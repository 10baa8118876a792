"""Shared fixtures: real assets and small datasets rendered once per test session.

Real meshes come from Debian's ``sweethome3d-furniture`` package (CC0 / CC-BY
models); the package is fetched with ``apt-get download`` and unpacked with
``dpkg -x`` into ``tests/.assets`` (git-ignored) unless ``SHAPENETCOCO_SH3D``
points at an unpacked copy (the folder holding ``*.sh3f``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

ROOT = Path(__file__).resolve().parent.parent
ASSETS = Path(__file__).resolve().parent / ".assets"
sys.path.insert(0, str(Path(__file__).resolve().parent))


def run_cli(*args, check=None, timeout=600, env=None):
    """Run the real CLI in a subprocess; returns CompletedProcess (text)."""
    proc = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=env)
    if check is not None and proc.returncode != check:
        raise AssertionError(f"exit {proc.returncode} != {check}\nstdout:{proc.stdout}\nstderr:{proc.stderr}")
    return proc


def cli_error(*args) -> str:
    """The one stderr line of a refused command (in process: no Blender, no subprocess)."""
    from click.testing import CliRunner

    from shapenetcoco import cli

    result = CliRunner().invoke(cli.main, [str(a) for a in args])
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def render_job(job: dict, folder: Path, timeout: float = 300) -> dict:
    """Write ``job`` to ``folder/job.json``, render it in a Blender worker of its own and
    close the worker; returns the worker's timings."""
    from shapenetcoco.pipeline.blender import WorkerProcess

    path = folder / "job.json"
    path.write_text(json.dumps(job))
    worker = WorkerProcess(folder / "worker.log")
    try:
        return worker.run(path, timeout)
    finally:
        worker.close()


def furniture_dir() -> Path:
    given = os.environ.get("SHAPENETCOCO_SH3D")
    if given:
        return Path(given)
    target = ASSETS / "sweethome3d"
    found = list(target.rglob("Scopia.sh3f"))
    if found:
        return found[0].parent
    target.mkdir(parents=True, exist_ok=True)
    debs = list(ASSETS.glob("sweethome3d-furniture_*.deb"))
    if not debs:
        # downloads the .deb into tests/.assets (nothing is installed)
        done = subprocess.run(["apt-get", "download", "sweethome3d-furniture"], cwd=ASSETS, capture_output=True,
                              text=True)
        if done.returncode != 0:
            pytest.fail("cannot fetch Debian's sweethome3d-furniture (the real test meshes): "
                        f"{done.stderr.strip()[-300:]}; run apt-get update first, or set SHAPENETCOCO_SH3D "
                        "to an unpacked copy", pytrace=False)
        debs = list(ASSETS.glob("sweethome3d-furniture_*.deb"))
    subprocess.run(["dpkg", "-x", str(debs[0]), str(target)], check=True)
    return next(target.rglob("Scopia.sh3f")).parent


def extract_model(library: str, folder: str, dest: Path) -> Path:
    """Unzip one model folder (OBJ+MTL+textures) of a .sh3f library into ``dest``; returns the OBJ."""
    with zipfile.ZipFile(furniture_dir() / f"{library}.sh3f") as z:
        for name in z.namelist():
            if name.startswith(folder + "/") and not name.endswith("/"):
                out = dest / Path(name).name
                out.write_bytes(z.read(name))
    return next(dest.glob("*.obj"))


def triangulated_copy(obj: Path, dest: Path) -> Path:
    """The same textured model with every face a triangle (Blender and trimesh split
    quads and n-gons differently, ~1e-3 NOCS apart from that alone)."""
    scene = trimesh.load(str(obj), force="mesh", process=False)
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / "model.obj"
    scene.export(str(out), file_type="obj", include_texture=True)
    return out


def planes_mesh(path: Path, n: int = 12) -> Path:
    """n parallel squares stacked along z: n hits per ray through them, far more than --layers."""
    verts, faces = [], []
    for i in range(n):
        z = -0.5 + i / (n - 1)
        base = len(verts)
        verts += [(-0.5, -0.4, z), (0.5, -0.4, z), (0.5, 0.4, z), (-0.5, 0.4, z)]
        faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    trimesh.Trimesh(np.array(verts), np.array(faces), process=False).export(str(path))
    return path


@pytest.fixture(scope="session")
def real_meshes(tmp_path_factory) -> Path:
    """A --meshes folder: triangulated textured children chair and car, the plane stack."""
    root = tmp_path_factory.mktemp("real_meshes")
    raw = tmp_path_factory.mktemp("raw_models")
    chair = extract_model("Scopia", "scopia/children_chair", raw / "chair") if (raw / "chair").mkdir() is None else None
    triangulated_copy(chair, root / "children_chair")
    car = extract_model("Scopia", "scopia/smart-car", raw / "car") if (raw / "car").mkdir() is None else None
    triangulated_copy(car, root / "smart_car")
    planes_mesh(root / "planes.obj")
    return root


SMALL = ["--width", "96", "--height", "72", "--samples", "4", "--no-progress"]


@pytest.fixture(scope="session")
def real_dataset(real_meshes, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "real"
    run_cli("generate", out, "--meshes", real_meshes, "--category", "chairs", "--variant", "plain",
            "--views", "3", "--layers", "3", "--seed", "3", *SMALL, check=0)
    return out


@pytest.fixture(scope="session")
def procedural_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "procedural"
    run_cli("generate", out, "--limit", "1", "--views", "3", "--seed", "5", *SMALL, check=0)
    return out


def instances(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines() if line.strip()]


# ------------------------------------------------------------------ the blender marker
#
# A test "starts Blender" when it uses a dataset fixture, or its module runs `generate`
# or a WorkerProcess anywhere; such tests get the `blender` marker, so that
# `pytest -m "not blender"` runs the pure-Python rest in seconds. To keep the marker
# honest, every other test runs with SHAPENETCOCO_NO_BLENDER=1, which makes starting a
# Blender worker fail with a message naming the marker.

BLENDER_FIXTURES = {"procedural_dataset", "real_dataset", "real_meshes", "offset_dataset", "plain", "coco",
                    "tiny", "outputs"}
BLENDER_CALLS = ('"generate"', "WorkerProcess(", "'generate'", "merge_shards(", "render_job(")


def starts_blender(item) -> bool:
    import inspect

    if BLENDER_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    try:
        source = inspect.getsource(item.module)
    except (OSError, TypeError, AttributeError):
        return True  # cannot tell: keep it out of the fast run
    return any(call in source for call in BLENDER_CALLS)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("blender") is None and starts_blender(item):
            item.add_marker(pytest.mark.blender)


@pytest.fixture(autouse=True)
def _no_blender_unless_marked(request, monkeypatch):
    if request.node.get_closest_marker("blender") is None:
        monkeypatch.setenv("SHAPENETCOCO_NO_BLENDER", "1")
