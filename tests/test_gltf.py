"""glTF/GLB materials: base colour texture and factor, metallic/roughness, alpha.

GLBs are made here with trimesh. Colours are read from the real worker's renders of a
sphere lit flat (a white world of radiance 1, no lights), where a diffuse surface shows
its albedo; an alpha-blended part must peel exactly like an opaque one (the maps count
surfaces, not opacity), checked against the trimesh ray cast.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy import ndimage
from trimesh.visual.material import PBRMaterial

from conftest import SMALL, instances, run_cli
from shapenetcoco.pipeline import composite, plan, defaults
from shapenetcoco.meshes import prepare
from shapenetcoco.geometry.colour import linear_to_srgb
from shapenetcoco.pipeline.settings import RenderSettings
from shapenetcoco.sources.items import MeshItem

pytestmark = pytest.mark.blender


def pbr_sphere(path, radius=0.5, centre=(0, 0, 0), **material):
    s = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    s.apply_translation(centre)
    uv = np.c_[(s.vertices[:, 0] - centre[0]) / radius / 2 + 0.5, (s.vertices[:, 1] - centre[1]) / radius / 2 + 0.5]
    material.setdefault("metallicFactor", 0.0)
    material.setdefault("roughnessFactor", 1.0)
    mesh = trimesh.Trimesh(s.vertices, s.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, material=PBRMaterial(**material)))
    if path is not None:
        mesh.export(str(path))
    return mesh


# name: (material, expected 8-bit sRGB albedo)
CASES = {
    "texture": ({"baseColorTexture": Image.new("RGB", (8, 8), (180, 60, 200))}, (180, 60, 200)),
    "factor": ({"baseColorFactor": [51, 128, 26, 255]}, (124, 188, 90)),  # linear 0.2, 0.502, 0.102
    "texture_times_factor": ({"baseColorTexture": Image.new("RGB", (8, 8), (255, 128, 255)),
                              "baseColorFactor": [128, 255, 255, 255]}, (188, 128, 255)),
}


def test_base_colour_texture_and_factor_render(tmp_path):
    from shapenetcoco.pipeline.blender import WorkerProcess

    config = RenderSettings.from_preset(defaults.load_preset("plain"), width=80, height=60, fx=90.0, fy=90.0,
                                        cx=39.5, cy=29.5, views=1, samples=16, seed=3, elevation=(0.0, 0.0),
                                        azimuth=(0.0, 0.0), distance=(1.6, 1.6), jitter=0.0, lights=(),
                                        world={"color": [1.0, 1.0, 1.0], "strength": 1.0})
    worker = WorkerProcess(tmp_path / "worker.log")
    try:
        for name, (material, expected) in CASES.items():
            folder = tmp_path / name
            folder.mkdir()
            pbr_sphere(folder / f"{name}.glb", **material)
            item = MeshItem("balls", "n0000000", name, path=folder / f"{name}.glb")
            mesh = prepare.prepare(item, folder, None)
            assert not mesh.warnings, mesh.warnings
            job, _, _ = plan.build_job(item, mesh, config, str(folder / "raw"))
            (folder / "job.json").write_text(json.dumps(job))
            worker.run(folder / "job.json", 300)
            maps = composite.read_view(folder / "raw", 0, 1)
            inner = ndimage.binary_erosion(maps["mask"], iterations=3)
            rgb = np.median(composite.composite(maps["rgb"], maps["alpha"], None)[inner], axis=0)
            albedo = np.median(np.round(linear_to_srgb(np.clip(maps["peel_01"], 0, 1)) * 255)[inner], axis=0)
            assert np.abs(albedo - expected).max() <= 2, (name, albedo, expected)
            assert np.abs(rgb - expected).max() <= 10, (name, rgb, expected)  # plus glTF's 4 % specular
    finally:
        worker.close()


def test_metallic_and_roughness_reach_blender(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    pbr_sphere(folder / "metal.glb", baseColorFactor=[200, 200, 200, 255], metallicFactor=0.75,
               roughnessFactor=0.25)
    prepare.prepare(MeshItem("balls", "n0000000", "metal", path=folder / "metal.glb"), tmp_path, None)
    mtl = (tmp_path / "mesh" / "model.mtl").read_text().split()
    assert mtl[mtl.index("Pm") + 1] == "0.75" and mtl[mtl.index("Pr") + 1] == "0.25"


def test_alpha_blended_part_peels_exactly(tmp_path):
    from test_exactness import check, compare_instance

    opaque = pbr_sphere(None, radius=0.5, baseColorFactor=[200, 60, 60, 255])
    glass = pbr_sphere(None, radius=0.35, centre=(0.45, 0.1, 0.3), baseColorFactor=[60, 60, 220, 90])
    glass.visual.material.alphaMode = "BLEND"
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.Scene([opaque, glass]).export(str(folder / "glass.glb"))
    assert b'"BLEND"' in (folder / "glass.glb").read_bytes()
    out = tmp_path / "out"
    run_cli("generate", out, "--meshes", folder, "--category", "chairs", "--variant", "plain", "--views", "3",
            *SMALL, check=0)
    (record,) = instances(out)
    stats = compare_instance(out, record)
    check(stats, "glass")
    assert stats["max_hits"] >= 4  # the rays through both spheres see four surfaces
