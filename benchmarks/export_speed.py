"""Export throughput and size: views/s and bytes per view of each ``shapenetcoco export`` format,
and how fast each reads back.

    python benchmarks/export_speed.py                    # generates 2 instances per category, 20 views, 640x480
    python benchmarks/export_speed.py --data OUT          # an existing dataset instead

For OUT itself and for each format (webdataset, webdataset --compress, parquet, xnocs) it prints the export's median
seconds over ``--repeats`` runs as views/s (the whole command in a fresh process: reading every
file with its sha256 check, writing, counting back, the card), the bytes per view of what it
wrote, and the views/s of reading every map back (OUT: ``open_dataset``; webdataset: the
webdataset library's decode; parquet: pyarrow to numpy; xnocs: the PNGs with Pillow).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import shapenetcoco  # noqa: E402
from shapenetcoco.dataset import contract  # noqa: E402

FORMATS = (("webdataset", ()), ("webdataset", ("--compress",)), ("parquet", ()), ("xnocs", ()))


def cli(*args) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "shapenetcoco.cli", *map(str, args)], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def size_of(folder: Path, pattern: str = "*") -> int:
    return sum(p.stat().st_size for p in folder.rglob(pattern) if p.is_file())


def read_out(out: Path) -> int:
    n = 0
    for view in shapenetcoco.open_dataset(out).views():
        for name in view:
            view[name]
        view.K
        n += 1
    return n


def read_webdataset(dest: Path) -> int:
    import webdataset as wds

    return sum(1 for _ in wds.WebDataset(sorted(str(p) for p in dest.glob("*.tar")), shardshuffle=False).decode("rgb8"))



def read_parquet(dest: Path) -> int:
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    n = 0
    for path in sorted(dest.glob("*.parquet")):
        table = pq.read_table(path)
        for name in table.column_names:
            column = table[name].combine_chunks()
            if pa.types.is_struct(column.type):  # the PNGs, decoded
                for data in column.field("bytes").to_pylist():
                    np.asarray(Image.open(io.BytesIO(data)))
            while pa.types.is_fixed_size_list(column.type):
                column = column.flatten()
        n += table.num_rows
    return n


def read_xnocs(dest: Path) -> int:
    from PIL import Image

    n = 0
    for path in sorted(dest.glob("*/*/*/frame_*_Color_00.png")):
        for suffix in ("Color_00.png", "Color_01.png", "NOXRayTL_00.png", "NOXRayTL_01.png"):
            np.asarray(Image.open(path.with_name(path.name.replace("Color_00.png", suffix))))
        (path.with_name(path.name.replace("Color_00.png", "CameraPose.json"))).read_text()
        n += 1
    return n


READERS = {"webdataset": read_webdataset, "parquet": read_parquet, "xnocs": read_xnocs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, help="An existing dataset (default: generate one).")
    ap.add_argument("--limit", type=int, default=2, help="Instances per category to generate.")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import pyarrow.parquet
    import webdataset

    warm = (pyarrow.parquet, webdataset)  # imported before the timings: webdataset's import takes seconds
    del warm

    with tempfile.TemporaryDirectory(prefix="export-bench-") as tmp:
        out = args.data
        if out is None:
            out = Path(tmp) / "out"
            seconds = cli("generate", out, "--limit", args.limit, "--views", args.views, "--width", args.width,
                          "--height", args.height, "--no-progress")
            print(f"generated {out}: {seconds:.0f} s")
        ds = shapenetcoco.open_dataset(out)
        views = ds.n_views
        suffixes = set(contract.VIEW_SUFFIXES)
        out_bytes = sum(int(e["bytes"]) for inst in ds for rel, e in inst.record["files"].items()
                        if (contract.parse_frame(rel.rsplit("/", 1)[-1]) or (0, ""))[1] in suffixes)
        start = time.perf_counter()
        read_out(out)
        read_s = time.perf_counter() - start
        print(f"{len(ds)} instances, {views} views of {ds.size[0]}x{ds.size[1]}, {args.repeats} repeats (median)")
        print(f"{'format':<24}{'export views/s':>16}{'bytes/view':>14}{'read views/s':>14}")
        print(f"{'OUT (open_dataset)':<24}{'-':>16}{out_bytes / views:>14,.0f}{views / read_s:>14.1f}")
        for fmt, extra in FORMATS:
            dest = Path(tmp) / (fmt + "".join(extra))
            times = [cli("export", out, dest, "--format", fmt, *extra, "--no-progress") for _ in range(args.repeats)]
            data = size_of(dest, "*.tar") if fmt == "webdataset" else size_of(dest, "*.parquet") \
                if fmt == "parquet" else sum(size_of(dest / s) for s in contract.SPLITS if (dest / s).is_dir())
            start = time.perf_counter()
            assert READERS[fmt](dest) == views
            read_s = time.perf_counter() - start
            name = f"{fmt} {' '.join(extra)}".strip()
            print(f"{name:<24}{views / statistics.median(times):>16.1f}{data / views:>14,.0f}{views / read_s:>14.1f}")


if __name__ == "__main__":
    main()
