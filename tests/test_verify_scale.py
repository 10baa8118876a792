"""verify raises no false alarm on fresh data at scale: 50 instances of each embedded category in
both presets, and flat meshes (a square of two triangles, one triangle, a thin plate).

Small images (48x36, 2 views, 2 samples) are the hard case for the checks that compare with
sampling: thin parts fall between pixel centres (the mask misses them, the antialiased RGB
does not), few and small views leave most of the mesh unseen (the two-way Chamfer), and a
view of a plane gives the DLT coplanar points. Measured on the 2-core machine: about 70 s.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import run_cli

pytestmark = pytest.mark.blender

TINY = ["--width", "48", "--height", "36", "--views", "2", "--samples", "2", "--no-progress", "--workers", "2"]
PER_CATEGORY = 50


def verify_ok(out: Path, tmp_path: Path, *args) -> tuple[str, dict]:
    report = tmp_path / f"{out.name}.json"
    result = run_cli("verify", out, *args, "--json", report, "--workers", "2", "--no-progress")
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-3000:]
    summary = result.stdout.strip().splitlines()[-1]
    assert summary.startswith("OK: ") and not any(l.startswith("FAIL") for l in result.stdout.splitlines())
    return summary, json.loads(report.read_text())


@pytest.mark.parametrize("variant", ["coco", "plain"])
def test_embedded_categories_verify(tmp_path, variant):
    out = tmp_path / variant
    run_cli("generate", out, "--variant", variant, "--limit", PER_CATEGORY,
            "--categories", "cars,chairs,airplanes", *TINY, check=0)
    summary, data = verify_ok(out, tmp_path)
    assert summary.startswith(f"OK: {3 * PER_CATEGORY} instances, 0 with problems"), summary
    assert len(data["instances"]) == 3 * PER_CATEGORY
    for key, stats in data["instances"].items():
        assert stats["chamfer_to_mesh_x100"] is not None and stats["chamfer_to_mesh_x100"] < 1e-3, (key, stats)
    # only the DLT may go unjudged, and only for views it cannot solve
    assert {s["check"] for s in data["skipped"]} <= {"camera DLT"}, data["skipped"]
    quick, _ = verify_ok(out, tmp_path, "--quick")  # the background check runs in --quick too
    assert "not checked: geometry (--quick)" in quick


def flat_meshes(folder: Path) -> Path:
    folder.mkdir()
    square = np.array([(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0)], dtype=float)
    trimesh.Trimesh(square, np.array([(0, 1, 2), (0, 2, 3)]), process=False).export(str(folder / "square.obj"))
    triangle = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0)], dtype=float)
    trimesh.Trimesh(triangle, np.array([(0, 1, 2)]), process=False).export(str(folder / "triangle.obj"))
    trimesh.creation.box(extents=(1.0, 0.8, 0.01)).export(str(folder / "plate.obj"))
    return folder


def test_flat_meshes_verify(tmp_path):
    out = tmp_path / "flat"
    run_cli("generate", out, "--meshes", flat_meshes(tmp_path / "meshes"), "--category", "chairs", *TINY,
            check=0)
    summary, data = verify_ok(out, tmp_path)
    assert summary.startswith("OK: 3 instances, 0 with problems"), summary
    # the DLT of a plane is degenerate: named, not failed; every other check ran
    # (the 1 %-thick plate, seen mostly face-on, is nearly coplanar too: ratio 2.5e-3 to 3.4e-3 < 1e-2)
    assert "instances (nearly coplanar points in a view)" in summary and "not checked: camera DLT for " in summary
    skipped = {s["check"]: sorted(s["instances"]) for s in data["skipped"]}
    assert set(skipped) == {"camera DLT"}, skipped
    assert {"square", "triangle"} <= {k.split("/")[1] for k in skipped["camera DLT"]}, skipped
    for key, stats in data["instances"].items():
        assert stats["reprojection_px_p99"] < 0.05 and stats["depth_rel_p99"] < 1e-4, (key, stats)
        assert stats["chamfer_to_mesh_x100"] is not None and stats["chamfer_to_mesh_x100"] < 1e-3, (key, stats)
        if key.endswith(("square", "triangle")):
            assert stats["dlt_skipped_views"] == [0, 1] and stats["dlt_rms_px_max"] is None
