"""generate --peel-colour shaded: the peeled colour as the renderer shades the last hit.

- Against an independent render: a sphere (convex, so the last hit along every pixel's ray
  lies on its back half) rendered by the real worker with ``peel_colour: "shaded"``, and a
  mesh of the sphere's back-facing triangles alone rendered as a plain RGB with the same
  camera, lights, world, samples, denoiser and seed: the two colours agree on the mask's
  interior within the denoiser's residual noise.
- Shaded differs from the albedo where the light is not uniform white: under one area light
  the sphere's back half is lit unevenly, its albedo is one grey.
- Through the command line: the option reaches dataset.json's config, the card's command and
  the job files; verify passes a shaded dataset; everything but Color_01 and peel_01 equals
  the default (albedo) run's files byte for byte.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import SMALL, instances, render_job, run_cli
from shapenetcoco.pipeline import composite
from shapenetcoco.pipeline.job import (JOB_VERSION, PASS_ALBEDO_LAST, PASS_HITS, RAW_PEEL, JobError,
                                       check_job, raw_name)

W, H = 128, 96
F = 150.0
CAMERA = np.array([0.0, 0.0, 3.0])  # on +Z, looking at the origin


def write_obj(path, vertices, normals, faces):
    """OBJ with per-vertex normals (the sphere's exact ones): the back half alone shades as it
    does inside the whole sphere, its rim included."""
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
    lines += [f"vn {x:.9f} {y:.9f} {z:.9f}" for x, y, z in normals]
    lines += ["s 1"] + [f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def look_at_light(position, target=(0.0, 0.0, 0.0)) -> list:
    """matrix_world of an area light at ``position`` emitting (local -Z) towards ``target``."""
    position = np.asarray(position, dtype=np.float64)
    z = position - np.asarray(target, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, position
    return m.tolist()


def sphere_jobs(tmp_path):
    """(shaded job of the whole sphere, RGB job of its back-facing triangles)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    vertices = np.asarray(sphere.vertices)
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    faces = np.asarray(sphere.faces)
    centroids = vertices[faces].mean(axis=1)
    back = np.einsum("ij,ij->i", np.asarray(sphere.face_normals), centroids - CAMERA) > 0  # facing away
    whole, half = tmp_path / "sphere.obj", tmp_path / "back.obj"
    write_obj(whole, vertices, normals, faces)
    write_obj(half, vertices, normals, faces[back])
    w2c = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, float(CAMERA[2])], [0.0, 0.0, 0.0, 1.0]]
    K = [[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]]
    # one light up and to the left of the camera: the inside of the back half is lit unevenly
    lights = [{"matrix_world": look_at_light([-1.2, 1.0, 2.5]), "energy": 30.0, "size": 0.5,
               "color": [1.0, 0.9, 0.8]}]
    render = {"width": W, "height": H, "samples": 16, "denoise": "fast", "max_bounces": 3, "layers": 1, "crop": True,
              "seed": 7, "clip_start": 1.0, "clip_end": 5.0}
    views = [{"index": 0, "K": K, "world_to_camera": w2c, "lights": lights}]
    base = {"version": JOB_VERSION, "key": "test/sphere", "nocs": {"centre": [0.0, 0.0, 0.0], "diagonal": math.sqrt(3.0)},
            "world": {"color": [0.6, 0.7, 1.0], "strength": 0.3}, "views": views}
    shaded = {**base, "mesh": {"path": str(whole)}, "render": {**render, "peel_colour": "shaded"},
              "raw_dir": str(tmp_path / "raw_shaded")}
    reference = {**base, "mesh": {"path": str(half)}, "render": {**render, "peel": False},
                 "raw_dir": str(tmp_path / "raw_reference")}
    for job in (shaded, reference):
        check_job(job)
    return shaded, reference


def erode(mask: np.ndarray, steps: int) -> np.ndarray:
    for _ in range(steps):
        m = mask.copy()
        m[1:] &= mask[:-1]
        m[:-1] &= mask[1:]
        m[:, 1:] &= mask[:, :-1]
        m[:, :-1] &= mask[:, 1:]
        mask = m
    return mask


@pytest.mark.blender
def test_shaded_equals_a_render_of_the_last_hit_surface_alone(tmp_path):
    shaded, reference = sphere_jobs(tmp_path)
    # the noise: the reference again with another seed
    reseeded = {**reference, "render": {**reference["render"], "seed": 8}, "raw_dir": str(tmp_path / "raw_reseeded")}
    for name, job in (("a", shaded), ("b", reference), ("c", reseeded)):
        (tmp_path / name).mkdir()
        timings = render_job(job, tmp_path / name)
        if name == "a":
            assert len(timings["per_view"]["shade"]) == 1 and timings["shade"] > 0
    peel = composite.read_raw(tmp_path / "raw_shaded" / raw_name(RAW_PEEL, 0))
    ref = composite.read_raw_rgb(tmp_path / "raw_reference", 0)
    other = composite.read_raw_rgb(tmp_path / "raw_reseeded", 0)
    mask = peel[f"{PASS_HITS}.X"] >= 1
    assert abs(mask.sum() / (math.pi * (F * 0.5 / 3.0) ** 2) - 1) < 0.1       # the sphere's disc
    assert (peel[f"{PASS_HITS}.X"][mask] == 2).mean() > 0.95                     # in and out
    # the interior: 2 pixels in from the silhouette (the pixel filter mixes in the background there)
    inner = erode(mask, 2) & (ref["A"] > 0.999) & (other["A"] > 0.999)
    assert inner.sum() > 0.7 * mask.sum()

    def colour(r):
        return np.stack([r[c] for c in "RGB"], -1)[inner] / r["A"][inner][:, None]

    got = np.stack([peel[f"{PASS_ALBEDO_LAST}.{c}"] for c in "RGB"], -1)[inner]
    want, noise = colour(ref), colour(other)
    level = float(want.mean())
    assert level > 0.05                                                           # lit, not black
    seed_noise = float(np.abs(noise - want).mean())
    # The two renders trace the same surfaces with the same seed but not the same random numbers
    # (the shaded render's camera paths pass a transparent surface first), so they differ by the
    # noise the denoiser leaves, measured by the reference against itself with another seed (at
    # 16 samples, fast denoiser: 1.1 % of the level per pixel and channel; shaded against the
    # reference 1.7 %). Near the silhouette the surfaces in front and the last one meet: a band
    # of about a quarter of a pixel of the front stays opaque and shadows the inside a little
    # (shaded 1.3 % darker on average; 1.4 % at 64 samples without the denoiser, where the seeds
    # differ by 0.5 %). Tolerances: the mean difference at most 1.5x the seeds' plus 1 % of the
    # level, the bias at most 3 %; the albedo misses them by far.
    diff = got - want
    assert float(np.abs(diff).mean()) < 1.5 * seed_noise + 0.01 * level, (np.abs(diff).mean(), seed_noise, level)
    assert abs(float(diff.mean())) < 0.03 * level, (diff.mean(), level)
    assert float(np.abs(np.full_like(want, 0.7) - want).mean()) > 3 * (1.5 * seed_noise + 0.01 * level)
    # off the mask the peeled colour is zero
    assert all(float(np.abs(peel[f"{PASS_ALBEDO_LAST}.{c}"][~mask]).max()) == 0.0 for c in "RGB")


@pytest.mark.blender
def test_shaded_differs_from_the_albedo_under_uneven_light(tmp_path):
    shaded, _ = sphere_jobs(tmp_path)
    albedo = {**shaded, "render": {**shaded["render"], "peel_colour": "albedo"},
              "raw_dir": str(tmp_path / "raw_albedo")}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    render_job(shaded, tmp_path / "a")
    timings = render_job(albedo, tmp_path / "b")
    assert "shade" not in timings and "shade" not in timings["per_view"]
    a = composite.read_raw(tmp_path / "raw_albedo" / raw_name(RAW_PEEL, 0))
    s = composite.read_raw(tmp_path / "raw_shaded" / raw_name(RAW_PEEL, 0))
    mask = erode(a[f"{PASS_HITS}.X"] >= 1, 2)
    grey = np.stack([a[f"{PASS_ALBEDO_LAST}.{c}"][mask] for c in "RGB"], -1)
    lit = np.stack([s[f"{PASS_ALBEDO_LAST}.{c}"][mask] for c in "RGB"], -1)
    assert np.allclose(grey, 0.7, atol=1e-6)                      # the default material's albedo
    lum = lit.mean(-1)
    assert np.percentile(lum, 95) > 2.0 * np.percentile(lum, 5)   # bright near the light, dark away
    assert float(np.abs(lit - grey).mean()) > 0.1
    # the maps other than the colour are the same
    for name in a:
        if not name.startswith(PASS_ALBEDO_LAST):
            assert np.array_equal(a[name], s[name]), name


def test_peel_colour_is_checked(tmp_path):
    shaded, _ = sphere_jobs(tmp_path)
    bad = json.loads(json.dumps(shaded))
    bad["render"]["peel_colour"] = "lit"
    with pytest.raises(JobError, match="render.peel_colour: 'lit' is not albedo or shaded"):
        check_job(bad)
    bad["render"].update(peel_colour="shaded", peel_mode="two_pass")
    with pytest.raises(JobError, match="render.peel_colour: shaded needs peel_mode portal"):
        check_job(bad)


@pytest.mark.blender
def test_generate_records_the_peel_colour_and_verify_passes(tmp_path):
    outs = {}
    for colour in ("albedo", "shaded"):
        out = tmp_path / colour
        extra = [] if colour == "albedo" else ["--peel-colour", "shaded"]
        run_cli("generate", out, "--categories", "cars", "--limit", "1", "--variant", "plain", "--views", "2",
                *SMALL, "--workers", "1", *extra, check=0)
        outs[colour] = out
    meta = json.loads((outs["shaded"] / "dataset.json").read_text())
    assert meta["config"]["peel_colour"] == "shaded"
    assert "peel_colour" not in json.loads((outs["albedo"] / "dataset.json").read_text())["config"]  # the default
    assert "--peel-colour shaded" in (outs["shaded"] / "README.md").read_text()
    (job,) = list((outs["shaded"] / "jobs").rglob("*.json"))
    assert json.loads(job.read_text())["render"]["peel_colour"] == "shaded"
    result = run_cli("verify", outs["shaded"], "--no-progress", "--workers", "1")
    assert result.returncode == 0, result.stdout + result.stderr
    # same instance and views: every file but the peeled colour (and the card and records that
    # name the option) is the same
    (rec_a,), (rec_s,) = instances(outs["albedo"]), instances(outs["shaded"])
    assert rec_a["model_id"] == rec_s["model_id"]
    folder_a, folder_s = (out / r["split"] / r["synset"] / r["model_id"] for out, r in
                          ((outs["albedo"], rec_a), (outs["shaded"], rec_s)))
    names = sorted(p.name for p in folder_a.iterdir())
    assert names == sorted(p.name for p in folder_s.iterdir())
    differ = [n for n in names if (folder_a / n).read_bytes() != (folder_s / n).read_bytes()]
    assert differ and all("Color_01" in n or "Layers" in n for n in differ), differ
    for name in (n for n in names if "Color_01" in n):
        a = np.asarray(Image.open(folder_a / name)).astype(np.int16)
        s = np.asarray(Image.open(folder_s / name)).astype(np.int16)
        inside = (a < 255).any(-1)
        assert np.array_equal(inside, (s < 255).any(-1) | (a < 255).any(-1))    # white off the mask in both
        assert np.abs(a - s)[inside].mean() > 5                                   # plain's lights are not white
