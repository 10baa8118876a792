"""Views per second and CPU seconds per view of ``verify --quick`` and full ``verify``: now
against a ``before`` revision, on the same dataset, in one invocation.

    python benchmarks/verify_speed.py --repeats 5                  # makes the demo dataset first
    python benchmarks/verify_speed.py --dataset OUT --repeats 3    # any dataset

The dataset (without ``--dataset``) is the README's demo, ``generate OUT --limit 2 --views 8``
(6 instances x 8 views, 640x480, coco: panorama backgrounds), made once into ``--work``.
Each configuration runs ``verify`` in a fresh Python process whose working directory is its
revision's code (``common.checkout``: ``git archive``, the repository's git state untouched)
and reports:

- the ``verify()`` call: wall seconds, views per second and CPU seconds per view (the process
  and its worker processes), without the interpreter's start and the imports;
- the command: the same plus the start and the imports (what ``shapenetcoco verify`` costs
  end to end; the CLI adds only its argument parsing and the summary).

Configurations, run in turn ``--repeats`` times (figures are medians; ratios compare medians
of the same invocation): ``before`` (REV's defaults: ``--workers 1``, every check at every
pixel), ``now`` (this tree's defaults: ``--workers auto``, the background at 4096 seeded
pixels per view), ``now, 1 worker`` (``--workers 1``: the work per view, without the
parallelism) and ``now, every pixel`` (``--workers 1 --background-pixels all``: the full-frame
background check as before, at today's cost). Every run must pass the dataset.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BEFORE_REV = "4cfe258"  # main before the verify speed work (issue 29)

# Runs in the revision's folder: times the import and the verify() call of that revision.
DRIVER = r"""
import json, resource, sys, time
start = time.perf_counter()
from pathlib import Path
import shapenetcoco.verify as v
imported = time.perf_counter()
cpu0, kids0 = time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
args = json.loads(sys.argv[1])
kwargs = {k: args[k] for k in ("background_pixels",) if k in args}
t0 = time.perf_counter()
report = v.verify(Path(args["dataset"]), quick=args["quick"], workers=args["workers"], progress=False, **kwargs)
wall = time.perf_counter() - t0
kids = resource.getrusage(resource.RUSAGE_CHILDREN)
cpu = time.process_time() - cpu0 + (kids.ru_utime - kids0.ru_utime) + (kids.ru_stime - kids0.ru_stime)
print(json.dumps({"ok": report.ok, "instances": len(report.instances), "wall_s": wall, "cpu_s": cpu,
                  "import_s": imported - start, "module": v.__file__,
                  "problems": [f"{p.path}: {p.message}" for p in report.all_problems()][:5]}))
"""


def run(code: Path, dataset: Path, quick: bool, workers, extra: dict) -> dict:
    args = {"dataset": str(dataset), "quick": quick, "workers": workers, **extra}
    env = {k: val for k, val in os.environ.items() if k != "PYTHONPATH"}
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(args)], cwd=code, env=env, check=True,
                          capture_output=True, text=True)
    command = time.perf_counter() - start
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not Path(result["module"]).resolve().is_relative_to(code.resolve()):
        raise SystemExit(f"{code}: imported {result['module']}, not this revision's code")
    if not result["ok"]:
        raise SystemExit(f"verify failed the dataset in {code}: {result['problems']}")
    result["command_s"] = command
    return result


def views_of(dataset: Path) -> int:
    lines = (dataset / "manifest.jsonl").read_text().splitlines()
    return sum(json.loads(line)["views"] for line in lines if line.strip())


def make_demo(work: Path) -> Path:
    out = work / "demo"
    if not (out / "dataset.json").exists():
        subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), "--limit", "2", "--views", "8",
                        "--no-progress"], cwd=ROOT, check=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, help="dataset to verify (default: the demo, made in --work)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/shapenetcoco_verify_speed"))
    ap.add_argument("--before-rev", default=BEFORE_REV, help=f"git revision of before (default {BEFORE_REV})")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, help="write every run and the medians here")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    dataset = args.dataset or make_demo(args.work)
    views = views_of(dataset)
    before = common.checkout(args.before_rev, args.work)
    configs = [("before", before, 1, {}), ("now", ROOT, None, {}), ("now, 1 worker", ROOT, 1, {}),
               ("now, every pixel", ROOT, 1, {"background_pixels": None})]
    runs: dict = {}
    for repeat in range(args.repeats):
        for quick in (True, False):
            for name, code, workers, extra in configs:
                r = run(code, dataset, quick, workers, extra)
                runs.setdefault((quick, name), []).append(r)
                print(f"repeat {repeat + 1}/{args.repeats} {'--quick' if quick else 'full'} {name}: "
                      f"{r['wall_s']:.2f} s, {r['cpu_s']:.2f} CPU s", file=sys.stderr, flush=True)
    cores = len(os.sched_getaffinity(0))
    print(f"dataset {dataset}: {views} views; {cores} usable cores ({platform.processor() or platform.machine()}); "
          f"before = {args.before_rev}; medians of {args.repeats} repeats\n")
    print("| mode | configuration | views/s | CPU s per view | command s (start + imports + verify) |")
    print("|---|---|---|---|---|")
    table = {}
    for quick in (True, False):
        for name, *_ in configs:
            rs = runs[(quick, name)]
            wall = statistics.median(r["wall_s"] for r in rs)
            cpu = statistics.median(r["cpu_s"] for r in rs) / views
            command = statistics.median(r["command_s"] for r in rs)
            table[(quick, name)] = {"views_per_s": views / wall, "cpu_s_per_view": cpu, "command_s": command,
                                    "wall_s": wall}
            print(f"| {'--quick' if quick else 'full'} | {name} | {views / wall:.1f} | {cpu:.3f} | {command:.2f} |")
    print()
    for quick in (True, False):
        b = table[(quick, "before")]
        for name in ("now", "now, 1 worker", "now, every pixel"):
            n = table[(quick, name)]
            print(f"{'--quick' if quick else 'full'}: {name} against before: views/s x{n['views_per_s'] / b['views_per_s']:.1f}, "
                  f"CPU per view x{b['cpu_s_per_view'] / n['cpu_s_per_view']:.1f} less, "
                  f"command x{b['command_s'] / n['command_s']:.1f}")
    if args.json:
        args.json.write_text(json.dumps({"dataset": str(dataset), "views": views, "before": args.before_rev,
                                         "runs": {f"{'quick' if q else 'full'} / {n}": r for (q, n), r in runs.items()},
                                         "medians": {f"{'quick' if q else 'full'} / {n}": m
                                                     for (q, n), m in table.items()}}, indent=1))


if __name__ == "__main__":
    main()
