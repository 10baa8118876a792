"""Rendered maps against an independent trimesh ray cast of the same mesh and camera."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import instances
from raycast import cast_layers
from shapenetcoco.dataset.exr import read_channels


def load_view(folder: Path, index: int):
    pose = json.loads((folder / f"frame_{index:08d}_Camera.json").read_text())
    ch = read_channels(folder / f"frame_{index:08d}_Layers.exr")
    return pose, ch


def rgb(ch, name):
    return np.stack([ch[f"{name}.{c}"] for c in "RGB"], axis=-1)


def mesh_of(out: Path, record: dict) -> trimesh.Trimesh:
    source = record["source"]
    path = out / "jobs" / record["synset"] / f"{record['model_id']}.json"
    mesh_path = json.loads(path.read_text())["mesh"]["path"]
    if Path(mesh_path).parts[0] == "sources":  # carried by the dataset; else as given (absolute here)
        mesh_path = out / mesh_path
    assert source  # provenance is recorded
    return trimesh.load(str(mesh_path), force="mesh", process=False, skip_materials=True)


def compare_instance(out: Path, record: dict) -> dict:
    mesh = mesh_of(out, record)
    folder = out / record["split"] / record["synset"] / record["model_id"]
    stats = {"mask": [], "hits": [], "nocs00": [], "nocs01": [], "depth00": [], "depth01": [], "max_hits": 0}
    for index in range(record["views"]):
        pose, ch = load_view(folder, index)
        centre, diag = np.array(pose["nocs"]["centre"]), pose["nocs"]["diagonal"]
        ref = cast_layers(mesh.vertices, mesh.faces, np.array(pose["K"]), np.array(pose["world_to_camera"]),
                          pose["width"], pose["height"], centre, diag)
        mask = ch["mask_00.Y"] > 0.5
        both = mask & ref["mask_00"]
        stats["mask"].append((mask == ref["mask_00"]).mean())
        stats["hits"].append((np.rint(ch["hits.Y"])[both] == ref["hits_dedup"][both]).mean())
        stats["max_hits"] = max(stats["max_hits"], int(ch["hits.Y"].max()))
        stats["nocs00"].append(np.abs(rgb(ch, "nocs_00") - ref["nocs_00"]).max(-1)[both])
        stats["nocs01"].append(np.abs(rgb(ch, "nocs_01") - ref["nocs_01"]).max(-1)[both])
        stats["depth00"].append(np.abs(ch["depth_00.Z"] - ref["depth_00"])[both] / diag)
        stats["depth01"].append(np.abs(ch["depth_01.Z"] - ref["depth_01"])[both] / diag)
    for key in ("nocs00", "nocs01", "depth00", "depth01"):
        errors = np.concatenate(stats[key])
        assert errors.size > 50, f"{record['model_id']}: too few object pixels to compare"
        stats[key] = (float(np.median(errors)), float(np.percentile(errors, 99)))
    stats["mask"] = float(np.min(stats["mask"]))
    stats["hits"] = float(np.min(stats["hits"]))
    return stats


def check(stats: dict, name: str) -> None:
    assert stats["mask"] >= 0.995, (name, stats)
    assert stats["hits"] >= 0.99, (name, stats)
    for key in ("nocs00", "nocs01", "depth00", "depth01"):
        median, p99 = stats[key]
        assert median < 1e-4 and p99 < 1e-2, (name, key, stats[key])


@pytest.mark.parametrize("model", ["children_chair", "smart_car", "planes"])
def test_real_meshes_match_ray_cast(real_dataset, model):
    record = next(r for r in instances(real_dataset) if r["model_id"] == model)
    stats = compare_instance(real_dataset, record)
    check(stats, model)
    if model == "planes":  # 12 hits, far beyond the 3 layers asked for: the last layer is still exact
        assert stats["max_hits"] == 12


def test_procedural_meshes_match_ray_cast(procedural_dataset):
    records = instances(procedural_dataset)
    assert {r["category"] for r in records} == {"cars", "chairs", "airplanes"}
    for record in records:
        check(compare_instance(procedural_dataset, record), record["model_id"])


def test_all_layers_match_ray_cast(real_dataset):
    """--layers 3: nocs_kK / depth_kK are the K-th hits along the ray."""
    from raycast import pixel_rays, sorted_hits

    record = next(r for r in instances(real_dataset) if r["model_id"] == "planes")
    mesh = mesh_of(real_dataset, record)
    folder = real_dataset / record["split"] / record["synset"] / record["model_id"]
    views = [load_view(folder, i) for i in range(record["views"])]
    pose, ch = max(views, key=lambda v: (v[1]["hits.Y"] > 2.5).sum())
    w2c = np.array(pose["world_to_camera"])
    origins, dirs = pixel_rays(np.array(pose["K"]), w2c, pose["width"], pose["height"])
    hits = sorted_hits(mesh.vertices, mesh.faces, origins, dirs)
    depth_k2 = ch["depth_k2.Z"].reshape(-1)
    rays = np.nonzero(ch["hits.Y"].reshape(-1) > 2.5)[0]
    assert rays.size > 20
    for ray in rays[:: max(1, rays.size // 50)]:
        points = hits["points"][hits["ray"] == ray]
        z = (w2c[:3, :3] @ points.T + w2c[:3, 3:4])[2]
        assert abs(z[2] - depth_k2[ray]) / pose["nocs"]["diagonal"] < 1e-3


def test_nocs_of_vertices_and_range(procedural_dataset):
    for record in instances(procedural_dataset):
        obj = procedural_dataset / "sources" / record["synset"] / record["model_id"] / "model.obj"
        mesh = trimesh.load(str(obj), force="mesh", process=False, skip_materials=True)
        centre, diag = np.array(record["nocs"]["centre"]), record["nocs"]["diagonal"]
        nocs = (mesh.vertices - centre) / diag + 0.5
        lo, hi = nocs.min(0), nocs.max(0)
        np.testing.assert_allclose(lo + hi, 1.0, atol=1e-6)  # centred box
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 1e-6    # unit diagonal
        folder = procedural_dataset / record["split"] / record["synset"] / record["model_id"]
        for index in range(record["views"]):
            _, ch = load_view(folder, index)
            for layer in ("nocs_00", "nocs_01"):
                values = rgb(ch, layer)
                assert values.min() >= -1e-6 and values.max() <= 1 + 1e-6


def test_pngs_equal_quantised_exr(procedural_dataset):
    from shapenetcoco.geometry.colour import linear_to_srgb

    record = instances(procedural_dataset)[0]
    folder = procedural_dataset / record["split"] / record["synset"] / record["model_id"]
    for index in range(record["views"]):
        _, ch = load_view(folder, index)
        mask = ch["mask_00.Y"] > 0.5
        for png, layer in (("NOXRayTL_00", "nocs_00"), ("NOXRayTL_01", "nocs_01")):
            img = np.asarray(Image.open(folder / f"frame_{index:08d}_{png}.png"))
            expect = np.round(np.clip(rgb(ch, layer), 0, 1) * 255).astype(np.uint8)
            assert (img[mask] == expect[mask]).all()
            assert (img[~mask] == 255).all()
            assert ((img != 255).any(-1) == mask).mean() > 0.999  # mask derived as "not white"
        peel = np.asarray(Image.open(folder / f"frame_{index:08d}_Color_01.png"))
        expect = np.round(linear_to_srgb(np.clip(rgb(ch, "peel_01"), 0, 1)) * 255).astype(np.uint8)
        assert np.abs(peel[mask].astype(int) - expect[mask]).max() <= 1
        assert (peel[~mask] == 255).all()


def test_object_coordinates_lie_on_the_mesh_along_the_pixel_rays(procedural_dataset):
    """contract.object_coordinates: NOCS plus the recorded transform is the model-space hit point."""
    from shapenetcoco.dataset import contract

    record = instances(procedural_dataset)[0]
    mesh = mesh_of(procedural_dataset, record)
    folder = procedural_dataset / record["split"] / record["synset"] / record["model_id"]
    checked = 0
    for index in range(record["views"]):
        view = contract.load_view(folder, index)
        K, w2c = np.array(view["camera"]["K"]), np.array(view["camera"]["world_to_camera"])
        diagonal = view["camera"]["nocs"]["diagonal"]
        for hit in ("first", "last"):
            points = contract.object_coordinates(view, hit)
            found = ~np.isnan(points[..., 0])
            assert (found == (view["layers"]["mask_00.Y"] > 0.5)).all()
            p = points[found]
            cam = p @ w2c[:3, :3].T + w2c[:3, 3]
            uv = cam @ K.T
            uv = uv[:, :2] / uv[:, 2:]
            rows, cols = np.nonzero(found)
            assert np.abs(uv - np.stack([cols, rows], axis=1)).max() < 0.02  # on the pixel centre's ray
            _, distance, _ = trimesh.proximity.closest_point(mesh, p)
            assert np.percentile(distance, 99) < 1e-4 * diagonal  # on the surface
            checked += len(p)
    assert checked > 200
