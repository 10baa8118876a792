"""Seconds per view, split by phase, against a naive baseline measured in the same run.

    python benchmarks/view_phases.py --views 5            # 640x480, coco preset quality

Meshes: a procedural car of the embedded default and a ~100k-triangle mesh
(two interpenetrating bumpy spheres, 102,400 triangles with the default
--subdivisions 6).

Ours: one Blender process renders all views of an instance; per view one
shaded Cycles render (RGB) and two peel renders (first layers + hit count,
then the last hit), then compositing and writing in Python.

Baseline: a new Blender process per view (import, scene, mesh import, BVH
each time) and one peel render per layer until a layer is empty (the job's
``render.peel_mode: "per_layer"``; the worker then loads the benchmark-only
``blender_scripts/baseline_peel.py``).

Both paths must produce the same maps (checked). Printed: median seconds per
view per phase over the views, and the ratio baseline / ours.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shapenetcoco import composite, meshprep, options, plan  # noqa: E402
from shapenetcoco.render import WorkerProcess  # noqa: E402
from shapenetcoco.settings import RenderSettings  # noqa: E402
from shapenetcoco.sources.backgrounds import open_source  # noqa: E402
from shapenetcoco.sources.items import MeshItem  # noqa: E402


def big_mesh(path: Path, subdivisions: int) -> Path:
    """Two interpenetrating bumpy spheres, 20 * (4**s + 4**(s-1)) triangles (s=6: 102,400), up to 4 hits."""
    parts = []
    for offset, sub in ((-0.35, subdivisions), (0.35, subdivisions - 1)):
        s = trimesh.creation.icosphere(subdivisions=sub)
        v = s.vertices * (1.0 + 0.05 * np.sin(7 * s.vertices[:, :1]) * np.cos(5 * s.vertices[:, 1:2]))
        v = v * [0.6, 0.45, 0.5] + [offset, 0.0, 0.0]
        parts.append(trimesh.Trimesh(v, s.faces, process=False))
    trimesh.util.concatenate(parts).export(str(path))
    return path


def render(item: MeshItem, mesh, config: RenderSettings, work: Path, worker: WorkerProcess, peel_mode: str,
           per_view_process: bool, background) -> list[dict]:
    """Per-view timings {rgb, peel, composite_write, process} of one instance."""
    raw = work / f"raw_{peel_mode}"
    job, meta, bgs = plan.build_job(item, mesh, config, str(raw), background)
    job["render"]["peel_mode"] = peel_mode
    per_view = []
    out = work / f"out_{peel_mode}"
    out.mkdir(parents=True, exist_ok=True)
    batches = [[v] for v in job["views"]] if per_view_process else [job["views"]]
    for views in batches:
        sub = dict(job, views=views)
        path = work / f"job_{peel_mode}.json"
        path.write_text(json.dumps(sub))
        t0 = time.perf_counter()
        if per_view_process:
            worker.close()
        timings = worker.run(path, 3600)
        wall = time.perf_counter() - t0
        n = len(views)
        for view in views:
            t1 = time.perf_counter()
            composite.write_view(raw, out, job, view, meta[view["index"]], bgs[view["index"]])
            write = time.perf_counter() - t1
            per_view.append({"rgb": timings["rgb"] / n, "peel": (timings["peel"] + timings["peel_last"]) / n,
                             "overhead": (wall - timings["rgb"] - timings["peel"] - timings["peel_last"]) / n,
                             "composite_write": write})
    for v in per_view:
        v["total"] = v["rgb"] + v["peel"] + v["overhead"] + v["composite_write"]
    return per_view


def same_maps(work: Path, views: int) -> float:
    """Largest NOCS difference between the two paths' Layers.exr (both layers)."""
    from shapenetcoco.io.exr import read_channels

    worst = 0.0
    for i in range(views):
        a = read_channels(work / "out_two_pass" / f"frame_{i:08d}_Layers.exr")
        b = read_channels(work / "out_per_layer" / f"frame_{i:08d}_Layers.exr")
        for name in ("nocs_00.R", "nocs_01.G", "depth_01.Z", "hits.Y"):
            worst = max(worst, float(np.abs(a[name] - b[name]).max()))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--subdivisions", type=int, default=6, help="sphere subdivisions (6: 102,400 triangles)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()

    config = scaled_preset(args.width, args.height, args.views)
    background = open_source("panoramas")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        car = MeshItem("cars", "02958343", "bench-car", procedural=("cars", 0, 0))
        big = big_mesh(tmp / "big.obj", args.subdivisions)
        cases = [("procedural car", car, meshprep.prepare(car, tmp, tmp / "car_src")),
                 ("100k-triangle mesh", MeshItem("cars", "02958343", "bench-big", path=big),
                  meshprep.prepare(MeshItem("cars", "02958343", "bench-big", path=big), tmp, None))]
        for name, item, mesh in cases:
            work = tmp / item.model_id
            work.mkdir()
            ours_worker = WorkerProcess(work / "ours.log", threads=args.threads)
            ours_worker.run(write_warmup(work, mesh), 600)  # import bpy once, as a long run does
            ours = render(item, mesh, config, work, ours_worker, "two_pass", False, background)
            ours_worker.close()
            base_worker = WorkerProcess(work / "base.log", threads=args.threads)
            base = render(item, mesh, config, work, base_worker, "per_layer", True, background)
            base_worker.close()
            diff = same_maps(work, args.views)
            results[name] = {"faces": mesh.faces, "ours": summarise(ours), "baseline": summarise(base),
                             "max_map_difference": diff}
    print_table(results, args)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


def scaled_preset(width: int, height: int, views: int) -> RenderSettings:
    """The coco preset at ``width`` x ``height`` (intrinsics scaled as ``generate`` does), seed 0."""
    return options.render_settings("coco", views=views, width=width, height=height, seed=0)


def write_warmup(work: Path, mesh) -> Path:
    """A one-view, 8x8 job so the timed run does not include import bpy."""
    job = {"version": 1, "key": "warmup", "mesh": {"path": str(mesh.obj_path)},
           "nocs": {"centre": mesh.centre.tolist(), "diagonal": mesh.diagonal},
           "render": {"width": 8, "height": 8, "samples": 1, "denoise": "none", "layers": 1, "seed": 0,
                      "max_bounces": 0, "clip_start": 1e-3, "clip_end": 1e3},
           "world": {}, "views": [{"index": 0, "K": [[8, 0, 3.5], [0, 8, 3.5], [0, 0, 1]],
                                   "world_to_camera": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 5],
                                                       [0, 0, 0, 1]]}],
           "raw_dir": str(work / "warmup")}
    path = work / "warmup.json"
    path.write_text(json.dumps(job))
    return path


def summarise(per_view: list[dict]) -> dict:
    return {k: statistics.median(v[k] for v in per_view) for k in per_view[0]}


def print_table(results: dict, args) -> None:
    print(f"seconds per view (median over {args.views} views), {args.width}x{args.height}, coco preset")
    phases = ["rgb", "peel", "composite_write", "overhead", "total"]
    print(f"{'mesh':22s} {'path':9s} " + " ".join(f"{p:>15s}" for p in phases))
    for name, r in results.items():
        for path in ("ours", "baseline"):
            print(f"{name:22s} {path:9s} " + " ".join(f"{r[path][p]:15.3f}" for p in phases))
        ratio = {p: r["baseline"][p] / max(r["ours"][p], 1e-9) for p in ("peel", "total")}
        print(f"{'':22s} {'ratio':9s} peel {ratio['peel']:.1f}x, whole view {ratio['total']:.2f}x "
              f"(faces {r['faces']}, max map difference {r['max_map_difference']:.2e})")


if __name__ == "__main__":
    main()
