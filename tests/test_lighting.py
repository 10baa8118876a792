"""Image-based lighting: the panorama lights the object, rotated as the job says.

A sphere is rendered by the real Blender worker under a synthetic panorama that is
black except for one bright disc. Rotating the panorama about the vertical moves the
sphere's lit side by the same angle: light from world +X brightens the image's right
half, from -X the left half, from +Z (behind the camera) the middle.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from conftest import render_job
from shapenetcoco.pipeline import composite
from shapenetcoco.pipeline.job import JOB_VERSION, RAW_RGB, JobError, check_job, raw_name

W, H = 64, 48
F = 70.0


def bright_disc_panorama(path, width=256, height=128, radius_deg=25.0):
    """Equirectangular EXR (Blender's convention): black, with a disc of radiance 40 around +X."""
    import OpenEXR

    cols = (np.arange(width) + 0.5) / width
    rows = (np.arange(height) + 0.5) / height
    lon = (0.5 - cols)[None, :] * 2 * math.pi        # atan2(y, x) of each column
    lat = (0.5 - rows)[:, None] * math.pi            # asin(z) of each row
    d = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat) * np.ones_like(lon)], -1)
    disc = d[..., 0] > math.cos(math.radians(radius_deg))
    rgb = np.where(disc[..., None], 40.0, 0.0).astype(np.float32) * np.ones(3, np.float32)
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": np.ascontiguousarray(rgb)}).write(str(path))


def rot_y(deg: float) -> list:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]


def sphere_job(tmp_path, rotations):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    obj = tmp_path / "sphere.obj"
    mesh.export(str(obj))
    pano = tmp_path / "disc.exr"
    bright_disc_panorama(pano)
    # camera on +Z looking at the origin, world +Y up: OpenCV x = +X, y = -Y, z = -Z
    w2c = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 3.0], [0.0, 0.0, 0.0, 1.0]]
    K = [[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]]
    views = [{"index": i, "K": K, "world_to_camera": w2c, "lights": [],
              "environment": {"path": str(pano), "rotation": rot, "strength": 1.0}}
             for i, rot in enumerate(rotations)]
    job = {"version": JOB_VERSION, "key": "test/sphere", "mesh": {"path": str(obj)},
           "nocs": {"centre": [0.0, 0.0, 0.0], "diagonal": math.sqrt(3.0)},
           "render": {"width": W, "height": H, "samples": 16, "denoise": "none", "max_bounces": 0, "layers": 1,
                      "seed": 0, "clip_start": 1.0, "clip_end": 5.0},
           "world": {"color": [1.0, 1.0, 1.0], "strength": 0.5},
           "views": views, "raw_dir": str(tmp_path / "raw")}
    check_job(job)
    return job


@pytest.mark.blender
def test_rotating_the_panorama_moves_the_lit_side(tmp_path):
    # rotation @ d is the panorama direction of world direction d; the disc is at panorama +X
    rotations = [rot_y(0.0), rot_y(180.0), rot_y(90.0)]  # light from world +X, -X, +Z
    job = sphere_job(tmp_path, rotations)
    render_job(job, tmp_path)
    thirds = []
    for view in range(3):
        rgb = composite.read_raw(tmp_path / "raw" / raw_name(RAW_RGB, view))
        lum = (rgb["R"] + rgb["G"] + rgb["B"]) / 3
        mask = rgb["A"] > 0.99
        cols = np.nonzero(mask.any(0))[0]
        x0, x1 = cols.min(), cols.max() + 1
        edges = np.linspace(x0, x1, 4).round().astype(int)
        thirds.append([float(lum[:, a:b][mask[:, a:b]].mean()) for a, b in zip(edges[:-1], edges[1:])])
    (left, mid, right) = thirds[0]
    assert right > 5 * left + 1e-3, thirds
    (left, mid, right) = thirds[1]
    assert left > 5 * right + 1e-3, thirds
    (left, mid, right) = thirds[2]
    assert mid > 1.15 * max(left, right) and abs(left - right) < 0.1 * mid, thirds  # lit from the front


def rot_x(deg: float) -> list:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]


@pytest.mark.blender
def test_the_turned_scene_renders_the_turned_worlds_image(tmp_path):
    """A view a panorama lights draws mesh, camera and lights in the panorama's frame
    (``render.turn_scene``, the default) instead of turning the world's look-up: the same
    image. The difference between the two ways stays within the difference between two
    seeds of one way (Monte Carlo noise), and so does their mean brightness."""
    tilt = (np.asarray(rot_x(35.0)) @ np.asarray(rot_y(-60.0))).tolist()
    rotations = [rot_y(30.0), tilt]
    images = {}
    for name, turn, seed in (("turned", True, 0), ("world", False, 0), ("world, other seed", False, 1)):
        folder = tmp_path / name.replace(", ", "_").replace(" ", "_")
        folder.mkdir()
        job = sphere_job(folder, rotations)
        job["render"].update(samples=64, seed=seed, turn_scene=turn)
        job["views"][1]["lights"] = [{"matrix_world": [[1.0, 0.0, 0.0, 1.5], [0.0, 1.0, 0.0, 1.0],
                                                       [0.0, 0.0, 1.0, 2.0], [0.0, 0.0, 0.0, 1.0]],
                                      "energy": 20.0, "size": 0.5}]
        check_job(job)
        render_job(job, folder)
        images[name] = [composite.read_raw(folder / "raw" / raw_name(RAW_RGB, v)) for v in range(2)]
    for view in range(2):
        turned, world, other = (images[k][view] for k in ("turned", "world", "world, other seed"))
        mask = (world["A"] > 0.99) & (turned["A"] > 0.99)
        assert mask.sum() > 0.9 * (world["A"] > 0.99).sum()

        def lum(rgb):
            return ((rgb["R"] + rgb["G"] + rgb["B"]) / 3)[mask]
        noise = float(np.abs(lum(world) - lum(other)).mean())
        between = float(np.abs(lum(world) - lum(turned)).mean())
        assert noise > 0 and between < 1.3 * noise, (view, between, noise)
        spread = abs(lum(other).mean() / lum(world).mean() - 1)  # the seeds' own disagreement
        assert abs(lum(turned).mean() / lum(world).mean() - 1) < max(0.01, 2 * spread), view
        assert np.abs(turned["A"] - world["A"]).max() < 0.2, view  # the same silhouette


@pytest.mark.blender
def test_environment_samples_render_the_panorama_lit_views(tmp_path):
    """``render.environment_samples`` is the sample count of a view a panorama lights, where
    the scene turns: samples 1 with environment_samples 16 renders the same bytes as samples
    16; the other way round it differs; with the world's look-up turned it is ignored (its
    fewer samples hold the PSNR only with the turned scene's importance map)."""
    pixels = {}
    for name, samples, environment, turn in (("16", 16, 0, True), ("1 + 16", 1, 16, True), ("16 + 1", 16, 1, True),
                                             ("16, world", 16, 0, False), ("16 + 1, world", 16, 1, False)):
        folder = tmp_path / name.replace(" + ", "_").replace(", ", "_")
        folder.mkdir()
        job = sphere_job(folder, [rot_y(40.0)])
        job["render"].update(samples=samples, environment_samples=environment, turn_scene=turn)
        check_job(job)
        render_job(job, folder)
        rgb = composite.read_raw(folder / "raw" / raw_name(RAW_RGB, 0))
        pixels[name] = np.stack([rgb[c] for c in "RGBA"])
    assert np.array_equal(pixels["1 + 16"], pixels["16"])
    assert not np.array_equal(pixels["16 + 1"], pixels["16"])
    assert np.array_equal(pixels["16 + 1, world"], pixels["16, world"])


def test_environment_is_checked(tmp_path):
    job = sphere_job(tmp_path, [rot_y(0.0)])
    bad = json.loads(json.dumps(job))
    bad["views"][0]["environment"]["rotation"] = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    with pytest.raises(JobError, match="rotation: not a rotation"):
        check_job(bad)
    bad = json.loads(json.dumps(job))
    bad["views"][0]["environment"]["path"] = str(tmp_path / "missing.exr")
    with pytest.raises(JobError, match="environment.path"):
        check_job(bad)
    for key, value, message in (("environment_samples", -1, "outside"), ("environment_samples", 2.5, "integer"),
                                ("turn_scene", "yes", "true or false")):
        bad = json.loads(json.dumps(job))
        bad["render"][key] = value
        with pytest.raises(JobError, match=f"render.{key}: .*{message}"):
            check_job(bad)


@pytest.mark.blender
def test_planned_lighting_agrees_with_the_background(tmp_path):
    """Through plan.build_job: the side of the sphere that is lit faces the panorama's bright disc
    as the view's own background projection places it (camera direction C^T e_x)."""
    from shapenetcoco.meshes import prepare
    from shapenetcoco.pipeline import plan, defaults
    from shapenetcoco.sources.backgrounds import BundledPanoramas
    from shapenetcoco.sources.backgrounds.projection import camera_to_panorama
    from shapenetcoco.pipeline.settings import RenderSettings
    from shapenetcoco.sources.items import MeshItem

    panos = tmp_path / "panos"
    panos.mkdir()
    bright_disc_panorama(panos / "disc.exr")
    mesh_file = tmp_path / "sphere.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=0.5).export(str(mesh_file))
    config = RenderSettings.from_preset(defaults.load_preset("coco"), width=W, height=H, fx=F, fy=F,
                                        cx=(W - 1) / 2, cy=(H - 1) / 2, views=6, samples=16, seed=5,
                                        lighting="environment", background={"kind": "panoramas"})
    item = MeshItem("balls", "n0000000", "sphere", path=mesh_file)
    mesh = prepare.prepare(item, tmp_path, None)
    job, meta, _ = plan.build_job(item, mesh, config, str(tmp_path / "raw"), BundledPanoramas(panos))
    render_job(job, tmp_path)
    checked = 0
    for view, view_meta in zip(job["views"], meta):
        spec = view_meta["background"]
        light = camera_to_panorama(spec["yaw_deg"], spec["pitch_deg"], spec["roll_deg"]).T @ [1.0, 0.0, 0.0]
        assert view_meta["lighting"]["mode"] == "environment" and view["lights"] == []
        if np.hypot(light[0], light[1]) < 0.5:  # light mostly along the optical axis: no side to see
            continue
        rgb = composite.read_raw(tmp_path / "raw" / raw_name(RAW_RGB, view["index"]))
        lum, mask = (rgb["R"] + rgb["G"] + rgb["B"]) * (rgb["A"] > 0.99), rgb["A"] > 0.99
        rows, cols = np.nonzero(mask)
        weights = lum[rows, cols]
        offset = np.array([np.average(cols, weights=weights) - cols.mean(),
                           np.average(rows, weights=weights) - rows.mean()])
        cosine = offset @ light[:2] / (np.linalg.norm(offset) * np.linalg.norm(light[:2]))
        assert cosine > 0.995, (view["index"], offset, light)  # within 6 degrees (a transposed rotation: 15)
        checked += 1
    assert checked >= 2
