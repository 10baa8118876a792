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


def _debian_package(package: str, env: str, probe: str, folder: str | None = None) -> Path:
    """The unpacked files of a Debian package under tests/.assets (downloaded with apt-get,
    unpacked with dpkg -x into ``tests/.assets/<folder>``: nothing is installed), or the folder
    ``$env`` names; the folder that holds ``probe``."""
    given = os.environ.get(env)
    if given:
        return Path(given)
    target = ASSETS / (folder or package)
    found = list(target.rglob(probe)) if target.is_dir() else []
    if found:
        return found[0].parent
    target.mkdir(parents=True, exist_ok=True)
    debs = list(ASSETS.glob(f"{package}_*.deb"))
    if not debs:
        done = subprocess.run(["apt-get", "download", package], cwd=ASSETS, capture_output=True, text=True)
        if done.returncode != 0:
            pytest.fail(f"cannot fetch Debian's {package} (real test data): {done.stderr.strip()[-300:]}; run "
                        f"apt-get update first, or set {env} to an unpacked copy", pytrace=False)
        debs = list(ASSETS.glob(f"{package}_*.deb"))
    subprocess.run(["dpkg", "-x", str(debs[0]), str(target)], check=True)
    return next(target.rglob(probe)).parent


def assimp_models() -> Path:
    """Debian's ``assimp-testmodels`` (BSD-3-Clause, the Assimp project's own test files):
    its ``models`` folder, about a hundred OBJ, PLY, OFF, STL, glTF and GLB files, valid and
    broken, that no one here wrote."""
    return _debian_package("assimp-testmodels", "SHAPENETCOCO_ASSIMP_MODELS", "OFF")


def furniture_dir() -> Path:
    """Debian's ``sweethome3d-furniture``: the folder of its ``.sh3f`` libraries."""
    return _debian_package("sweethome3d-furniture", "SHAPENETCOCO_SH3D", "Scopia.sh3f", folder="sweethome3d")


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


#: two instances, two views each: the run that test_kills and test_generate interrupt and resume
INTERRUPTED_ARGS = ["--limit", "2", "--categories", "cars,chairs", "--views", "2", "--seed", "21", *SMALL]


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory) -> Path:
    """INTERRUPTED_ARGS run once without interruption: what every resumed run must equal."""
    out = tmp_path_factory.mktemp("kills") / "full"
    run_cli("generate", out, *INTERRUPTED_ARGS, check=0)
    return out


def card_command(out: Path) -> list[str]:
    """The equivalent command that OUT's dataset card (README.md) gives, split into words."""
    import shlex

    block = (out / "README.md").read_text().split("```bash\n", 1)[1].split("```", 1)[0]
    return shlex.split(block.replace("\\\n", " "))


@pytest.fixture(scope="session")
def procedural_again(procedural_dataset, tmp_path_factory) -> Path:
    """procedural_dataset made again, by the command its card gives, on two workers: the same
    seed must give the same dataset (test_generate), and the card's command the same config and
    files (test_export)."""
    args = card_command(procedural_dataset)
    assert args[:3] == ["shapenetcoco", "generate", "OUT"], args
    out = tmp_path_factory.mktemp("ds") / "again"
    run_cli("generate", out, *args[3:], "--workers", "2", "--no-progress", check=0)
    return out


def instances(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines() if line.strip()]


# ------------------------------------------------------------------ the blender marker
#
# `blender` marks the tests that start Blender (bpy) worker processes, so that
# `pytest -m "not blender"` runs the pure-Python rest in about a minute. A test gets it
#   - through a fixture: it uses, directly or through other fixtures, one of BLENDER_FIXTURES
#     (datasets made once per session or module with `generate`, a shared worker); or
#   - explicitly: `@pytest.mark.blender` on the test (or on one `pytest.param`), or
#     `pytestmark = pytest.mark.blender` in a module whose every test starts Blender.
# No test's source is read. The marker is checked both ways as the tests run, through the
# worker client's test hook (`_note_for_tests` in shapenetcoco/pipeline/blender.py): each
# worker start (or refused start) and each job for a running worker, in this process or in any
# process started with its environment (the CLI's), appends a line to the file that
# SHAPENETCOCO_BLENDER_LOG names (a temporary file per pytest run).
#   - an unmarked test runs with SHAPENETCOCO_NO_BLENDER=1 (set before its fixtures): a worker
#     start raises a RenderError that names the marker, and a test that used Blender anyway
#     (one that expected a failed instance, say) errors at teardown;
#   - a test marked explicitly that uses no BLENDER_FIXTURES fixture (getfixturevalue's count)
#     and passes without a worker starting or taking a job errors at teardown, asking to remove
#     the marker; so does the test whose setup made a BLENDER_FIXTURES fixture that started none.
# To re-check every marked test quickly: `SHAPENETCOCO_NO_BLENDER=1 pytest -m blender` refuses
# every start; the Blender tests then fail on the refusal, and a marked test or listed fixture
# that never tried to start a worker errors as above.
# Blender run outside WorkerProcess (`blender_scripts/devices.py`, the CLI's --device probe) is
# not seen by the hook.

# fixtures whose setup starts Blender (their users are Blender tests): procedural_dataset,
# procedural_again, uninterrupted and real_dataset here; in the modules test_original_compat (offset_dataset),
# test_preview (plain, coco), test_model (tiny), test_reference_output (outputs),
# test_verify (clean), test_scale (single), test_speed_quality (worker), test_cli_rough_edges
# (oriented), faults/test_hostile_inputs (hostile),
# faults/test_merge_safety (merge_shards),
# faults/test_texture_paths (rendered), faults/test_record_checks (recorded). real_meshes only unpacks meshes: not one of them.
BLENDER_FIXTURES = {"procedural_dataset", "procedural_again", "real_dataset", "offset_dataset", "plain", "coco",
                    "tiny", "outputs", "clean", "single", "worker", "oriented", "hostile", "uninterrupted",
                    "rendered", "merge_shards", "recorded"}
NO_BLENDER, BLENDER_LOG = "SHAPENETCOCO_NO_BLENDER", "SHAPENETCOCO_BLENDER_LOG"
_EXPLICIT = pytest.StashKey[bool]()  # marked by its own, its param's, its class's or its module's marker
_LOG_AT = pytest.StashKey[int]()  # size of the log when the test's setup began
_PASSED = pytest.StashKey[bool]()  # setup and call passed (not skipped)
_USED = pytest.StashKey[frozenset]()  # the fixtures it used, getfixturevalue's included
_blender_log: Path | None = None
_outer_no_blender: str | None = None


def pytest_configure(config):
    global _blender_log, _outer_no_blender
    import tempfile

    fd, name = tempfile.mkstemp(prefix="shapenetcoco-blender-", suffix=".log")
    os.close(fd)
    _blender_log = Path(name)
    os.environ[BLENDER_LOG] = name  # inherited by every process the tests start
    _outer_no_blender = os.environ.get(NO_BLENDER)


def pytest_unconfigure(config):
    if _blender_log is not None and os.environ.get(BLENDER_LOG) == str(_blender_log):
        os.environ.pop(BLENDER_LOG)
        _blender_log.unlink(missing_ok=True)


def _log_size() -> int:
    try:
        return _blender_log.stat().st_size
    except (AttributeError, OSError):
        return 0


def _blender_events(since: int) -> list[str]:
    """The hook's events ("start", "refused", "job") logged since offset ``since``."""
    try:
        with open(_blender_log, "rb") as f:
            f.seek(since)
            return [line.split()[-1].decode() for line in f.read().splitlines() if line.strip()]
    except (TypeError, OSError):
        return []


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.stash[_EXPLICIT] = item.get_closest_marker("blender") is not None
        if not item.stash[_EXPLICIT] and BLENDER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.blender)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    item.stash[_LOG_AT] = _log_size()
    item.stash[_PASSED] = True
    if item.get_closest_marker("blender") is None:  # before any fixture: session ones included
        os.environ[NO_BLENDER] = "1"


@pytest.fixture(autouse=True)
def _fixtures_used(request):
    """Notes the fixtures the test used, those it asked for with request.getfixturevalue too."""
    yield
    request.node.stash[_USED] = frozenset(request.fixturenames)


@pytest.hookimpl(wrapper=True)
def pytest_fixture_setup(fixturedef, request):
    before = _log_size()
    result = yield
    if fixturedef.argname in BLENDER_FIXTURES and not _blender_events(before):
        raise AssertionError(f"fixture {fixturedef.argname!r} is in BLENDER_FIXTURES (tests/conftest.py) "
                             "but started no Blender worker: remove it there, so that its tests run "
                             'in pytest -m "not blender"')
    return result


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    report = yield
    if call.when in ("setup", "call") and not report.passed:
        item.stash[_PASSED] = False
    if call.when == "teardown":
        if _outer_no_blender is None:
            os.environ.pop(NO_BLENDER, None)
        else:
            os.environ[NO_BLENDER] = _outer_no_blender
        events = _blender_events(item.stash.get(_LOG_AT, _log_size()))
        problem = None
        if item.get_closest_marker("blender") is None and events:
            what = {"start": "started a Blender worker", "refused": "tried to start a Blender worker",
                    "job": "gave a Blender worker a job"}
            problem = (f"this test {' and '.join(what[e] for e in sorted(set(events)) if e in what) or 'used Blender'}"
                       " (itself or in a process it started) but is not marked: mark it with @pytest.mark.blender")
        elif (item.stash.get(_EXPLICIT, False) and item.stash.get(_PASSED, False) and not events
              and not BLENDER_FIXTURES & item.stash.get(_USED, frozenset(item.fixturenames))):
            problem = ("this test is marked blender but started no Blender worker (neither it nor a process "
                       "it started ran one): remove its @pytest.mark.blender (or take it out of its module's "
                       "pytestmark), so that it runs in pytest -m \"not blender\"")
        if problem and report.passed:
            report.outcome = "failed"
            report.longrepr = problem
    return report
