"""How many workers one ``generate`` driver can feed: its per-view writing (compositing, PNG and
EXR encoding: ``composite.write_view``) timed in one thread and in two threads of one process.

    python benchmarks/driver_writes.py --views 8 --repeats 3      # 640x480, coco preset

The local executor runs each worker's writing in that worker's driver thread, so
writing scales with workers only as far as it runs outside Python's GIL. With
t1 the seconds per view in one thread and S the speed-up of two threads,
Amdahl's law gives the parallel fraction p = 2 (1 - 1/S) and the GIL-held
seconds per view g = (1 - p) t1; one driver then saturates near 1/g views/s.
Printed: medians over repeats of t1, the two-thread time, S, p, g.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from shapenetcoco.pipeline import composite, plan  # noqa: E402
from shapenetcoco.meshes import prepare  # noqa: E402
from shapenetcoco.pipeline.blender import WorkerProcess  # noqa: E402
from shapenetcoco.sources.backgrounds import open_source  # noqa: E402
from shapenetcoco.sources.items import MeshItem  # noqa: E402
import common  # noqa: E402
from view_phases import write_warmup  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--per-core", type=float, default=0.770,
                    help="views/s of one one-thread worker (benchmarks/throughput.py, '1 x 1')")
    args = ap.parse_args()
    config = common.preset("coco", args.views, args.width, args.height)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        item = MeshItem("cars", "02958343", "bench-car", procedural=("cars", 0, 0))
        mesh = prepare.prepare(item, tmp, tmp / "src")
        raw = tmp / "raw"
        job, meta, bgs = plan.build_job(item, mesh, config, str(raw), open_source("panoramas"))
        (tmp / "job.json").write_text(json.dumps(job))
        worker = WorkerProcess(tmp / "worker.log")
        worker.run(write_warmup(tmp, mesh), 600)
        worker.run(tmp / "job.json", 3600)
        worker.close()
        work = [(i, job["views"][i % args.views]) for i in range(4 * args.views)]

        def write(task) -> None:
            i, view = task
            out = tmp / "out" / str(i)
            out.mkdir(parents=True, exist_ok=True)
            composite.write_view(raw, out, job, view, meta[view["index"]], bgs[view["index"]])

        rows = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            for task in work:
                write(task)
            one = (time.perf_counter() - t) / len(work)
            t = time.perf_counter()
            with ThreadPoolExecutor(2) as pool:
                list(pool.map(write, work))
            two = (time.perf_counter() - t) / len(work)
            rows.append((one, two))
    one = statistics.median(r[0] for r in rows)
    two = statistics.median(r[1] for r in rows)
    speedup = one / two
    parallel = min(1.0, 2 * (1 - 1 / speedup))
    held = (1 - parallel) * one
    print(f"{args.width}x{args.height}, {len(work)} view writes, medians of {args.repeats}")
    print(f"1 thread: {one:.4f} s/view; 2 threads: {two:.4f} s/view; speed-up {speedup:.2f}x; "
          f"parallel fraction {parallel:.2f}; GIL-held {held:.4f} s/view")
    if held > 0:
        print(f"one driver saturates near {1 / held:.0f} views/s = {1 / held / args.per_core:.0f} one-core "
              f"workers at {args.per_core} views/s each")
    else:
        print("no GIL-held time measurable: the writing does not limit workers per driver here")


if __name__ == "__main__":
    main()
