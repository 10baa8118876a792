"""Resident memory of one Blender worker over hundreds of instances in a row.

    python benchmarks/worker_memory.py --per-category 70      # 210 instances, 1 view each, 96x72

One ``generate --workers 1`` run on the embedded default; the worker reports its
resident set size (VmRSS) after every instance in ``OUT/.logs/timings.jsonl``.
Printed: RSS after the 1st, 10th, 100th and last instance, the largest value
after the 10th, and the growth per 100 instances (least squares from the 10th on).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-category", type=int, default=70, help="instances per category (3 categories)")
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), "--limit",
                        str(args.per_category), "--views", str(args.views), "--width", str(args.width),
                        "--height", str(args.height), "--samples", "4", "--workers", "1", "--no-progress"],
                       cwd=ROOT, check=True, capture_output=True)
        rss = [json.loads(line)["rss_mb"] for line in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    n = len(rss)
    tail = np.asarray(rss[9:])
    slope = np.polyfit(np.arange(len(tail)), tail, 1)[0] * 100 if len(tail) > 1 else 0.0
    print(f"{n} instances in one worker, {args.views} view(s) each, {args.width}x{args.height}")
    marks = [i for i in (1, 10, 100, n) if i <= n]
    print("RSS after instance " + ", ".join(f"{i}: {rss[i - 1]:.0f} MB" for i in marks))
    print(f"largest after the 10th: {tail.max():.0f} MB (+{tail.max() - rss[9]:.0f} MB); "
          f"trend {slope:+.1f} MB per 100 instances")


if __name__ == "__main__":
    main()
