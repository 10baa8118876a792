"""Views per second of ``generate`` for 1, 2 and N workers, phases of a view, peak memory per
worker, and a projection for the full ShapeNetCOCO.

    python benchmarks/throughput.py --instances 6 --views 5             # 640x480, coco preset
    python benchmarks/throughput.py --nodes 10 --cores-per-node 32      # projection inputs

Each configuration is a real ``shapenetcoco generate`` run into a fresh folder
(embedded default, same seed), timed from its own timings log. Two settings
are measured per worker count: Cycles threads = cores / workers (what
generate does by default) and 1 thread per worker (the per-core rate that
scales across cores and nodes).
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

ROOT = Path(__file__).resolve().parent.parent
FULL_VIEWS = 14_000 * 20  # ShapeNetCOCO: ~14,000 instances x 20 views


def run(out: Path, args: argparse.Namespace, workers: int, threads: int | None) -> dict:
    cmd = [sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), "--limit", str(args.instances),
           "--categories", args.categories, "--views", str(args.views), "--width", str(args.width),
           "--height", str(args.height), "--workers", str(workers), "--no-progress", "--seed", "0"]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    start = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    wall = time.perf_counter() - start
    timings = [json.loads(line) for line in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    views = sum(args.views for _ in timings)
    phases = {k: statistics.median(t[k] / args.views for t in timings)
              for k in ("rgb", "peel", "peel_last", "write", "prepare", "finalize")}
    return {"workers": workers, "threads": threads, "wall_s": wall, "views": views,
            "views_per_s": views / wall, "phases_s_per_view": phases,
            "peak_rss_mb": max(t.get("rss_mb", 0.0) for t in timings)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--instances", type=int, default=2, help="per category")
    ap.add_argument("--categories", default="cars,chairs,airplanes")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--max-workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--nodes", type=int, default=10)
    ap.add_argument("--cores-per-node", type=int, default=32)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    counts = sorted({1, 2, args.max_workers})
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in counts:
            for threads in (None, 1):
                label = f"w{workers}-t{threads or 'auto'}"
                results.append(run(Path(tmp) / label, args, workers, threads))
                r = results[-1]
                print(f"{workers} worker(s), threads {threads or 'cores/workers'}: {r['views_per_s']:.3f} views/s "
                      f"({r['views']} views in {r['wall_s']:.1f} s), peak RSS {r['peak_rss_mb']:.0f} MB", flush=True)
    one = next(r for r in results if r["workers"] == 1 and r["threads"] == 1)
    two = next(r for r in results if r["workers"] == 2 and r["threads"] == 1)
    print(f"\nscaling 1 -> 2 workers at 1 thread each: {two['views_per_s'] / one['views_per_s']:.2f}x")
    auto1 = next(r for r in results if r["workers"] == 1 and r["threads"] is None)
    auto2 = next(r for r in results if r["workers"] == 2 and r["threads"] is None)
    print(f"default threads (cores / workers): 1 worker {auto1['views_per_s']:.3f}, "
          f"2 workers {auto2['views_per_s']:.3f} views/s ({auto2['views_per_s'] / auto1['views_per_s']:.2f}x)")
    print("\nseconds per view by phase (median over instances), 1 worker, default threads:")
    for k, v in auto1["phases_s_per_view"].items():
        print(f"  {k:10s} {v:.3f}")
    # per-core rate: the best whole-machine rate over this machine's cores (a "1 thread" worker
    # still keeps more than one core busy, so its own rate would overstate a core)
    best = max(results, key=lambda r: r["views_per_s"])
    per_core = best["views_per_s"] / (os.cpu_count() or 1)
    cores = args.nodes * args.cores_per_node
    hours = FULL_VIEWS / (per_core * cores) / 3600
    print(f"\nprojection: {FULL_VIEWS:,} views at {per_core:.3f} views/s per core (best here: {best['workers']} "
          f"worker(s), threads {best['threads'] or 'cores/workers'}) on {args.nodes} nodes x "
          f"{args.cores_per_node} cores = {hours:.1f} h ({hours / 24:.2f} days) at {args.width}x{args.height}")
    if args.json:
        args.json.write_text(json.dumps({"runs": results, "projection_hours": hours}, indent=1))


if __name__ == "__main__":
    main()
