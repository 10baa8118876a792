"""glTF/GLB materials: base colour texture and factor, metallic/roughness, alpha, vertex colours.

GLBs are made here with trimesh. The canonical MTL and OBJ that ``meshes/convert.py`` writes
for each are checked against the values in the GLB's own JSON and image: ``Kd`` the base colour
factor, ``map_Kd`` a copied texture whose pixels are texture times factor (in linear light),
``d`` the factor's alpha for alphaMode BLEND only, ``Pm``/``Pr`` the metallic and roughness
factors (glTF's 1 where the file leaves them out), ``v x y z r g b`` the sRGB of COLOR_0.
Colours are read from the real worker's renders of a sphere lit flat (a white world of
radiance 1, no lights), where a diffuse surface shows its albedo; an alpha-blended part must
peel exactly like an opaque one (the maps count surfaces, not opacity), checked against the
trimesh ray cast, keep its own colour in the peeled albedo (Color_01) and let the white
background through in Color_00.
"""

from __future__ import annotations

import io
import json
import re
import struct

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy import ndimage
from trimesh.visual.material import PBRMaterial

from conftest import SMALL, instances, run_cli
from shapenetcoco.dataset import contract
from shapenetcoco.dataset.exr import read_channels
from shapenetcoco.pipeline import composite, plan, defaults
from shapenetcoco.meshes import prepare
from shapenetcoco.geometry.colour import linear_to_srgb, srgb_to_linear
from shapenetcoco.pipeline.settings import RenderSettings
from shapenetcoco.sources.items import MeshItem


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


@pytest.mark.blender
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


def glb_json(path) -> dict:
    """The JSON chunk of a GLB: what the file says, whatever trimesh was handed."""
    data = path.read_bytes()
    (length,) = struct.unpack_from("<I", data, 12)
    return json.loads(data[20:20 + length])


def glb_image(path, header: dict, texture: int) -> np.ndarray:
    """(h, w, 3) uint8 of texture ``texture`` of a GLB, decoded from its own bytes."""
    image = header["images"][header["textures"][texture]["source"]]
    view = header["bufferViews"][image["bufferView"]]
    data = path.read_bytes()
    (length,) = struct.unpack_from("<I", data, 12)
    binary = data[20 + length + 8:]
    start = view.get("byteOffset", 0)
    with Image.open(io.BytesIO(binary[start:start + view["byteLength"]])) as im:
        return np.asarray(im.convert("RGB"))


def mtl_statements(path) -> dict[str, dict[str, list[str]]]:
    """``{material name: {statement: values}}`` of an MTL."""
    materials: dict[str, dict[str, list[str]]] = {}
    current = None
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] == "newmtl":
            current = materials.setdefault(parts[1], {})
        else:
            current[parts[0]] = parts[1:]
    return materials


def encode(linear) -> np.ndarray:
    """8-bit sRGB of linear RGB values."""
    return np.round(linear_to_srgb(np.clip(np.asarray(linear, dtype=np.float64), 0, 1)) * 255)


def texture_times_factor(texture: np.ndarray, factor) -> np.ndarray:
    """glTF's base colour: the sRGB texture times the linear factor, in linear light, 8-bit sRGB."""
    return encode(srgb_to_linear(texture / 255.0) * np.asarray(factor[:3], dtype=np.float64))


# name: the material of a sphere (pbr_sphere's keywords); each is converted and its MTL checked
MTL_CASES = {
    **{name: material for name, (material, _) in CASES.items()},
    "metal": {"baseColorFactor": [200, 200, 200, 255], "metallicFactor": 0.75, "roughnessFactor": 0.25},
    "gltf_defaults": {"metallicFactor": None, "roughnessFactor": None},  # left out: glTF's 1 and 1
    "blend": {"baseColorFactor": [60, 60, 220, 90], "alphaMode": "BLEND"},
    "blend_texture": {"baseColorTexture": Image.new("RGB", (8, 8), (40, 200, 90)),
                      "baseColorFactor": [255, 255, 255, 128], "alphaMode": "BLEND"},
    "mask": {"baseColorFactor": [60, 60, 220, 90], "alphaMode": "MASK"},  # no cut-out: opaque
}


@pytest.mark.parametrize("name", list(MTL_CASES))
def test_canonical_mtl_holds_the_gltf_material(tmp_path, name):
    glb = pbr_sphere(tmp_path / f"{name}.glb", **MTL_CASES[name])
    header = glb_json(tmp_path / f"{name}.glb")
    (gltf,) = header["materials"]
    pbr = gltf.get("pbrMetallicRoughness", {})
    factor = pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])
    assert ("metallicFactor" in pbr) == (name != "gltf_defaults")  # the file says what the case means
    mesh = prepare.prepare(MeshItem("balls", "n0000000", name, path=tmp_path / f"{name}.glb"), tmp_path, None)
    assert not mesh.warnings, mesh.warnings
    folder = tmp_path / "mesh"
    mtl = mtl_statements(folder / "model.mtl")
    assert list(mtl) == ["mat_000"], mtl
    (m,) = mtl.values()
    obj = (folder / "model.obj").read_text().splitlines()
    assert "usemtl mat_000" in obj and "mtllib model.mtl" in obj
    assert [float(v) for v in m["Kd"]] == factor[:3]
    assert float(m["Pm"][0]) == pbr.get("metallicFactor", 1.0)
    assert float(m["Pr"][0]) == pbr.get("roughnessFactor", 1.0)
    if gltf.get("alphaMode") == "BLEND" and factor[3] < 1:
        assert float(m["d"][0]) == factor[3]
    else:
        assert "d" not in m, m  # OPAQUE and MASK render opaque
    if "baseColorTexture" in pbr:
        (texture_name,) = m["map_Kd"]
        assert re.fullmatch(r"tex_\d{3}\.png", texture_name), texture_name  # a copy beside the MTL
        with Image.open(folder / texture_name) as im:
            copied = np.asarray(im.convert("RGB")).astype(float)
        given = glb_image(tmp_path / f"{name}.glb", header, pbr["baseColorTexture"]["index"])
        assert copied.shape == given.shape
        assert np.abs(copied - texture_times_factor(given, factor)).max() <= 1, (name, copied[0, 0])
        albedo = copied.reshape(-1, 3)[0]
    else:
        assert "map_Kd" not in m
        albedo = encode(factor[:3])
    if name in CASES:  # what the render test expects to see is what the MTL holds
        assert np.abs(albedo - CASES[name][1]).max() <= 1, (name, albedo, CASES[name][1])
    # no COLOR_0 in these files: no vertex colours in the OBJ
    assert all("COLOR_0" not in p["attributes"] for mesh_ in header["meshes"] for p in mesh_["primitives"])
    assert all(len(line.split()) == 4 for line in obj if line.startswith("v "))
    assert sum(line.startswith("v ") for line in obj) == len(glb.vertices)


def test_vertex_colours_beside_a_material(tmp_path):
    sphere = pbr_sphere(None, baseColorTexture=Image.new("RGB", (8, 8), (255, 128, 255)),
                        baseColorFactor=[128, 255, 255, 255])
    left = sphere.vertices[:, 0] < 0
    sphere.visual.vertex_attributes["color"] = np.where(left[:, None], [200, 40, 30, 255],
                                                        [30, 180, 60, 255]).astype(np.uint8)
    sphere.export(str(tmp_path / "painted.glb"))
    header = glb_json(tmp_path / "painted.glb")
    assert "COLOR_0" in header["meshes"][0]["primitives"][0]["attributes"]
    prepare.prepare(MeshItem("balls", "n0000000", "painted", path=tmp_path / "painted.glb"), tmp_path, None)
    rows = [line.split()[1:] for line in (tmp_path / "mesh" / "model.obj").read_text().splitlines()
            if line.startswith("v ")]
    assert rows and all(len(r) == 6 for r in rows), rows[:2]
    colours = np.array(rows, dtype=float)[:, 3:]
    # COLOR_0 is linear (8-bit normalised here): the OBJ holds its sRGB encoding
    expected = linear_to_srgb(np.where(left[:, None], [200, 40, 30], [30, 180, 60]) / 255.0)
    assert np.abs(colours - expected).max() < 1e-6
    assert (tmp_path / "mesh" / mtl_statements(tmp_path / "mesh" / "model.mtl")["mat_000"]["map_Kd"][0]).is_file()


@pytest.mark.blender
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
    # the peeled albedo (Color_01) of each part is its own base colour factor, not thinned by its
    # alpha; in Color_00 the glass (alpha 90/255) lets the white background through
    factors = {m.get("alphaMode", "OPAQUE"): m["pbrMetallicRoughness"]["baseColorFactor"]
               for m in glb_json(folder / "glass.glb")["materials"]}
    red, blue = encode(factors["OPAQUE"][:3]), encode(factors["BLEND"][:3])
    instance = out / record["split"] / record["synset"] / record["model_id"]
    for index in range(record["views"]):
        layers = read_channels(contract.frame_path(instance, index, contract.LAYERS))
        albedo, colour = (np.asarray(Image.open(contract.frame_path(instance, index, f)).convert("RGB")).astype(float)
                          for f in (contract.COLOR_01, contract.COLOR_00))
        inner = ndimage.binary_erosion(layers["mask_00.Y"] > 0.5)
        last_red = inner & (np.abs(albedo - red).max(axis=-1) <= 3)
        last_glass = inner & (np.abs(albedo - blue).max(axis=-1) <= 3)
        assert (last_red | last_glass).sum() >= 0.98 * inner.sum(), (index, np.unique(albedo[inner], axis=0)[:5])
        assert last_red.sum() > 100 and last_glass.sum() > 30, (index, last_red.sum(), last_glass.sum())
        glass_only = last_glass & (np.rint(layers["hits.Y"]) == 2)  # rays through the glass alone
        assert glass_only.sum() > 20, index
        seen = np.median(colour[glass_only], axis=0)  # about (188, 184, 237); opaque it is (145, 143, 252)
        assert seen[:2].min() > 170, (index, seen)
