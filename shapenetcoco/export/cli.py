"""The ``shapenetcoco export`` command (registered with the CLI by ``cli.PLUGIN_COMMANDS``)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from ..dataset import card
from ..dataset.reader import open_dataset
from ..errors import ArgError
from .common import (DEFAULT_SHARD, FORMATS, Destination, ExportError, card_lines, check_counts, export_record,
                     generating, parse_maps, parse_shard_size)


def _module(fmt: str):
    if fmt == "webdataset":
        from . import webdataset as module
    elif fmt == "xnocs":
        from . import xnocs as module
    else:
        try:
            from . import parquet as module
        except ImportError as exc:
            raise ExportError(f"--format parquet needs pyarrow ({exc}): pip install 'shapenetcoco[export]'") from None
    return module


def run_export(out: Path, dest: Path, fmt: str, shard_size: str | None = None, shuffle: int | None = None,
               maps: str | None = None, progress: bool = True, echo=None, compress: bool = False) -> dict:
    """Export dataset ``out`` into ``dest`` as ``fmt``; returns the export record (export.json)."""
    from tqdm import tqdm

    echo = echo or (lambda line: click.echo(line, err=True))
    if fmt == "xnocs":
        given = [name for name, value in (("--shard-size", shard_size), ("--shuffle", shuffle), ("--maps", maps))
                 if value is not None]
        if given:
            raise ArgError(given[0], "not for --format xnocs (its layout is the original: every PNG and "
                                     "CameraPose.json of every view, in folders)")
    if compress and fmt != "webdataset":
        raise ArgError("--compress", f"only for --format webdataset ({fmt} is compressed as it is)")
    shard = parse_shard_size(shard_size or DEFAULT_SHARD) if fmt != "xnocs" else None
    module = _module(fmt)
    dataset = open_dataset(out, check=True)
    if not len(dataset):
        raise ExportError(f"OUT: {out} lists no instances yet (manifest.jsonl): nothing to export")
    chosen = parse_maps(maps, dataset) if fmt != "xnocs" else None
    if fmt == "parquet" and dataset.size is None:
        raise ExportError(f"OUT: {out}/dataset.json records no image size (intrinsics): a Parquet schema needs it")
    destination = Destination(dest, Path(out), fmt)
    destination.check()
    if hasattr(module, "estimate") and not compress:  # compressed sizes are known only once written
        destination.room(module.estimate(dataset, chosen))
    running = generating(Path(out))
    if running:
        echo(f"warning: OUT is being generated ({running}): exporting the {len(dataset)} instances listed now")
    expected = {s: sum(i.n_views for i in dataset.instances(s)) for s in ("train", "val", "test")}
    start = time.perf_counter()
    bar = tqdm(total=dataset.n_views, unit="view", desc=f"export {fmt}", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    try:
        with destination:
            splits = module.export(dataset, destination, chosen, shard, shuffle, bar,
                                   **({"compress": True} if compress else {}))
            check_counts(fmt, expected, module.count(destination, splits))
            record = export_record(dataset, fmt, chosen, shuffle, shard, splits, compress)
            text, sheet = card.build(Path(out), [inst.record for inst in dataset], dataset.meta, layout=fmt,
                                     extra=card_lines(fmt, splits, chosen))
            destination.install_all(record, text, sheet)
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    size = sum(f["bytes"] for f in destination.files.values())
    echo(f"exported {dataset.n_views} views of {len(dataset)} instances as {fmt} to {destination.path}: "
         f"{len(destination.files)} files, {size / 1e6:.1f} MB, {seconds:.1f} s "
         f"({dataset.n_views / max(seconds, 1e-9):.1f} views/s)")
    return record


@click.command("export", short_help="Export as webdataset shards, Parquet or the X-NOCS layout.")
@click.argument("out", type=click.Path(path_type=Path))
@click.argument("dest", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(FORMATS), required=True,
              help="webdataset: tar shards, a sample per view (training); parquet: files by split, a row per "
                   "view, with a Hugging Face card (the Hub, pyarrow, datasets); xnocs: the original X-NOCS "
                   "layout without EXR (8-bit PNGs and CameraPose.json), the smallest to share.")
@click.option("--shard-size", metavar="SIZE|N", help=f"webdataset, parquet: files of about SIZE bytes (500MB, "
              f"2GB) or of N views (1000) [default: {DEFAULT_SHARD}].")
@click.option("--shuffle", type=int, metavar="SEED", help="webdataset, parquet: the views of each split in an "
              "order shuffled by SEED (the same seed, the same order) [default: in key order].")
@click.option("--maps", metavar="NAMES", help="webdataset, parquet: only these maps, comma-separated names of "
              "the data contract (rgb, Color_01, NOXRayTL_00, NOXRayTL_01, nocs_00, ..., hits) [default: all]; "
              "the camera is always there.")
@click.option("--compress", is_flag=True, help="webdataset: the float maps gzipped (<layer>.npy.gz, which "
              "webdataset and datasets decode too): several times smaller, slower to write and read.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def command(out, dest, fmt, shard_size, shuffle, maps, compress, no_progress):
    """Export dataset OUT (the instances its manifest lists, each file checked against its sha256)
    into DEST as webdataset shards, Parquet files or the X-NOCS layout, with a dataset card
    (README.md) and export.json. DEST is new (in an existing folder), empty, or an earlier
    export's; every file is staged and renamed, export.json last. Same input and options, same
    bytes."""
    run_export(out, dest, fmt, shard_size, shuffle, maps, progress=not no_progress, compress=compress)
