"""``shapenetcoco preview PATH -o FILE.png``: a sample or a whole dataset at a glance.

PATH is an instance folder (a contact sheet: one row per view with RGB, NOCS 00,
X-NOCS 01, peeled colour, both masks, depth with a scale bar and hit count, then
renders of the union point cloud of the first n views) or a dataset folder (a
grid of random instances, counts per split and category, a histogram of object
coverage per view). ``--ply`` and ``--html`` export an instance's union point
cloud. Drawing is numpy + Pillow (``shapenetcoco.viz``).

Every output (``-o``, ``--ply``, ``--html``, ``--layout``) goes through the contained writer
(``dataset/writer.py``), checked before anything is drawn: its folder must exist (preview
makes no folders: a mistyped path is refused, never created), it may not be a folder, a link,
a FIFO or a device, nor lie inside PATH; a file there is replaced whole (written under a
temporary name beside it, then renamed).

Exit codes: 0 written; 2 bad usage (one line ``shapenetcoco preview: error: ...``,
also for a PATH that is neither an instance nor a dataset, and an output that cannot be
written); 1 a missing or corrupt file (the line names it); 3 the disk filled while writing
(nothing half-written is left).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from .dataset import writer
from .viz.data import PreviewError, usage

IMAGE_SUFFIXES = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG", ".webp": "WEBP"}


def fail(exc: Exception, code: int) -> None:
    message = " ".join(str(exc).split())  # one line
    click.echo(f"shapenetcoco preview: error: {message}", err=True)
    sys.exit(code)


def parse_views(text: str | None, available: list[int]) -> list[int] | None:
    """'0,3,7' or '0-4,9' -> view indices (in the given order, duplicates dropped), each must exist."""
    if text is None:
        return None
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                values = list(range(int(lo), int(hi) + 1))
                if not values:
                    raise ValueError
            else:
                values = [int(part)]
        except ValueError:
            raise usage(f"--views: expected indices like 0,3,7 or 0-4, got {text!r}") from None
        out += [v for v in values if v not in out]
    missing = [v for v in out if v not in available]
    if missing:
        raise usage(f"--views: no view {', '.join(map(str, missing))} in this instance "
                    f"(it has {len(available)}: {available[0]}-{available[-1]})")
    return out


def _check_output(arg: str, path: Path | None, suffixes, source: Path) -> Path | None:
    """The output ``path`` of ``arg`` checked before any drawing (suffix, then the contained
    writer's rules, outside the input ``source``); returned as given, or None when not given."""
    if path is None:
        return None
    if path.suffix.lower() not in suffixes:
        raise usage(f"{arg}: {path} should end in {' or '.join(sorted(suffixes))}")
    writer.check_file(arg, path, inputs=[("PATH", source)])
    return path


def _save_image(image, path: Path) -> None:
    with writer.staged(path, "-o") as tmp:
        image.save(tmp, format=IMAGE_SUFFIXES[path.suffix.lower()])


def _write_layout(layout: dict, path: Path) -> None:
    writer.write_file(path, json.dumps(layout, indent=1), "--layout")


@click.command("preview", short_help="Contact sheet of an instance, or a grid of a dataset.")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), metavar="FILE.png",
              help="Image to write (.png, .jpg, .webp): a contact sheet for an instance, a grid for a dataset. "
                   "Required, unless --ply or --html is given for an instance folder.")
@click.option("--views", "views_text", help="Instance: the views shown as rows, e.g. 0,3,7 or 0-4 (default all).")
@click.option("--n", "n_instances", type=int, default=16, show_default=True,
              help="Dataset: random instances in the grid.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the random instances, views and point subsets.")
@click.option("--tile-width", type=int,
              help="Width of each image panel in px, height at the native aspect [sheet 192, grid 128].")
@click.option("--ply", type=click.Path(path_type=Path),
              help="Instance: write the union point cloud of all views (NOCS xyz, RGB of the input views).")
@click.option("--html", type=click.Path(path_type=Path),
              help="Instance: write a self-contained page that orbits the union point cloud in a browser.")
@click.option("--max-points", type=int, default=300_000, show_default=True,
              help="Points drawn per cloud render and in the HTML page (a seeded random subset; the PLY has all).")
@click.option("--coverage-instances", type=int, default=100, show_default=True,
              help="Dataset: instances read for the coverage histogram (0 = all).")
@click.option("--layout", "layout_path", type=click.Path(path_type=Path),
              help="Also write the image's layout (every panel's box and source) as JSON.")
def command(path, output, views_text, n_instances, seed, tile_width, ply, html, max_points,
            coverage_instances, layout_path):
    """Contact sheet of an instance folder, or a grid of a dataset folder; --ply / --html export
    an instance's union point cloud."""
    from .viz import data

    start = time.perf_counter()
    try:
        kind = data.kind_of(path)
        if output is None and ply is None and html is None:
            raise usage("-o: required: nothing to write; give -o FILE.png" +
                        (" (or --ply FILE.ply / --html FILE.html for the point cloud)" if kind == "instance"
                         else " (a dataset folder gives a grid image only)"))
        output = _check_output("-o", output, IMAGE_SUFFIXES, path)
        ply = _check_output("--ply", ply, {".ply"}, path)
        html = _check_output("--html", html, {".html", ".htm"}, path)
        layout_path = _check_output("--layout", layout_path, {".json"}, path)
        if layout_path is not None and output is None:
            raise usage("--layout: describes the image of -o, which is not given")
        if tile_width is not None and not 16 <= tile_width <= 2048:
            raise usage(f"--tile-width: must be between 16 and 2048 px, got {tile_width}")
        if max_points < 1:
            raise usage(f"--max-points: must be >= 1, got {max_points}")
        if kind == "dataset":
            for arg, value in (("--ply", ply), ("--html", html), ("--views", views_text)):
                if value is not None:
                    raise usage(f"{arg}: only for an instance folder; {path} is a dataset folder")
            if not 1 <= n_instances <= 1024:
                raise usage(f"--n: must be between 1 and 1024, got {n_instances}")
            if coverage_instances < 0:
                raise usage(f"--coverage-instances: must be >= 0, got {coverage_instances}")
            written = _dataset(path, output, n_instances, seed, tile_width or 128, coverage_instances, layout_path)
        else:
            written = _instance(path, output, views_text, seed, tile_width or 192, ply, html, max_points,
                                layout_path)
    except PreviewError as exc:
        fail(exc, exc.code)
    except OSError as exc:  # e.g. an output folder that cannot be written
        fail(PreviewError(f"{getattr(exc, 'filename', '') or ''}: {exc.strerror or exc}".lstrip(": ")), 1)
    for line in written:
        click.echo(line)
    click.echo(f"done in {time.perf_counter() - start:.2f} s", err=True)


def _instance(path, output, views_text, seed, tile_width, ply, html, max_points, layout_path) -> list[str]:
    from .viz import data
    from .viz.points import Cloud, view_cloud, write_ply

    inst = data.find_instance(path)
    rows = parse_views(views_text, inst.views)
    if rows is not None and output is None:
        raise usage("--views: selects the rows of -o's contact sheet, which is not given")
    written = []
    if output is not None:
        from .viz.sheet import contact_sheet

        image, layout, cloud = contact_sheet(inst, rows, tile_width=tile_width, max_points=max_points, seed=seed)
        _save_image(image, output)
        written.append(f"wrote {output} ({image.width}x{image.height}, {len(layout['rows'])} view rows, "
                       f"{len(cloud):,} cloud points)")
        if layout_path is not None:
            _write_layout(layout, layout_path)
            written.append(f"wrote {layout_path}")
    else:
        cloud = Cloud.concat([view_cloud(data.load_view(inst.path, v)) for v in inst.views])
    if ply is not None:
        with writer.staged(ply, "--ply") as tmp:
            write_ply(tmp, cloud, [f"shapenetcoco preview: union of both layers over {len(inst.views)} views of "
                                   f"{inst.key} ({inst.category})",
                                   "x y z = NOCS; colour = Color_00 at layer 00, Color_01 (peeled) at layer 01"])
        written.append(f"wrote {ply} ({len(cloud):,} points)")
    if html is not None:
        from .viz.html import write_html

        with writer.staged(html, "--html") as tmp:
            info = write_html(tmp, cloud, f"{inst.category} {inst.model_id} ({inst.split}, {len(inst.views)} views)",
                              max_points, seed)
        written.append(f"wrote {html} ({info['points']:,} of {info['total']:,} points, "
                       f"{info['bytes'] / 1e6:.1f} MB)")
    return written


def _dataset(path, output, n, seed, tile_width, coverage_instances, layout_path) -> list[str]:
    from .viz import data
    from .viz.sheet import dataset_grid

    ds = data.load_dataset(path)
    image, layout = dataset_grid(ds, n=n, seed=seed, tile_width=tile_width, coverage_instances=coverage_instances)
    _save_image(image, output)
    written = [f"wrote {output} ({image.width}x{image.height}, {len(layout['cells'])} of "
               f"{layout['instances']} instances)"]
    if layout_path is not None:
        _write_layout(layout, layout_path)
        written.append(f"wrote {layout_path}")
    return written
