"""Cost of ``generate --peel-colour shaded`` against the default albedo: the worker's CPU seconds
per view, and the shaded pass's share, for the same instances and views.

    python benchmarks/peel_colour_cost.py [--size 640x480] [--views 5] [--limit 1] [--variant coco]

Runs ``generate`` twice into a temporary folder (one instance per category of the embedded
procedural cars, chairs and airplanes unless ``--limit``; one worker of ``--threads`` Cycles
threads), albedo then shaded, and reads each job's timings (``.logs/timings.jsonl``): ``cpu_s``
(the worker process, every thread, the whole job) over its views, and the shaded pass's CPU
seconds per view (``per_view_cpu.shade``: the 4x last-hit depth render, the threshold map and the
shaded render) and wall seconds per view.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(out: Path, colour: str, args) -> list[dict]:
    width, height = args.size.split("x")
    subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), "--categories",
                    "cars,chairs,airplanes", "--limit", str(args.limit), "--variant", args.variant, "--views",
                    str(args.views), "--width", width, "--height", height, "--peel-colour", colour, "--workers", "1",
                    "--threads", str(args.threads), "--no-progress", "--seed", "0"], cwd=ROOT, check=True)
    return [json.loads(line) for line in (out / ".logs" / "timings.jsonl").read_text().splitlines() if line.strip()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--limit", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--variant", default="coco")
    args = parser.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for colour in ("albedo", "shaded"):
            rows[colour] = run(Path(tmp) / colour, colour, args)
    print(f"{args.variant} {args.size}, {args.views} views per instance, one worker of {args.threads} threads")
    print(f"{'instance':<34}{'albedo CPU s/view':>18}{'shaded CPU s/view':>18}{'ratio':>7}{'shade CPU':>11}{'shade wall':>11}")
    totals = {"albedo": [0.0, 0], "shaded": [0.0, 0], "shade": [0.0, 0.0]}
    for a, s in zip(sorted(rows["albedo"], key=lambda t: t["key"]), sorted(rows["shaded"], key=lambda t: t["key"])):
        views = len(a["per_view"]["rgb"])
        ca, cs = a["cpu_s"] / views, s["cpu_s"] / views
        shade_cpu = sum(s["per_view_cpu"]["shade"]) / views
        shade_wall = sum(s["per_view"]["shade"]) / views
        print(f"{a['key']:<34}{ca:>18.3f}{cs:>18.3f}{cs / ca:>7.2f}{shade_cpu:>11.3f}{shade_wall:>11.3f}")
        totals["albedo"][0] += a["cpu_s"]
        totals["albedo"][1] += views
        totals["shaded"][0] += s["cpu_s"]
        totals["shaded"][1] += views
        totals["shade"][0] += sum(s["per_view_cpu"]["shade"])
        totals["shade"][1] += sum(s["per_view"]["shade"])
    ca, cs = (totals[k][0] / totals[k][1] for k in ("albedo", "shaded"))
    n = totals["shaded"][1]
    print(f"{'all':<34}{ca:>18.3f}{cs:>18.3f}{cs / ca:>7.2f}{totals['shade'][0] / n:>11.3f}{totals['shade'][1] / n:>11.3f}")


if __name__ == "__main__":
    main()
