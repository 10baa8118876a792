"""Chamfer distance: KD-tree (scipy cKDTree) against dense numpy, 100k vs 100k points.

    python benchmarks/chamfer_speed.py            # --points 100000 --repeats 3

Prints the median seconds of each over the repeats, the ratio and the
difference of the two results (must be below 1e-9).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from shapenetcoco.geometry.chamfer import chamfer, chamfer_dense  # noqa: E402


def timed(fn, *args):
    t = time.perf_counter()
    value = fn(*args)
    return time.perf_counter() - t, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    # two noisy samplings of the same surface (a unit sphere), like a prediction and a ground truth
    a = rng.normal(size=(args.points, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = rng.normal(size=(args.points, 3))
    b = b / np.linalg.norm(b, axis=1, keepdims=True) + rng.normal(scale=0.01, size=b.shape)
    tree, dense = [], []
    for _ in range(args.repeats):
        t, v_tree = timed(chamfer, a, b)
        tree.append(t)
        t, v_dense = timed(chamfer_dense, a, b)
        dense.append(t)
    mt, md = statistics.median(tree), statistics.median(dense)
    print(f"{args.points} vs {args.points} points, median of {args.repeats}:")
    print(f"  KD-tree     {mt:8.3f} s   chamfer {v_tree:.12g}")
    print(f"  dense numpy {md:8.3f} s   chamfer {v_dense:.12g}")
    print(f"  ratio {md / mt:.1f}x, |difference| {abs(v_tree - v_dense):.2e}")


if __name__ == "__main__":
    main()
