"""Image quality of the shaded RGB against its render time, for each render setting.

    python benchmarks/rgb_quality.py                        # coco, 3 instances x 4 views, 640x480
    python benchmarks/rgb_quality.py --only "before;quality default" --repeats 5
    python benchmarks/rgb_quality.py --variant plain --work /tmp/rgbq   # keep (and reuse) the reference
    python benchmarks/rgb_quality.py --repeats 3 --vary-seed      # PSNR over 3 seeds, +- its standard error

The same views (the same jobs: cameras, the panorama that lights the object or the
preset's lights, backgrounds) are rendered with every setting of ``SETTINGS`` and once
as a reference of ``--reference-samples`` (1024) samples without denoising, with
another Cycles seed. Over the object's pixels (mask 00: the reference's peel hits >= 1)
the script reports the PSNR and the mean absolute error of the 8-bit sRGB image the
dataset stores (Color_00: the render composited over the view's background), pooled
over every view, against the seconds per view of the RGB render as the worker times it
(median over views and repeats), as CPU seconds of the worker process and as wall
seconds. Timed renders run in one worker with one Cycles thread, pinned to one core (a
per-core rate; CPU seconds stay steady on a shared machine), every setting rendering one
instance before the next instance, in a shuffled order; the reference renders first, on
every core.

With ``--vary-seed`` each repeat renders with another seed and the PSNR is the mean over
repeats, with its standard error and the difference from the first setting named, paired
by seed. Rows named "world turns" render a panorama-lit view as before ``render.turn_scene``
(the world's look-up turned rather than the scene).

``before`` is the presets' RGB before the speed work (``common.BEFORE``); ``default``,
``draft`` and ``high`` are the ``--quality`` levels of ``generate``
(``shapenetcoco/pipeline/settings.py``, ``QUALITY``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from shapenetcoco.pipeline.job import RAW_PEEL, raw_name
from shapenetcoco.pipeline import composite  # noqa: E402
from shapenetcoco.pipeline.blender import WorkerProcess  # noqa: E402
from shapenetcoco import options  # noqa: E402
from shapenetcoco.pipeline.settings import QUALITY  # noqa: E402

B = common.BEFORE
CROP = dict(B, crop=True, turn_scene=True)  # the rows below draw panorama-lit views in the panorama's frame
# name -> job["render"] keys; every setting is complete (the preset's values do not leak in)
SETTINGS = {
    "before": dict(B),
    "crop": CROP,
    "crop, 8 spp": dict(CROP, samples=8),
    "crop, 12 spp": dict(CROP, samples=12),
    "crop, 24 spp": dict(CROP, samples=24),
    "crop, 32 spp": dict(CROP, samples=32),
    "crop, OIDN balanced": dict(CROP, denoise_quality="balanced"),
    "crop, OIDN fast quality": dict(CROP, denoise_quality="fast"),
    "crop, OIDN albedo guide only": dict(CROP, denoise_passes="albedo"),
    "crop, 8 spp, OIDN accurate": dict(CROP, samples=8, denoise="accurate"),
    "crop, 12 spp, OIDN accurate": dict(CROP, samples=12, denoise="accurate"),
    "crop, no light tree": dict(CROP, light_tree=False),
    "crop, 2 bounces": dict(CROP, max_bounces=2),
    "crop, adaptive 32 spp, 0.05": dict(CROP, samples=32, adaptive_threshold=0.05),
    "crop, adaptive 24 spp, 0.1": dict(CROP, samples=24, adaptive_threshold=0.1),
    "crop, margin 2": dict(CROP, crop_margin=2),
    "crop, 14 spp": dict(CROP, samples=14),
    "crop, blue noise": dict(CROP, sampling_pattern="blue_noise"),
    "crop, 1 bounce": dict(CROP, max_bounces=1),
    "crop, importance map 256": dict(CROP, environment_map=256),
    "crop, importance map 1024": dict(CROP, environment_map=1024),
    "crop, adaptive 16 spp, min 8, 0.1": dict(CROP, adaptive_threshold=0.1, adaptive_min_samples=8),
    "crop, adaptive 24 spp, min 8, 0.2": dict(CROP, samples=24, adaptive_threshold=0.2, adaptive_min_samples=8),
    "crop, 12 spp, blue noise": dict(CROP, samples=12, sampling_pattern="blue_noise"),
    "crop, 14 spp, blue noise": dict(CROP, samples=14, sampling_pattern="blue_noise"),
    "crop, blue noise, no light tree": dict(CROP, sampling_pattern="blue_noise", light_tree=False),
    "crop, 14 spp, blue noise, no light tree": dict(CROP, samples=14, sampling_pattern="blue_noise", light_tree=False),
    "crop, 13 spp, blue noise, no light tree": dict(CROP, samples=13, sampling_pattern="blue_noise", light_tree=False),
    "crop, blue noise, OIDN fast quality": dict(CROP, sampling_pattern="blue_noise", denoise_quality="fast"),
    "crop, blue noise, 1 bounce": dict(CROP, sampling_pattern="blue_noise", max_bounces=1),
    "crop, blue noise, importance map 768": dict(CROP, sampling_pattern="blue_noise", environment_map=768),
    "crop, 12 spp, blue noise, importance map 1024": dict(CROP, samples=12, sampling_pattern="blue_noise",
                                                          environment_map=1024),
    "crop, blue noise, no light tree, 1 bounce, OIDN fast": dict(CROP, sampling_pattern="blue_noise",
                                                                 light_tree=False, max_bounces=1,
                                                                 denoise_quality="fast"),
    "crop, blue noise, no light tree, importance map 1024": dict(CROP, sampling_pattern="blue_noise",
                                                                 light_tree=False, environment_map=1024),
    "crop, no light tree, world turns": dict(CROP, light_tree=False, turn_scene=False),
    "crop, 14 spp, blue noise, no light tree, world turns": dict(CROP, samples=14, sampling_pattern="blue_noise",
                                                                 light_tree=False, turn_scene=False),
    "crop, 12 spp, blue noise, no light tree": dict(CROP, samples=12, sampling_pattern="blue_noise", light_tree=False),
    "crop, 11 spp, blue noise, no light tree": dict(CROP, samples=11, sampling_pattern="blue_noise", light_tree=False),
}
SETTINGS.update({  # fewer samples with a finer panorama importance map
    f"crop, {n} spp, blue noise, no light tree, importance map {m}": dict(
        CROP, samples=n, sampling_pattern="blue_noise", light_tree=False, environment_map=m)
    for n, m in ((10, 1024), (11, 1024), (12, 1024), (10, 2048), (8, 2048), (12, 768), (11, 768))})
QUALITY_KEYS = ("samples", "denoise", "denoise_quality", "denoise_passes", "max_bounces", "adaptive_threshold",
                "crop", "sampling_pattern", "light_tree", "environment_map", "environment_samples")


def quality_levels(variant: str) -> dict:
    """``--quality`` levels of ``generate``: the job keys a level gives the variant."""
    levels = {}
    for level in QUALITY:
        config = options.render_settings(variant, quality=level)
        levels[f"quality {level}"] = dict(B, **{k: getattr(config, k) for k in QUALITY_KEYS}, peel_mode="portal",
                                          turn_scene=True)  # as generate renders it
    return levels


def digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def render_reference(jobs, work: Path, samples: int) -> list[dict]:
    """Reference renders (reused from ``work`` when the same job was rendered before)."""
    worker = WorkerProcess(work / "reference.log", threads=0)
    refs = []
    for job, meta, backgrounds in jobs:
        ref = json.loads(json.dumps(job))
        ref["render"].update(samples=samples, environment_samples=0, denoise="none", adaptive_threshold=0.0, crop=True, crop_margin=2,
                             peel=True, peel_mode="portal", seed=(job["render"]["seed"] + 1) % 2**32,
                             sampling_pattern="tabulated_sobol", light_tree=True, environment_map=512)
        # keys at the worker's default are left out: the reference does not change with the preset
        for key in ("sampling_pattern", "light_tree", "environment_map", "environment_samples"):
            if ref["render"].get(key) == common.WORKER_DEFAULTS[key]:
                ref["render"].pop(key)
        folder = work / f"reference_{digest(ref)}"
        ref["raw_dir"] = str(folder)
        done = folder / "done"
        if not done.exists():
            path = work / f"reference_{digest(ref)}.json"
            path.write_text(json.dumps(ref))
            print(f"reference: {job['key']} ({samples} samples, {len(job['views'])} views)", flush=True)
            worker.run(path, 24 * 3600)
            done.write_text("ok")
        refs.append({"folder": folder})
    worker.close()
    return refs


def images(job, meta, backgrounds, folder: Path):
    """Per view: (8-bit sRGB composite, object mask or None)."""
    out = []
    for view in job["views"]:
        i = view["index"]
        rgb = composite.read_raw_rgb(folder, i)
        image = composite.composite(np.stack([rgb[c] for c in "RGB"], -1), rgb["A"], backgrounds[i])
        peel = folder / raw_name(RAW_PEEL, i)
        mask = np.rint(composite.read_raw(peel)["hits.X"]) >= 1 if peel.exists() else None
        out.append((image, mask))
    return out


def quality(test: list, reference: list) -> tuple[float, float, int]:
    """Pooled PSNR (dB) and mean absolute error (8-bit units) over the reference's masks."""
    sse, sae, n = 0.0, 0.0, 0
    for (image, _), (ref, mask) in zip(test, reference):
        d = image[mask].astype(np.float64) - ref[mask].astype(np.float64)
        sse += float((d ** 2).sum())
        sae += float(np.abs(d).sum())
        n += d.size
    mse = sse / n
    return (10 * np.log10(255.0 ** 2 / mse) if mse > 0 else float("inf")), sae / n, n // 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="coco")
    ap.add_argument("--per-category", type=int, default=1, help="instances per category (cars, chairs, airplanes)")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference-samples", type=int, default=1024)
    ap.add_argument("--only", help="setting names separated by ';' (default: all)")
    ap.add_argument("--work", type=Path, help="keep renders here (the reference is reused when it exists)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--vary-seed", action="store_true",
                    help="each repeat renders with another seed: PSNR is the mean over repeats, with its "
                         "standard error and the paired difference from the first setting named")
    args = ap.parse_args()
    SETTINGS.update(quality_levels(args.variant))
    names = [n.strip() for n in args.only.split(";")] if args.only else list(SETTINGS)
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        ap.error(f"unknown settings {unknown}; known: {list(SETTINGS)}")

    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory()
        args.work = Path(tmp.name)
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    config = common.preset(args.variant, args.views, args.width, args.height)
    background = common.background_of(config)
    instances = common.prepared(common.procedural_items(args.per_category), work / "prep")
    jobs = [common.build(item, mesh, config, work / "raw", background) for item, mesh in instances]
    refs = render_reference(jobs, work, args.reference_samples)
    reference = [images(*jobs[n], r["folder"]) for n, r in enumerate(refs)]

    core = common.pin_to_one_core()
    worker = WorkerProcess(work / "timed.log", threads=1)
    seconds: dict[str, list[float]] = {n: [] for n in names}
    scores: dict[str, tuple] = {}
    replicates: dict[str, list[tuple]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    order = random.Random(0)
    for rep in range(args.repeats):
        for n, (job, meta, backgrounds) in enumerate(jobs):
            # every setting renders this instance in turn (in a shuffled order), so that a
            # change of the machine's load falls on all of them alike
            for name in order.sample(names, len(names)):
                run = json.loads(json.dumps(job))
                run["render"].update(SETTINGS[name], peel=False)
                if args.vary_seed:
                    run["render"]["seed"] = (run["render"]["seed"] + 7919 * rep) % 2**32
                run["raw_dir"] = str(work / f"test_{n}_{digest(SETTINGS[name])}")
                path = work / f"test_{n}.json"
                path.write_text(json.dumps(run))
                timings = worker.run(path, 24 * 3600)
                seconds[name] += timings["per_view"]["rgb"]
                cpu[name] += timings["per_view_cpu"]["rgb"]
        for name in names:
            if rep == 0 or args.vary_seed:
                test = [img for n, (job, meta, bgs) in enumerate(jobs)
                        for img in images(job, meta, bgs, work / f"test_{n}_{digest(SETTINGS[name])}")]
                replicates[name].append(quality(test, [img for r in reference for img in r]))
                scores[name] = replicates[name][-1]
            print(f"[{rep + 1}/{args.repeats}] {name:40s} {statistics.median(cpu[name]):.3f} CPU s/view "
                  f"({statistics.median(seconds[name]):.3f} wall)  PSNR {scores[name][0]:.2f} dB  "
                  f"MAE {scores[name][1]:.3f}", flush=True)
    worker.close()

    before = statistics.median(cpu["before"]) if "before" in cpu else None
    views = len(jobs) * args.views
    print(f"\n{args.variant}, {len(jobs)} instances x {args.views} views, {args.width}x{args.height}; "
          f"reference {args.reference_samples} samples, no denoising; object pixels {scores[names[0]][2]}; "
          f"RGB CPU seconds per view (one Cycles thread pinned to core {core}; wall beside): median of "
          f"{views} views x {args.repeats} repeats")
    seeded = args.vary_seed and args.repeats > 1
    if seeded:
        print(f"PSNR: mean of {args.repeats} seeds +- its standard error; the paired difference from {names[0]!r}")
        print("| setting | RGB CPU s/view | wall s/view | vs before (CPU) | PSNR (dB) | vs first (dB) | MAE (8-bit) |")
        print("|---|---|---|---|---|---|---|")
    else:
        print("| setting | RGB CPU s/view | wall s/view | vs before (CPU) | PSNR (dB) | MAE (8-bit) |")
        print("|---|---|---|---|---|---|")
    rows = {}
    for name in names:
        c, s = statistics.median(cpu[name]), statistics.median(seconds[name])
        ratio = f"{before / c:.2f}x" if before else ""
        if seeded:
            psnrs = [r[0] for r in replicates[name]]
            diffs = [a - b[0] for a, b in zip(psnrs, replicates[names[0]])]
            psnr, se = statistics.mean(psnrs), statistics.stdev(psnrs) / len(psnrs) ** 0.5
            d, dse = statistics.mean(diffs), (statistics.stdev(diffs) / len(diffs) ** 0.5 if name != names[0] else 0.0)
            mae = statistics.mean(r[1] for r in replicates[name])
            rows[name] = {"settings": SETTINGS[name], "cpu_seconds_per_view": c, "seconds_per_view": s,
                          "psnr_db": psnr, "psnr_se": se, "psnr_seeds": psnrs, "mae": mae}
            print(f"| {name} | {c:.3f} | {s:.3f} | {ratio} | {psnr:.2f} +- {se:.2f} | {d:+.2f} +- {dse:.2f} | {mae:.3f} |")
            continue
        psnr, mae, _ = scores[name]
        rows[name] = {"settings": SETTINGS[name], "cpu_seconds_per_view": c, "seconds_per_view": s,
                      "psnr_db": psnr, "mae": mae}
        print(f"| {name} | {c:.3f} | {s:.3f} | {ratio} | {psnr:.2f} | {mae:.3f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
