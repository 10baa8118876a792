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
    a, b = folder / "frame_00000000_CameraPose.json", folder / "frame_00000001_CameraPose.json"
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
    return "CameraPose.json"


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
