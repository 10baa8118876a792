"""Views per second of ``generate`` for 1, 2 and N workers, phases of a view, peak memory per
worker, CPU per view in the driver, and a projection for the full ShapeNetCOCO.

    python benchmarks/throughput.py --instances 2 --views 5 --repeats 3   # 640x480, coco preset
    python benchmarks/throughput.py --nodes 10 --cores-per-node 32        # projection inputs

Each configuration is a real ``shapenetcoco generate`` run into a fresh folder
(embedded default, same seed), timed from the outside; phases come from its
timings log and the driver's CPU from its runs log. The configurations, run in
turn ``--repeats`` times (the figures are medians, so a noisy machine moves
them less):

- ``1 x cores``: one worker with every core's thread (``--workers 1``)
- ``1 x 1``: one worker with one thread, pinned to one core
- ``W x 1``: W one-thread workers, each pinned to its own core (``--workers auto``
  for W = cores)
- ``W x 1 no-pin``: the same, unpinned (the baseline for pinning, same run)
- ``W x 1 two threads each``: the same with two driver threads per worker
  (``SHAPENETCOCO_THREADS_PER_WORKER=2``: one prepares and composites while the other's
  instance renders; the default is one)
- with ``--before-rev REV``: ``before 1 x 1`` and ``before W x 1``, the same commands run
  by git revision REV (``git archive`` into a temporary folder, git state untouched), the
  baseline for the speed of a whole ``generate`` in the same run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FULL_VIEWS = 14_000 * 20  # ShapeNetCOCO: ~14,000 instances x 20 views
PHASES = ("rgb", "peel", "peel_last", "write", "prepare", "finalize")


def run(out: Path, args: argparse.Namespace, workers: int, threads: int, pin: bool, cwd: Path = ROOT,
        env: dict | None = None) -> dict:
    cmd = [sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), "--limit", str(args.instances),
           "--categories", args.categories, "--views", str(args.views), "--width", str(args.width),
           "--height", str(args.height), "--workers", str(workers), "--threads", str(threads),
           "--no-progress", "--seed", "0"] + ([] if pin else ["--no-pin"])
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, env={**os.environ, **(env or {})})
    wall = time.perf_counter() - start
    timings = [json.loads(line) for line in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    run_log = json.loads((out / ".logs" / "runs.jsonl").read_text().splitlines()[-1])
    views = sum(t["views"] if "views" in t else args.views for t in timings)
    return {"views": views, "wall_s": wall, "views_per_s": views / wall,
            "phases_s_per_view": {k: statistics.median(t.get(k, 0.0) / args.views for t in timings) for k in PHASES},
            "worker_cpu_s_per_view": sum(t["cpu_s"] for t in timings) / views,
            "driver_cpu_s_per_view": run_log["driver_cpu_s"] / views,
            "peak_rss_mb": max(t.get("rss_mb", 0.0) for t in timings)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--instances", type=int, default=2, help="per category")
    ap.add_argument("--categories", default="cars,chairs,airplanes")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--nodes", type=int, default=10)
    ap.add_argument("--cores-per-node", type=int, default=32)
    ap.add_argument("--before-rev", help="also run 1 x 1 and W x 1 with this git revision (e.g. the last "
                    "commit before a speed change)")
    ap.add_argument("--only", help="run only these configurations (comma-separated labels, e.g. "
                    "'2 x 1,before 2 x 1': the default layout now and before)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cores = len(os.sched_getaffinity(0))
    configs = [("1 x cores", 1, cores, True), ("1 x 1", 1, 1, True)]
    for w in sorted({2, args.max_workers} - {1}):
        configs += [(f"{w} x 1", w, 1, True), (f"{w} x 1 no-pin", w, 1, False), (f"{w} x 1 two threads each", w, 1, True)]
    if args.before_rev:
        configs += [("before 1 x 1", 1, 1, True), (f"before {args.max_workers} x 1", args.max_workers, 1, True)]
    if args.only:
        wanted = [s.strip() for s in args.only.split(",")]
        unknown = set(wanted) - {c[0] for c in configs}
        if unknown:
            ap.error(f"--only: no configuration {sorted(unknown)}; there are {[c[0] for c in configs]}")
        configs = [c for c in configs if c[0] in wanted]
    runs: dict[str, list[dict]] = {c[0]: [] for c in configs}
    with tempfile.TemporaryDirectory() as tmp:
        before = common.checkout(args.before_rev, Path(tmp)) if args.before_rev else None
        for rep in range(args.repeats):
            for label, workers, threads, pin in configs:
                cwd = before if label.startswith("before") else ROOT
                env = {"SHAPENETCOCO_THREADS_PER_WORKER": "2"} if label.endswith("two threads each") else None
                r = run(Path(tmp) / f"{label.replace(' ', '_').replace(',', '')}_{rep}", args, workers, threads, pin, cwd, env)
                runs[label].append(r)
                print(f"[{rep + 1}/{args.repeats}] {label:14s} {r['views_per_s']:.3f} views/s "
                      f"({r['views']} views in {r['wall_s']:.1f} s)", flush=True)

    def med(label: str, key: str = "views_per_s") -> float:
        return statistics.median(r[key] for r in runs[label])

    print(f"\n{cores} usable cores, {args.width}x{args.height}, medians of {args.repeats} runs")
    print(f"{'workers x threads':18s} {'views/s':>8s} {'worker CPU s/view':>18s} {'driver CPU s/view':>18s} "
          f"{'peak RSS MB':>12s}")
    for label, *_ in configs:
        print(f"{label:18s} {med(label):8.3f} {med(label, 'worker_cpu_s_per_view'):18.3f} "
              f"{med(label, 'driver_cpu_s_per_view'):18.3f} {max(r['peak_rss_mb'] for r in runs[label]):12.0f}")
    for w in sorted({2, args.max_workers} - {1}):
        if {"1 x 1", f"{w} x 1", f"{w} x 1 no-pin", "1 x cores"} <= set(runs):
            print(f"scaling 1 -> {w} one-thread workers: {med(f'{w} x 1') / med('1 x 1'):.2f}x; "
                  f"pinned / unpinned: {med(f'{w} x 1') / med(f'{w} x 1 no-pin'):.2f}x; "
                  f"against 1 x cores: {med(f'{w} x 1') / med('1 x cores'):.2f}x")
    if args.before_rev:
        for w in (1, args.max_workers):
            if {f"{w} x 1", f"before {w} x 1"} <= set(runs):
                print(f"now against {args.before_rev}, {w} x 1: {med(f'{w} x 1') / med(f'before {w} x 1'):.2f}x "
                      f"views/s, {med(f'before {w} x 1', 'worker_cpu_s_per_view') / med(f'{w} x 1', 'worker_cpu_s_per_view'):.2f}x "
                      "less worker CPU per view, driver CPU per view "
                      f"{med(f'before {w} x 1', 'driver_cpu_s_per_view'):.3f} -> {med(f'{w} x 1', 'driver_cpu_s_per_view'):.3f} s")
    first = configs[0][0]
    print(f"\nseconds per view by phase (median over instances and runs), {first}:")
    for k in PHASES:
        print(f"  {k:10s} {statistics.median(r['phases_s_per_view'][k] for r in runs[first]):.3f}")
    hours = None
    if "1 x 1" in runs:  # per-core rate: one pinned one-thread worker is one core's worth
        per_core = med("1 x 1")
        total = args.nodes * args.cores_per_node
        hours = FULL_VIEWS / (per_core * total) / 3600
        print(f"\nprojection: {FULL_VIEWS:,} views at {per_core:.3f} views/s per core on {args.nodes} nodes x "
              f"{args.cores_per_node} cores = {hours:.1f} h ({hours / 24:.2f} days) at {args.width}x{args.height}")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "projection_hours": hours}, indent=1))


if __name__ == "__main__":
    main()
