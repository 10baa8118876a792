"""verify on a freshly generated dataset, and a corruption suite: each damage must fail
with a message naming the file, also when the manifest's checksums were rewritten to match
(so the content and geometry checks, not only the checksums, catch it)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import SMALL, run_cli
from shapenetcoco.dataset.exr import read_channels, write_channels
from shapenetcoco.verify import verify


@pytest.fixture(scope="session")
def clean(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("verify") / "clean"
    run_cli("generate", out, "--limit", "1", "--categories", "cars,chairs", "--views", "3",
            "--seed", "7", "--width", "128", "--height", "96", *SMALL[4:], check=0)
    return out


def records(out: Path) -> list[dict]:
    return [json.loads(l) for l in (out / "manifest.jsonl").read_text().splitlines() if l.strip()]


def first_instance(out: Path) -> tuple[dict, Path]:
    r = sorted(records(out), key=lambda r: r["model_id"])[0]
    return r, out / r["split"] / r["synset"] / r["model_id"]


def resign(out: Path) -> None:
    """Rewrite every manifest checksum to match the files as they are now."""
    lines = []
    for r in records(out):
        for rel in list(r["files"]):
            path = out / rel
            if path.exists():
                data = path.read_bytes()
                r["files"][rel] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
        lines.append(json.dumps(r, sort_keys=True))
    (out / "manifest.jsonl").write_text("\n".join(lines) + "\n")


def rewrite_exr(path: Path, change) -> None:
    ch = read_channels(path)
    change(ch)
    write_channels(path, ch)


def truncated_exr(out, folder):
    p = folder / "frame_00000001_Layers.exr"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return p


def deleted_png(out, folder):
    p = folder / "frame_00000002_NOXRayTL_01.png"
    p.unlink()
    return p


def changed_png_byte(out, folder):
    p = folder / "frame_00000000_NOXRayTL_00.png"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    return p


def swapped_poses(out, folder):
    a, b = folder / "frame_00000000_Camera.json", folder / "frame_00000001_Camera.json"
    ta, tb = a.read_text(), b.read_text()
    a.write_text(tb)
    b.write_text(ta)
    return folder / "frame_00000000"


def swapped_nocs_channels(out, folder):
    p = folder / "frame_00000000_Layers.exr"

    def swap(ch):
        ch["nocs_00.R"], ch["nocs_00.B"] = ch["nocs_00.B"].copy(), ch["nocs_00.R"].copy()
    rewrite_exr(p, swap)
    return p


def flipped_color(out, folder):
    p = folder / "frame_00000002_Color_00.png"
    Image.open(p).transpose(Image.FLIP_LEFT_RIGHT).save(p)
    return p


def flipped_layers(out, folder):
    p = folder / "frame_00000001_Layers.exr"
    rewrite_exr(p, lambda ch: ch.update({k: v[:, ::-1].copy() for k, v in ch.items()}))
    return p


def mask_disagrees(out, folder):
    p = folder / "frame_00000000_Layers.exr"

    def hole(ch):
        m = ch["mask_00.Y"]
        rows, cols = np.nonzero(m)
        m[rows[: len(rows) // 3], cols[: len(rows) // 3]] = 0
    rewrite_exr(p, hole)
    return p


def nan_in_map(out, folder):
    p = folder / "frame_00000002_Layers.exr"

    def poison(ch):
        ch["depth_01.Z"][3, 5] = np.nan
    rewrite_exr(p, poison)
    return p


def two_splits(out, folder):
    r, _ = first_instance(out)
    other = "val" if r["split"] != "val" else "test"
    with open(out / "splits" / f"{other}.txt", "a") as f:
        f.write(f"{r['synset']}/{r['model_id']}\n")
    return f"{r['synset']}/{r['model_id']}"


def wrong_focal(out, folder):
    meta = json.loads((out / "dataset.json").read_text())
    meta["intrinsics"]["K"][0][0] *= 1.05
    (out / "dataset.json").write_text(json.dumps(meta))
    return "Camera.json"


def half_written(out, folder):
    stray = folder.parent / "proc-halfwritten0000"
    stray.mkdir()
    for p in sorted(folder.iterdir())[:7]:
        shutil.copy(p, stray / p.name)
    return stray


CORRUPTIONS = [truncated_exr, deleted_png, changed_png_byte, swapped_poses, swapped_nocs_channels,
               flipped_color, flipped_layers, mask_disagrees, nan_in_map, two_splits, wrong_focal,
               half_written]


def test_clean_dataset_passes(clean, tmp_path):
    report = tmp_path / "report.json"
    result = run_cli("verify", clean, "--json", report, "--no-progress", "--workers", "2")
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.startswith("OK: 2 instances")
    data = json.loads(report.read_text())
    for key, stats in data["instances"].items():
        assert stats["ok"]
        assert stats["reprojection_px_p99"] < 0.05
        assert stats["dlt_rms_px_max"] < 0.05 and stats["dlt_centre_error_diagonals_max"] < 1e-3
        assert stats["chamfer_x100"] is not None and stats["chamfer_x100"] < 0.3


@pytest.mark.parametrize("corrupt", CORRUPTIONS, ids=lambda f: f.__name__)
@pytest.mark.parametrize("resigned", [False, True], ids=["as-is", "checksums-rewritten"])
def test_corruption_is_caught(clean, tmp_path, corrupt, resigned):
    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    _, folder = first_instance(out)
    named = corrupt(out, folder)
    if resigned:
        resign(out)
    report = verify(out, progress=False)
    assert not report.ok
    needle = named.name if isinstance(named, Path) else str(named)
    messages = [f"{p.path}: {p.message}" for p in report.all_problems()]
    assert any(needle in m for m in messages), (needle, messages)


def test_cli_failure_output_and_quick(clean, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    _, folder = first_instance(out)
    nan_in_map(out, folder)
    result = run_cli("verify", out, "--quick", "--no-progress")
    assert result.returncode == 1
    assert "FAIL content:" in result.stdout and "frame_00000002_Layers.exr" in result.stdout
    assert "NaN" in result.stdout and result.stdout.strip().splitlines()[-1].startswith("FAILED")
    assert run_cli("verify", tmp_path / "nothing", "--no-progress").returncode == 2


def test_in_progress_is_reported(clean, tmp_path):
    import fcntl

    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    with open(out / ".lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write("pid 99 on somewhere")
        f.flush()
        result = run_cli("verify", out, "--quick", "--no-progress")
    assert result.returncode == 1 and "generation in progress" in result.stderr


def test_real_meshes_verify(real_dataset):
    """External textured meshes (quads, n-gons): the recorded source path is sampled for the Chamfer check."""
    report = verify(real_dataset, progress=False)
    assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]
    chamfers = {r.key: r.stats["chamfer_x100"] for r in report.instances}
    assert all(c is not None and c < 0.3 for c in chamfers.values()), chamfers


# ---------------------------------------------------------------- notes, skips, --strict, --meshes

LOADER_CACHES = ("glob.cache", "all_glob.cache", "dirs.cache")


def with_loader_caches(src: Path, out: Path) -> list[str]:
    """A copy of ``src`` with the original X-NOCS loaders' caches in its split and synset folders."""
    shutil.copytree(src, out)
    r = records(out)[0]
    written = []
    for folder in (Path(r["split"]), Path(r["split"]) / r["synset"]):
        for name in LOADER_CACHES:
            (out / folder / name).write_bytes(b"\x80\x04\x95cached glob\x94.")
            written.append(str(folder / name))
    (out / "notes.txt").write_text("a user's file beside the dataset\n")
    return written + ["notes.txt"]


@pytest.mark.parametrize("quick", [False, True], ids=["full", "quick"])
def test_loader_caches_are_notes(procedural_dataset, tmp_path, quick):
    out = tmp_path / "ds"
    foreign = with_loader_caches(procedural_dataset, out)
    args = ["--quick"] if quick else []
    report = tmp_path / "report.json"
    result = run_cli("verify", out, *args, "--json", report, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    for path in foreign:
        line = next((l for l in lines if l.startswith(f"NOTE structure: {path}: ")), None)
        assert line is not None, (path, result.stdout)
        assert "not written by shapenetcoco" in line and "left alone" in line
        assert ("X-NOCS loaders" in line) == path.endswith(".cache")
    assert not any(l.startswith("FAIL") for l in lines), result.stdout
    assert lines[-1].startswith(f"OK: {len(records(out))} instances") and f"{len(foreign)} notes" in lines[-1]
    assert ("not checked: geometry (--quick)" in lines[-1]) == quick, lines[-1]
    data = json.loads(report.read_text())
    assert data["ok"] and not data["problems"]
    assert sorted(n["path"] for n in data["notes"]) == sorted(foreign)
    assert data["skipped"] == ([{"check": "geometry", "reason": "--quick", "all": True, "instances": []}]
                               if quick else [])
    strict = run_cli("verify", out, *args, "--strict", "--no-progress")
    assert strict.returncode == 1, strict.stdout + strict.stderr
    assert f"FAIL structure: {foreign[0]}: " in strict.stdout
    assert strict.stdout.splitlines()[-1].startswith("FAILED")
    assert ("FAIL not checked: geometry (--quick)" in strict.stdout) == quick


def test_foreign_file_in_instance_folder_still_fails(procedural_dataset, tmp_path):
    """The instance folder is ours: a file there that the contract does not name means the data changed."""
    out = tmp_path / "ds"
    shutil.copytree(procedural_dataset, out)
    _, folder = first_instance(out)
    (folder / "glob.cache").write_bytes(b"cached")
    report = verify(out, quick=True, progress=False)
    assert not report.ok
    assert any(p.path.endswith("glob.cache") for p in report.all_problems())


def test_empty_category_and_split_folders(procedural_dataset, tmp_path):
    """generate makes <split>/<synset>/ for every requested category: empty ones are fine, no note."""
    out = tmp_path / "ds"
    shutil.copytree(procedural_dataset, out)
    (out / "val" / "02958343").mkdir(parents=True, exist_ok=True)
    for split in ("train", "val", "test"):
        (out / split).mkdir(exist_ok=True)
        (out / split / "03001627").mkdir(exist_ok=True)
    result = run_cli("verify", out, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "NOTE" not in result.stdout and "note" not in result.stdout.splitlines()[-1]
    assert "not checked" not in result.stdout


def test_missing_out_is_named(tmp_path):
    result = run_cli("verify", tmp_path / "nonexistent", "--no-progress")
    assert result.returncode == 2 and "does not exist" in result.stderr, result.stderr
    (tmp_path / "empty").mkdir()
    result = run_cli("verify", tmp_path / "empty", "--no-progress")
    assert result.returncode == 2 and "is not a dataset" in result.stderr, result.stderr


@pytest.fixture
def moved_meshes(real_dataset, tmp_path) -> tuple[Path, Path]:
    """A copy of real_dataset whose input meshes moved: the recorded paths are gone, the meshes
    now lie in a new folder as ``<model_id>/model.obj``. Returns (dataset, new mesh folder)."""
    out, new = tmp_path / "ds", tmp_path / "new_meshes"
    shutil.copytree(real_dataset, out)
    lines = []
    for r in records(out):
        source = Path(r["source"]["root"]) / r["source"]["path"]  # the root as given, the path below it
        (new / r["model_id"]).mkdir(parents=True)
        shutil.copy(source, new / r["model_id"] / "model.obj")
        r["source"] = dict(r["source"], root=str(tmp_path / "moved_away"))  # no longer there
        lines.append(json.dumps(r, sort_keys=True))
    (out / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    return out, new


def test_moved_meshes_are_named_and_found(moved_meshes, tmp_path):
    out, new = moved_meshes
    n = len(records(out))
    report = tmp_path / "report.json"
    result = run_cli("verify", out, "--json", report, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    summary = result.stdout.splitlines()[-1]
    assert summary.startswith("OK: ")
    assert (f"not checked: Chamfer to the mesh for {n} instance{'s' if n > 1 else ''} "
            "(mesh not found: pass --meshes DIR)") in summary, summary
    data = json.loads(report.read_text())
    assert [s["check"] for s in data["skipped"]] == ["Chamfer to the mesh"]
    assert sorted(data["skipped"][0]["instances"]) == sorted(data["instances"])
    assert all(s["chamfer_x100"] is None for s in data["instances"].values())

    result = run_cli("verify", out, "--meshes", new, "--json", report, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "not checked" not in result.stdout and "Chamfer x100 median" in result.stdout
    data = json.loads(report.read_text())
    assert data["skipped"] == []
    for key, stats in data["instances"].items():
        assert stats["chamfer_x100"] is not None and stats["chamfer_x100"] < 0.3, (key, stats)
        assert Path(stats["mesh"]) == (new / key.split("/")[1] / "model.obj").resolve()

    strict = run_cli("verify", out, "--strict", "--no-progress")
    assert strict.returncode == 1, strict.stdout + strict.stderr
    assert "FAIL not checked: Chamfer to the mesh" in strict.stdout
    assert run_cli("verify", out, "--strict", "--meshes", new, "--no-progress").returncode == 0


def test_mesh_lookup_layouts(tmp_path):
    """--meshes DIR: the layouts generate reads, in order, and never a path out of DIR."""
    from shapenetcoco.verify.geometry import find_mesh

    def touch(path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("v 0 0 0\n")
        return path.resolve()

    record = {"synset": "03001627", "model_id": "abc", "source": "/old/root/sub/abc/mesh.ply"}
    out = tmp_path / "out"
    layouts = [("03001627", "abc", "model.obj"), ("03001627", "abc", "models", "model_normalized.obj"),
               ("abc", "model.obj"), ("abc", "mesh.ply"), ("abc.ply",), ("old", "root", "sub", "abc", "mesh.ply"),
               ("sub", "abc", "mesh.ply"), ("mesh.ply",)]
    root = tmp_path / "all"
    paths = [touch(root.joinpath(*parts)) for parts in layouts]
    for expected in paths:  # each is found first while it is there, then removed
        assert find_mesh(out, record, root) == (expected, "")
        expected.unlink()
    assert find_mesh(out, record, root) == (None, f"mesh not found in {root}")
    assert find_mesh(out, record, None) == (None, "mesh not found: pass --meshes DIR")
    # any one mesh file in DIR/<model_id>/, whatever its name
    only = touch(tmp_path / "one" / "abc" / "chair.glb")
    assert find_mesh(out, record, tmp_path / "one") == (only, "")
    touch(tmp_path / "one" / "abc" / "other.stl")  # two: ambiguous, not taken
    assert find_mesh(out, record, tmp_path / "one")[0] is None
    # never out of DIR: a model id with "..", a symlinked folder
    touch(tmp_path / "outside" / "model.obj")
    (tmp_path / "jail").mkdir()
    assert find_mesh(out, dict(record, model_id="../outside"), tmp_path / "jail")[0] is None
    (tmp_path / "jail" / "abc").symlink_to(tmp_path / "outside")
    assert find_mesh(out, record, tmp_path / "jail")[0] is None
    # the recorded path itself when it is still there
    kept = touch(tmp_path / "kept" / "mesh.ply")
    assert find_mesh(out, dict(record, source=str(kept)), tmp_path / "jail") == (kept, "")
    assert find_mesh(out, dict(record, source=str(kept)), None) == (kept, "")


# ---------------------------------------------------------------- paths from the manifest are data


def add_manifest_file(out: Path, rel: str, info: dict) -> None:
    """Add ``rel: info`` to the first instance's "files" (nothing else is touched or read)."""
    lines = [json.loads(l) for l in (out / "manifest.jsonl").read_text().splitlines() if l.strip()]
    lines.sort(key=lambda r: r["model_id"])
    lines[0]["files"][rel] = info
    (out / "manifest.jsonl").write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in lines))


@pytest.mark.parametrize("kind", ["regular", "fifo"])
def test_manifest_key_out_of_the_dataset_is_refused(procedural_dataset, tmp_path, kind):
    """``train/../../outside/secret.txt`` with its true sha256 and size: refused, named, never read
    (as a FIFO, opening it would block verify for ever)."""
    import os

    out = tmp_path / "ds" / "out"
    shutil.copytree(procedural_dataset, out)
    secret = tmp_path / "ds" / "outside" / "secret.txt"
    secret.parent.mkdir()
    data = b"not part of the dataset\n"
    secret.write_bytes(data)
    key = "train/../../outside/secret.txt"
    assert (out / key).resolve() == secret.resolve()
    add_manifest_file(out, key, {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)})
    if kind == "fifo":
        secret.unlink()
        os.mkfifo(secret)
    for args in ([], ["--quick"]):
        result = run_cli("verify", out, *args, "--no-progress", timeout=120)
        assert result.returncode == 1, result.stdout + result.stderr
        lines = [l for l in result.stdout.splitlines() if key in l]
        assert len(lines) == 1 and lines[0].startswith(f"FAIL structure: {key}: "), result.stdout
        assert "not a path inside the dataset" in lines[0] and "not read" in lines[0]
        assert "Traceback" not in result.stderr


def test_device_key_does_not_hang(procedural_dataset, tmp_path):
    """``/dev/zero`` with ``bytes: 0``: a problem line at once (hashing it would never end)."""
    import time

    out = tmp_path / "ds"
    shutil.copytree(procedural_dataset, out)
    add_manifest_file(out, "/dev/zero", {"sha256": hashlib.sha256(b"").hexdigest(), "bytes": 0})
    start = time.monotonic()
    result = run_cli("verify", out, "--quick", "--no-progress", timeout=60)
    assert time.monotonic() - start < 30
    assert result.returncode == 1, result.stdout + result.stderr
    assert any(l.startswith("FAIL structure: /dev/zero: ") for l in result.stdout.splitlines()), result.stdout


def test_fifo_in_instance_folder_does_not_hang(procedural_dataset, tmp_path):
    import os

    out = tmp_path / "ds"
    shutil.copytree(procedural_dataset, out)
    _, folder = first_instance(out)
    target = folder / "frame_00000001_Layers.exr"
    target.unlink()
    os.mkfifo(target)
    result = run_cli("verify", out, "--no-progress", timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "frame_00000001_Layers.exr: not a regular file" in result.stdout, result.stdout


@pytest.mark.parametrize("field,value", [("model_id", "../../escaped"), ("split", "../train"),
                                         ("synset", "/etc"), ("views", 10 ** 12), ("files", "x")])
def test_unsafe_record_is_one_problem(procedural_dataset, tmp_path, field, value):
    out = tmp_path / "ds"
    shutil.copytree(procedural_dataset, out)
    lines = records(out)
    lines[0][field] = value
    (out / "manifest.jsonl").write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in lines))
    result = run_cli("verify", out, "--no-progress", timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stdout + result.stderr
    named = [l for l in result.stdout.splitlines() if l.startswith("FAIL structure: manifest.jsonl:1: ")]
    assert len(named) == 1 and field in named[0] and "not checked" in named[0], result.stdout


def test_unexpected_error_is_one_problem_line(procedural_dataset, tmp_path, monkeypatch):
    """An error no check foresaw stops that instance's checks with one line, not the run."""
    from shapenetcoco.verify import instance

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(instance, "check_geometry", broken)
    report = verify(procedural_dataset, progress=False)
    assert not report.ok
    lines = [f"{p.check}: {p.path}: {p.message}" for p in report.all_problems()]
    assert len(lines) == len(report.instances), lines
    assert all(l.startswith("geometry: ") and "LinAlgError: Singular matrix" in l for l in lines), lines


def test_malformed_camera_is_named(procedural_dataset, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(procedural_dataset, out)
    _, folder = first_instance(out)
    cam = folder / "frame_00000000_Camera.json"
    data = json.loads(cam.read_text())
    data["K"] = [[1.0]]
    cam.write_text(json.dumps(data))
    resign(out)
    result = run_cli("verify", out, "--no-progress", timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert "frame_00000000_Camera.json: unreadable camera" in result.stdout, result.stdout


# ---------------------------------------------------------------- numerics: DLT, Chamfer, background


def test_dlt_degenerate_points():
    from shapenetcoco.verify.geometry import dlt_degenerate
    from shapenetcoco.verify.report import Tolerances

    rng = np.random.default_rng(0)
    tol = Tolerances()
    assert dlt_degenerate(rng.uniform(size=(11, 3)), 1.0, tol) == "fewer than 12 points in a view"
    plane = np.c_[rng.uniform(size=(500, 2)), np.zeros(500)] @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    assert dlt_degenerate(plane, 1.0, tol) == "nearly coplanar points in a view"
    line = np.outer(rng.uniform(size=100), [1.0, 2.0, 3.0])
    assert dlt_degenerate(line, 1.0, tol) == "nearly coplanar points in a view"
    assert dlt_degenerate(rng.uniform(size=(500, 3)), 1.0, tol) is None


def test_wrong_mesh_fails_the_one_way_chamfer(clean, tmp_path):
    """The two instances' carried meshes swapped (checksums rewritten): their maps are far from the mesh."""
    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    a, b = sorted(records(out), key=lambda r: r["model_id"])
    pa, pb = (out / "sources" / r["synset"] / r["model_id"] / "model.obj" for r in (a, b))
    ta, tb = pa.read_bytes(), pb.read_bytes()
    pa.write_bytes(tb)
    pb.write_bytes(ta)
    resign(out)
    report = verify(out, progress=False)
    assert not report.ok
    far = [p for p in report.all_problems() if "far from the mesh surface" in p.message]
    assert len(far) == 2, [f"{p.path}: {p.message}" for p in report.all_problems()]


def test_rgb_filter_matches_the_render_settings():
    """verify's reach of the RGB filter is the shaded render's filter (blender_scripts/scene_setup.py)."""
    import ast

    from conftest import ROOT
    from shapenetcoco.verify.mesh import RGB_FILTER_WIDTH_PX

    tree = ast.parse((ROOT / "blender_scripts" / "scene_setup.py").read_text())
    shading = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "set_shading_quality")
    values = {t.attr: n.value.value for n in ast.walk(shading) if isinstance(n, ast.Assign)
              for t in n.targets if isinstance(t, ast.Attribute) and isinstance(n.value, ast.Constant)}
    assert values["pixel_filter_type"] == "BLACKMAN_HARRIS" and values["filter_width"] == RGB_FILTER_WIDTH_PX


def sliver_scene():
    """A 40x30 view of a triangle seen nearly edge-on: thinner than a pixel, so no pixel centre of
    the mask hits it, while the antialiased RGB shows it as a faint line."""
    from shapenetcoco.verify.mesh import edge_footprint

    K = np.array([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]])
    w2c = np.eye(4)
    w2c[2, 3] = 3.0
    vertices = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.004, 0.3]])
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    return K, w2c, vertices, edges, edge_footprint(vertices, edges, K, w2c, (30, 40))


def test_edge_footprint_marks_thin_geometry():
    K, w2c, vertices, edges, marks = sliver_scene()
    # the line v = 14.5..14.55, u = 6.2..32.8 reaches the centres of rows 14 and 15 (within 0.75 px);
    # the marks are conservative by up to a pixel more
    assert marks[14:16, 6:34].all()
    rows, cols = np.nonzero(marks)
    assert set(rows) <= {13, 14, 15, 16} and cols.min() >= 4 and cols.max() <= 35


def test_background_check_near_thin_geometry():
    """Color_00 differing along a sliver the mask misses: explained by the mesh; without it only
    named as not checked; a blob no geometry reaches still fails."""
    from shapenetcoco.verify.instance import THIN, check_color

    K, w2c, vertices, edges, _ = sliver_scene()

    class Mesh:
        reason = "mesh not found: pass --meshes DIR"

        def __init__(self, present):
            self.present = present
            self.vertices = vertices

        def get(self):
            return self if self.present else None

        def edges(self):
            return edges

    mask = np.zeros((30, 40), dtype=bool)
    mask[14, 6:9] = True  # where the sliver is thickest a few pixel centres are hit
    color = np.full((30, 40, 3), 255, dtype=np.uint8)
    color[14, 9:33] = 200  # the rest of the sliver: partial coverage, away from the mask
    camera = {"background": {"kind": "white"}}

    def run(image, mesh):
        failed, skipped = [], []
        check_color(image, mask, camera, None, {}, "Color_00.png", lambda m, n: failed.append(m),
                    lambda c, r: skipped.append((c, r)), mesh=mesh, K=K, w2c=w2c)
        return failed, skipped

    assert run(color, Mesh(True)) == ([], [])
    assert run(color, Mesh(False)) == ([], [(THIN, "mesh not found: pass --meshes DIR")])
    blob = color.copy()
    blob[2:8, 30:38] = 40
    failed, _ = run(blob, Mesh(True))
    assert len(failed) == 1 and "where no geometry of the mesh reaches" in failed[0]


# ---------------------------------------------------------------- what a run covers: sampled checks, --sample

def summary_of(result) -> str:
    return result.stdout.strip().splitlines()[-1]


def sampled_pixels(out: Path, record: dict, index: int, color: np.ndarray, pixels: int = 4096, seed: int = 0):
    """The flat indices of the pixels the background check samples in view ``index`` (as
    ``verify/background.py`` picks them) and the pixels it judges (far from the mask)."""
    from shapenetcoco.verify.background import dilate, sample_rng
    from shapenetcoco.verify.report import Tolerances

    folder = out / record["split"] / record["synset"] / record["model_id"]
    mask = read_channels(folder / f"frame_{index:08d}_Layers.exr")["mask_00.Y"] > 0.5
    far = ~dilate(mask, Tolerances().background_halo_px)
    judged = np.flatnonzero(far)
    rng = sample_rng(seed, f"{record['synset']}/{record['model_id']}", index)
    return judged[rng.choice(judged.size, size=pixels, replace=False)], judged, mask


def test_sampled_background_is_named(clean, tmp_path):
    """The panorama background is compared at seeded pixels, and the summary and --json say so."""
    report = tmp_path / "r.json"
    result = run_cli("verify", clean, "--quick", "--json", report, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    data = json.loads(report.read_text())
    assert data["background_pixels"] == 4096 and data["background_views"]["sampled"] >= 1, data["background_views"]
    assert "Color_00 against the background at 4096 seeded pixels in " in summary_of(result)
    assert data["hashes"]["files"] > 0 and data["hashes"]["bytes"] > 0 and data["hashes"]["bytes_per_second"] > 0
    assert f"hashed {data['hashes']['files']} files" in summary_of(result)
    every = run_cli("verify", clean, "--quick", "--background-pixels", "all", "--json", report, "--no-progress")
    assert every.returncode == 0 and "seeded pixels" not in summary_of(every), every.stdout
    assert json.loads(report.read_text())["background_views"]["sampled"] == 0


@pytest.mark.parametrize("resigned", [False, True], ids=["as-is", "checksums-rewritten"])
def test_background_changed_off_the_sampled_pixels(clean, tmp_path, resigned):
    """Color_00's background changed on 1.5 % of the judged pixels, none of them sampled: the hash
    check catches it; with the checksums rewritten it is the price of sampling (docs/accuracy.md,
    "Sampled checks"): the run passes saying what it sampled, and --background-pixels all or
    another --seed catches it."""
    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    record, folder = first_instance(out)
    path = folder / "frame_00000001_Color_00.png"
    color = np.asarray(Image.open(path).convert("RGB")).copy()
    pick, judged, mask = sampled_pixels(out, record, 1, color)
    rows, cols = np.nonzero(mask)
    H, W = mask.shape
    r, c = np.divmod(judged, W)
    away = (r < rows.min() - 12) | (r > rows.max() + 12) | (c < cols.min() - 12) | (c > cols.max() + 12)
    candidates = np.setdiff1d(judged[away], pick)
    changed = np.random.default_rng(3).choice(candidates, size=int(0.015 * judged.size), replace=False)
    flat = color.reshape(-1, 3)
    flat[changed] = (flat[changed].astype(int) + 128) % 256  # 128 levels from the background
    Image.fromarray(color).save(path)
    if resigned:
        resign(out)
    result = run_cli("verify", out, "--quick", "--no-progress")
    if not resigned:
        assert result.returncode == 1 and f"FAIL structure: {path.relative_to(out)}: " in result.stdout, \
            result.stdout  # its size or sha256 differs from the manifest
        return
    assert result.returncode == 0, result.stdout
    assert "at 4096 seeded pixels" in summary_of(result)
    for args in (["--background-pixels", "all"], ["--seed", "1"]):
        caught = run_cli("verify", out, "--quick", "--no-progress", *args)
        assert caught.returncode == 1, (args, caught.stdout)
        assert f"FAIL content: {path.relative_to(out)}: differs from the recorded background" in caught.stdout


def test_background_changed_on_a_sampled_pixel_is_judged_in_full(clean, tmp_path):
    """A sampled pixel that differs sends the view to the full check: its message and figures are
    those of a check of every pixel."""
    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    flipped_color(out, first_instance(out)[1])
    resign(out)
    runs = [run_cli("verify", out, "--quick", "--no-progress", *args) for args in ([], ["--background-pixels", "all"])]
    lines = [[l for l in r.stdout.splitlines() if l.startswith("FAIL ") and "Color_00" in l] for r in runs]
    assert all(r.returncode == 1 for r in runs) and lines[0] == lines[1] and len(lines[0]) == 1, lines


def test_sample_checks_the_chosen_instances_in_full(clean, tmp_path):
    """--sample 1 of 2: the other instance gets the structure, hash and record checks, and is named
    as not checked; a change of its maps is caught by its hash, a consistent change of its
    cameras by the record check, and one of its maps with the checksums rewritten only by
    checking it in full (--strict fails the sampled run)."""
    from shapenetcoco.verify.sample import choose

    keys = sorted(f"{r['synset']}/{r['model_id']}" for r in records(clean))
    (chosen,) = choose(keys, 1, 0).chosen
    other = next(k for k in keys if k != chosen)
    report = tmp_path / "r.json"
    result = run_cli("verify", clean, "--sample", "1", "--json", report, "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "sampled 1 of 2 instances (--sample 1 --seed 0), the other 1 for structure, hashes and record only" \
        in summary_of(result)
    assert ("not checked: content, camera and geometry for 1 instance (not in --sample 1 --seed 0: structure, "
            "hashes and record checked)") in summary_of(result)
    data = json.loads(report.read_text())
    assert data["sample"]["chosen"] == [chosen] and data["sample"]["checked_in_full"] == 1
    assert data["instances"][other]["skipped"][0]["check"] == "content, camera and geometry"
    assert "reprojection_px_p99" in data["instances"][chosen] and "reprojection_px_p99" not in data["instances"][other]

    def damaged(corrupt, resigned: bool, name: str = "") -> Path:
        out = tmp_path / f"{corrupt.__name__}-{resigned}{name}"
        shutil.copytree(clean, out)
        record = next(r for r in records(out) if f"{r['synset']}/{r['model_id']}" == other)
        corrupt(out, out / record["split"] / record["synset"] / record["model_id"])
        if resigned:
            resign(out)
        return out

    out = damaged(swapped_nocs_channels, False)
    result = run_cli("verify", out, "--sample", "1", "--no-progress")
    assert result.returncode == 1 and "frame_00000000_Layers.exr: size " in result.stdout, result.stdout  # or sha256
    out = damaged(swapped_poses, True)
    result = run_cli("verify", out, "--sample", "1", "--no-progress")
    assert result.returncode == 1 and "FAIL record: " in result.stdout, result.stdout
    out = damaged(swapped_nocs_channels, True)
    result = run_cli("verify", out, "--sample", "1", "--no-progress")
    assert result.returncode == 0 and "not checked: content, camera and geometry for 1 instance" in result.stdout
    assert run_cli("verify", out, "--sample", "1", "--strict", "--no-progress").returncode == 1
    assert run_cli("verify", out, "--sample", "2", "--no-progress").returncode == 1
    left_out = damaged(swapped_nocs_channels, False, "-left-out")
    result = run_cli("verify", left_out, "--sample", "1", "--unsampled", "skip", "--quick", "--no-progress")
    assert result.returncode == 0, result.stdout
    assert "the other 1 left out" in summary_of(result)
    assert "every instance check for 1 instance (left out: --sample 1 --seed 0 --unsampled skip)" in summary_of(result)


@pytest.mark.parametrize("args, says", [(["--workers", "0"], "--workers: must be between 1 and 256"),
                                        (["--workers", "many"], "--workers: must be a number or auto"),
                                        (["--sample", "0"], "--sample: must be a count >= 1"),
                                        (["--sample", "1.5"], "--sample: a fraction must lie in (0, 1]"),
                                        (["--sample", "x"], "--sample: must be a count"),
                                        (["--unsampled", "skip"], "--unsampled: only with --sample"),
                                        (["--background-pixels", "0"], "--background-pixels: must be a pixel count")])
def test_coverage_options_are_checked(clean, args, says):
    from conftest import cli_error

    assert says in cli_error("verify", clean, *args)


def test_workers_default_to_auto(clean, tmp_path):
    from shapenetcoco.verify.sample import auto_workers

    report = tmp_path / "r.json"
    assert run_cli("verify", clean, "--quick", "--json", report, "--no-progress").returncode == 0
    assert json.loads(report.read_text())["workers"] == auto_workers(2)  # 2 with two instances on two cores
    assert run_cli("verify", clean, "--quick", "--workers", "1", "--json", report, "--no-progress").returncode == 0
    assert json.loads(report.read_text())["workers"] == 1


# ---------------------------------------------------------------- the faster checks judge as the full-frame ones


def test_panorama_at_pixels_equals_the_whole_background():
    """verify's projection at chosen pixels gives what BundledPanoramas.load gives there, bit for
    bit, at magnified and minified sizes."""
    from shapenetcoco.sources.backgrounds import BundledPanoramas, panoramas, projection
    from shapenetcoco.verify.background import panorama_at

    source = BundledPanoramas()
    rng = np.random.default_rng(0)
    for width, height, f in [(640, 480, 617.1), (128, 96, 123.4), (48, 36, 46.3), (32, 24, 10.0)]:
        for _ in range(3):
            spec = source.choose(rng, width, height)
            spec["camera"] = [f, f, (width - 1) / 2 + rng.uniform(-3, 3), (height - 1) / 2 + rng.uniform(-3, 3)]
            spec["pitch_deg"] = float(rng.uniform(-40, 80))
            whole = source.load(spec, width, height)
            rows, cols = rng.integers(0, height, 700), rng.integers(0, width, 700)
            assert np.array_equal(panorama_at(source, spec, width, height, rows, cols), whole[rows, cols])
            pano = panoramas._read_panorama(str(source._path(spec)))
            R = source.camera_to_panorama(spec)
            v, u = np.mgrid[0:height, 0:width]
            every = projection.project_pixels(pano, *spec["camera"], u.ravel(), v.ravel(), R).reshape(height, width, 3)
            assert np.array_equal(every, projection.project_panorama(pano, *spec["camera"], width, height, R))
    with pytest.raises(Exception):  # a spec load refuses is refused the same way
        panorama_at(source, dict(spec, path="../escape.exr"), 32, 24, rows[:3] % 24, cols[:3] % 32)


def test_png_checks_equal_the_full_frame_comparison():
    """png_against (inside the mask, white outside) finds the same pixels and largest difference
    as comparing with the whole quantised map."""
    from shapenetcoco.pipeline.composite import nocs_png, to_uint8
    from shapenetcoco.verify.content import png_against

    rng = np.random.default_rng(0)
    for trial in range(40):
        mask = np.zeros((30, 40), dtype=bool)
        mask[5:20, 8:30] = rng.random((15, 22)) < 0.8
        nocs = np.where(mask[..., None], rng.random((30, 40, 3)), 0.0)
        png = nocs_png(nocs, mask)
        for _ in range(trial % 4):
            r, c = rng.integers(0, 30), rng.integers(0, 40)
            png[r, c, rng.integers(0, 3)] = rng.integers(0, 256)
        diff = np.abs(png.astype(int) - nocs_png(nocs, mask).astype(int))
        full = None if diff.max() <= 1 else ((diff.max(-1) > 1).mean(), diff.max())
        assert png_against(png, to_uint8(nocs[mask]), mask, 1) == full, trial


def test_dilate_and_near_far_equal_scipy_on_the_whole_image():
    from scipy import ndimage

    from shapenetcoco.verify.background import dilate
    from shapenetcoco.verify.geometry import near_far

    rng = np.random.default_rng(0)
    for trial in range(200):
        H, W = rng.integers(5, 50, 2)
        mask = np.zeros((H, W), dtype=bool)
        r0, c0 = rng.integers(0, H), rng.integers(0, W)
        r1, c1 = rng.integers(r0, H + 1), rng.integers(c0, W + 1)
        mask[r0:r1, c0:c1] = rng.random((r1 - r0, c1 - c0)) < 0.5
        assert np.array_equal(dilate(mask, 3), ndimage.binary_dilation(mask, iterations=3)), trial
        square = np.ones((3, 3), dtype=bool)
        assert np.array_equal(dilate(mask, 2, square), ndimage.binary_dilation(mask, square, iterations=2))
        depth = (rng.random((H, W)) * mask).astype(np.float32)
        near, far = near_far(depth, mask)
        assert np.array_equal(near, ndimage.minimum_filter(np.where(mask, depth, np.inf), size=5)), trial
        assert np.array_equal(far, ndimage.maximum_filter(np.where(mask, depth, -np.inf), size=5)), trial
