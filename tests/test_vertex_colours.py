"""Vertex colours drive the base colour in the RGB render and in the peeled albedo.

A sphere whose vertices are red on one side (x < 0) and green on the other is written
as PLY (8-bit, sRGB-encoded), OBJ (``v x y z r g b``) and GLB (``COLOR_0``, linear),
rendered by the real worker lit flat (a white world of radiance 1 and no lights: a
diffuse convex surface then shows exactly its albedo) and read back.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from shapenetcoco.pipeline import composite, plan, defaults
from shapenetcoco.meshes import prepare, canonical
from shapenetcoco.geometry.colour import linear_to_srgb, srgb_to_linear
from shapenetcoco.pipeline.settings import RenderSettings
from shapenetcoco.sources.items import MeshItem

RED, GREEN = np.array([200, 40, 30]), np.array([30, 180, 60])  # 8-bit sRGB


def coloured_sphere() -> trimesh.Trimesh:
    """Faces with a centroid at x < 0 red, the others green (vertices duplicated per side)."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    left = mesh.triangles_center[:, 0] < 0
    parts, colours, offset = [], [], 0
    vertices = []
    for side, colour in ((left, RED), (~left, GREEN)):
        faces = mesh.faces[side]
        used, inverse = np.unique(faces, return_inverse=True)
        vertices.append(mesh.vertices[used])
        parts.append(inverse.reshape(-1, 3) + offset)
        colours.append(np.tile(np.append(colour, 255), (len(used), 1)))
        offset += len(used)
    sphere = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(parts), process=False)
    sphere.visual.vertex_colors = np.concatenate(colours).astype(np.uint8)
    return sphere


def write_formats(folder):
    sphere = coloured_sphere()
    folder.mkdir()
    sphere.export(str(folder / "sphere.ply"))
    encoded = sphere.visual.vertex_colors[:, :3] / 255.0
    lines = ["v " + " ".join(repr(float(c)) for c in (*p, *e)) for p, e in zip(sphere.vertices, encoded)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in sphere.faces]
    (folder / "sphere.obj").write_text("\n".join(lines) + "\n")
    glb = sphere.copy()  # glTF COLOR_0 is linear: store the linear values of the same colours
    linear = np.round(srgb_to_linear(encoded) * 255).astype(np.uint8)
    glb.visual.vertex_colors = np.concatenate([linear, np.full((len(linear), 1), 255, np.uint8)], axis=1)
    glb.export(str(folder / "sphere.glb"))
    return ["sphere.ply", "sphere.obj", "sphere.glb"]


@pytest.mark.parametrize("name", ["sphere.ply", "sphere.obj", "sphere.glb"])
def test_canonical_obj_keeps_colours(tmp_path, name):
    write_formats(tmp_path / "m")
    canon, warnings = prepare.read_canon(tmp_path / "m" / name, tmp_path / "m", tmp_path / "out")
    assert canon.colours is not None and canon.colours.shape == (len(canon.vertices), 3)
    tol = 2.5 / 255 if name == "sphere.glb" else 1e-9  # the GLB went through 8-bit linear values
    reds = np.abs(canon.colours - RED / 255).max(axis=1) < tol
    greens = np.abs(canon.colours - GREEN / 255).max(axis=1) < tol
    assert (reds | greens).all() and reds.any() and greens.any()
    assert (canon.vertices[reds, 0] < 0.05).all() and (canon.vertices[greens, 0] > -0.05).all()
    again = canonical.parse_obj(canonical.write(canon, tmp_path / "again").read_bytes()).canon
    assert np.array_equal(again.colours, canon.colours)


@pytest.mark.blender
def test_vertex_colours_render_in_rgb_and_peeled_albedo(tmp_path):
    from shapenetcoco.pipeline.blender import WorkerProcess

    names = write_formats(tmp_path / "m")
    config = RenderSettings.from_preset(defaults.load_preset("plain"), width=80, height=60, fx=90.0, fy=90.0,
                                        cx=39.5, cy=29.5, views=1, samples=16, seed=3, elevation=(0.0, 0.0),
                                        azimuth=(0.0, 0.0), distance=(1.6, 1.6), jitter=0.0, lights=(),
                                        world={"color": [1.0, 1.0, 1.0], "strength": 1.0})
    worker = WorkerProcess(tmp_path / "worker.log")
    try:
        for name in names:
            item = MeshItem("mugs", "03797390", name.replace(".", "_"), path=tmp_path / "m" / name)
            work = tmp_path / name
            mesh = prepare.prepare(item, work, None)
            job, _, _ = plan.build_job(item, mesh, config, str(work / "raw"))
            (work / "job.json").write_text(json.dumps(job))
            worker.run(work / "job.json", 300)
            maps = composite.read_view(work / "raw", 0, 1)
            rgb = composite.composite(maps["rgb"], maps["alpha"], None).astype(int)
            peel = np.round(linear_to_srgb(np.clip(maps["peel_01"], 0, 1)) * 255).astype(int)
            # which image side shows world x < 0: project the world origin's neighbour
            w2c = np.asarray(job["views"][0]["world_to_camera"])
            u_left = (config.fx * (w2c[:3, :3] @ [-0.3, 0, 0] + w2c[:3, 3]) /
                      (w2c[2, :3] @ [-0.3, 0, 0] + w2c[2, 3]))[0] + config.cx
            from scipy import ndimage
            inner = ndimage.binary_erosion(maps["mask"], iterations=3)
            cols = np.arange(config.width)[None, :].repeat(config.height, 0)
            left_side = cols < config.cx - 6 if u_left < config.cx else cols > config.cx + 6
            right_side = cols > config.cx + 6 if u_left < config.cx else cols < config.cx - 6
            for image, label in ((rgb, "Color_00"), (peel, "peeled albedo")):
                red = np.median(image[inner & left_side], axis=0)
                green = np.median(image[inner & right_side], axis=0)
                assert np.abs(red - RED).max() <= 8, (name, label, red)
                assert np.abs(green - GREEN).max() <= 8, (name, label, green)
    finally:
        worker.close()
