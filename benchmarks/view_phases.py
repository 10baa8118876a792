"""Seconds per view, split by phase: the preset now, as it was before the speed work, a naive
baseline, and an Embree all-hits ray cast of the same pixel rays, all in the same run.

    python benchmarks/view_phases.py --views 5                  # 640x480, coco preset, one pinned core
    python benchmarks/view_phases.py --views 5 --threads 0      # every core, unpinned

Meshes: a procedural car of the embedded default and a ~100k-triangle mesh
(two interpenetrating bumpy spheres, 102,400 triangles with the default
--subdivisions 6).

- now: the preset as ``generate`` renders it: one Blender process for all views; per
  view one shaded Cycles render of the object's box (RGB) and one peel render (the last
  hit found by sending each ray back from a sphere around the scene,
  ``blender_scripts/peel.py``), then compositing and writing in Python.
- before: the same jobs with the settings before the speed work (``common.BEFORE``:
  the whole image rendered and denoised, 16 samples, OpenImageDenoise high quality,
  two peel renders per view, the second reading the hit count back through an image);
  with ``--before-rev REV`` (e.g. the commit before the speed work) rendered by that
  revision's worker (``git archive`` into a temporary folder; git state is not touched).
- baseline: as before, but a new Blender process per view (import, scene, mesh
  import, BVH each time) and one peel render per layer until a layer is empty
  (``render.peel_mode: "per_layer"``, ``blender_scripts/baseline_peel.py``).
- Embree: trimesh + embreex (``pip install -e '.[bench]'``), every hit of the same
  307,200 pixel rays (``intersects_id(multiple_hits=True)``), one thread, in this process.

"now" and "before" alternate ``--repeats`` times; the baseline runs once. With
``--threads 1`` (default) this process and its workers are pinned to one core, so
Cycles and Embree each use one thread of the same core. The maps are compared: before
and baseline must be equal (max difference 0); now against before is printed (float
rounding of the returning ray, rays that find no way back: ``peel_misses``).
Printed: median seconds per view per phase, ratios before / now and peel / Embree.
"""

from __future__ import annotations

import os
import sys


def _pin_before_threads() -> None:
    """With --threads 1 (the default) pin this process to one core before numpy, Embree or
    OpenEXR start threads of their own: every thread of the run, the workers' included,
    then shares that core."""
    threads = "1"
    for i, arg in enumerate(sys.argv):
        if arg == "--threads" and i + 1 < len(sys.argv):
            threads = sys.argv[i + 1]
        elif arg.startswith("--threads="):
            threads = arg.split("=", 1)[1]
    if threads == "1" and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})


if __name__ == "__main__":
    _pin_before_threads()

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from shapenetcoco.pipeline import composite  # noqa: E402
from shapenetcoco.meshes import prepare  # noqa: E402
from shapenetcoco.dataset.exr import read_channels  # noqa: E402
from shapenetcoco.pipeline.blender import WorkerProcess  # noqa: E402
from shapenetcoco.sources.items import MeshItem  # noqa: E402

PATHS = ("now", "before", "baseline")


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


def render(job, meta, bgs, work: Path, worker: WorkerProcess, path_name: str, per_view_process: bool) -> list[dict]:
    """Per-view timings {rgb, peel, composite_write, overhead} of one instance."""
    raw = Path(job["raw_dir"])
    out = work / f"out_{path_name}"
    out.mkdir(parents=True, exist_ok=True)
    per_view = []
    batches = [[v] for v in job["views"]] if per_view_process else [job["views"]]
    for views in batches:
        sub = dict(job, views=views)
        path = work / f"job_{path_name}.json"
        path.write_text(json.dumps(sub))
        t0 = time.perf_counter()
        if per_view_process:
            worker.close()
        timings = worker.run(path, 3600)
        wall = time.perf_counter() - t0
        n = len(views)
        peel_cpu = timings.get("per_view_cpu", {}).get("peel") or [float("nan")] * n
        for k, view in enumerate(views):
            t1, c1 = time.perf_counter(), time.process_time()
            composite.write_view(raw, out, job, view, meta[view["index"]], bgs[view["index"]])
            write, write_cpu = time.perf_counter() - t1, time.process_time() - c1
            peel = (timings["peel"] + timings["peel_last"]) / n
            per_view.append({"rgb": timings["rgb"] / n, "peel": peel, "composite_write": write,
                             "overhead": (wall - timings["rgb"] - timings["peel"] - timings["peel_last"]) / n,
                             "misses": timings.get("peel_misses", 0) / n, "peel_cpu": peel_cpu[k],
                             "cpu": timings["cpu_s"] / n + write_cpu})
    for v in per_view:
        v["total"] = v["rgb"] + v["peel"] + v["overhead"] + v["composite_write"]
    return per_view


def embree_all_hits(mesh_path: str, job: dict) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds per view of an Embree all-hits cast of every pixel-centre ray
    (BVH built once)."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    sys.path.insert(0, str(common.ROOT / "tests"))
    from raycast import pixel_rays

    mesh = trimesh.load(mesh_path, force="mesh", process=False, skip_materials=True)
    caster = RayMeshIntersector(mesh)
    caster.intersects_first(np.zeros((1, 3)), np.ones((1, 3)))  # builds the BVH
    width, height = job["render"]["width"], job["render"]["height"]
    seconds, cpu = [], []
    for view in job["views"]:
        origins, directions = pixel_rays(np.array(view["K"]), np.array(view["world_to_camera"]), width, height)
        t0, c0 = time.perf_counter(), time.process_time()
        caster.intersects_id(origins, directions, multiple_hits=True, return_locations=True)
        seconds.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return seconds, cpu


def map_difference(work: Path, a: str, b: str, views: int) -> tuple[float, int, int]:
    """Largest difference of the first/last NOCS, last depth and hit count between two
    paths' Layers.exr, the object pixels differing by more than 1e-3, and the object pixels."""
    worst, off, total = 0.0, 0, 0
    for i in range(views):
        x = read_channels(work / f"out_{a}" / f"frame_{i:08d}_Layers.exr")
        y = read_channels(work / f"out_{b}" / f"frame_{i:08d}_Layers.exr")
        mask = (x["mask_00.Y"] > 0.5) | (y["mask_00.Y"] > 0.5)
        diff = np.zeros(mask.shape)
        for name in ("nocs_00.R", "nocs_00.G", "nocs_00.B", "nocs_01.R", "nocs_01.G", "nocs_01.B", "hits.Y"):
            diff = np.maximum(diff, np.abs(x[name] - y[name]))
        diff = np.maximum(diff, np.abs(x["depth_01.Z"] - y["depth_01.Z"]) / max(float(y["depth_01.Z"].max()), 1e-9))
        worst = max(worst, float(diff.max()))
        off += int((diff[mask] > 1e-3).sum())
        total += int(mask.sum())
    return worst, off, total


class RevisionWorker(WorkerProcess):
    """A worker running ``blender_scripts/worker.py`` of another checkout (restarts included)."""

    def __init__(self, script: Path, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.script = script

    def start(self) -> None:
        from shapenetcoco.pipeline import blender as render_module

        saved, render_module.WORKER_SCRIPT = render_module.WORKER_SCRIPT, self.script
        try:
            super().start()
        finally:
            render_module.WORKER_SCRIPT = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--variant", default="coco")
    ap.add_argument("--subdivisions", type=int, default=6, help="sphere subdivisions (6: 102,400 triangles)")
    ap.add_argument("--threads", type=int, default=1, help="Cycles threads (1: pinned to one core; 0: all, unpinned)")
    ap.add_argument("--repeats", type=int, default=3, help="alternations of now and before")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--before-rev", help="render 'before' with this git revision's worker")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()

    core = common.pin_to_one_core() if args.threads == 1 else None
    config = common.preset(args.variant, args.views, args.width, args.height)
    background = common.background_of(config)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        car = MeshItem("cars", "02958343", "bench-car", procedural=("cars", 0, 0))
        big_item = MeshItem("cars", "02958343", "bench-big", path=big_mesh(tmp / "big.obj", args.subdivisions))
        cases = [("procedural car", car, prepare.prepare(car, tmp / "car", tmp / "car_src")),
                 ("100k-triangle mesh", big_item, prepare.prepare(big_item, tmp / "big", None))]
        for name, item, mesh in cases:
            work = tmp / item.model_id
            work.mkdir()
            jobs = {"now": common.build(item, mesh, config, work / "raw_now", background),
                    "before": common.build(item, mesh, config, work / "raw_before", background, common.BEFORE),
                    "baseline": common.build(item, mesh, config, work / "raw_baseline", background,
                                             dict(common.BEFORE, peel_mode="per_layer"))}
            worker = WorkerProcess(work / "worker.log", threads=args.threads)
            worker.run(write_warmup(work, mesh), 600)  # import bpy once, as a long run does
            before_worker = worker
            if args.before_rev:
                before_worker = RevisionWorker(common.checkout(args.before_rev, tmp) / "blender_scripts" / "worker.py", work / "before.log", threads=args.threads)
                before_worker.run(write_warmup(work, mesh), 600)
            runs: dict[str, list[dict]] = {p: [] for p in PATHS}
            for rep in range(args.repeats):
                for path_name, w in (("now", worker), ("before", before_worker)):
                    runs[path_name] += render(*jobs[path_name], work, w, path_name, False)
            worker.close()
            before_worker.close()
            if not args.no_baseline:
                base_worker = (RevisionWorker(common.checkout(args.before_rev, tmp) / "blender_scripts" / "worker.py", work / "base.log", threads=args.threads)
                               if args.before_rev else WorkerProcess(work / "base.log", threads=args.threads))
                runs["baseline"] = render(*jobs["baseline"], work, base_worker, "baseline", True)
                base_worker.close()
            embree, embree_cpu = [], []
            for _ in range(args.repeats):
                wall, cpu = embree_all_hits(str(mesh.obj_path), jobs["now"][0])
                embree += wall
                embree_cpu += cpu
            results[name] = {"faces": mesh.faces, **{p: summarise(r) for p, r in runs.items() if r},
                             "embree_all_hits": statistics.median(embree),
                             "embree_all_hits_cpu": statistics.median(embree_cpu),
                             "now_vs_before": map_difference(work, "now", "before", args.views)}
            if not args.no_baseline:
                results[name]["baseline_vs_before"] = map_difference(work, "baseline", "before", args.views)
    print_table(results, args, core)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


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


def print_table(results: dict, args, core) -> None:
    where = f"one Cycles thread pinned to core {core}" if core is not None else f"threads {args.threads or 'all'}"
    print(f"seconds per view (median over {args.views} views x {args.repeats} repeats; baseline 1 run), "
          f"{args.width}x{args.height}, {args.variant} preset, {where}")
    phases = ["rgb", "peel", "composite_write", "overhead", "total", "cpu"]
    print("wall seconds by phase; cpu: CPU seconds of the worker (whole job / views) and of compositing")
    print(f"{'mesh':22s} {'path':9s} " + " ".join(f"{p:>15s}" for p in phases))
    for name, r in results.items():
        for path in PATHS:
            if path in r:
                print(f"{name:22s} {path:9s} " + " ".join(f"{r[path][p]:15.3f}" for p in phases))
        print(f"{name:22s} {'Embree':9s} {'':15s} {r['embree_all_hits']:15.3f}  (all hits of every pixel ray; "
              f"CPU {r['embree_all_hits_cpu']:.3f}; the peel's CPU now {r['now']['peel_cpu']:.3f})")
        now, before = r["now"], r["before"]
        worst, off, total = r["now_vs_before"]
        line = (f"{'':22s} ratios: whole view before/now {before['total'] / now['total']:.2f}x wall, "
                f"{before['cpu'] / now['cpu']:.2f}x CPU; "
                f"RGB {before['rgb'] / now['rgb']:.2f}x, peel {before['peel'] / now['peel']:.2f}x; "
                f"peel / Embree: now {now['peel'] / r['embree_all_hits']:.2f} wall, "
                f"{now['peel_cpu'] / r['embree_all_hits_cpu']:.2f} CPU; "
                f"before {before['peel'] / r['embree_all_hits']:.2f} wall")
        if "baseline" in r:
            line += f"; baseline/now whole view {r['baseline']['total'] / now['total']:.2f}x"
        print(line)
        print(f"{'':22s} maps: now vs before max difference {worst:.1e}, {off} of {total} object pixels "
              f"> 1e-3 (rays with no way back per view: {now['misses']:.1f}); "
              + (f"baseline vs before max {r['baseline_vs_before'][0]:.1e} " if "baseline_vs_before" in r else "")
              + f"(faces {r['faces']})")


if __name__ == "__main__":
    main()
