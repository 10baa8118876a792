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
from shapenetcoco.io.exr import read_channels, write_channels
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
        source = Path(r["source"])
        (new / r["model_id"]).mkdir(parents=True)
        shutil.copy(source, new / r["model_id"] / "model.obj")
        r["source"] = str(tmp_path / "moved_away" / source.parent.name / source.name)  # no longer there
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
