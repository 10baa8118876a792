"""The instance contact sheet and the dataset grid, with the layout of every panel.

``contact_sheet`` and ``dataset_grid`` return ``(PIL image, layout)``; the
layout (JSON-serialisable) lists every panel's ``box`` = [x0, y0, x1, y1]
(x1, y1 exclusive), what it shows and its label's box, so tools and tests
can find a panel without re-deriving the geometry.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from ..dataset import contract
from . import draw as dr
from .data import Dataset, Instance, PreviewError, coverage, find_instance, frame_name, load_view, read_png
from .points import VIEWPOINTS, Cloud, completeness, render, view_cloud, voxel_ids

MARGIN = 16
GAP = 6          # between panels of a row
ROW_GAP = 8      # between rows
FONT = 14        # labels
SMALL = 12       # scale bar numbers, legends
TITLE = 20
HEADER_EVERY = 10  # repeat the column header every N view rows
GRID_SOURCES = (contract.COLOR_00.suffix, contract.NOCS_00.suffix, contract.NOCS_01.suffix)

# (name, label lines, source file type or EXR channel, kind)
COLUMNS = (
    ("rgb", ("RGB", "Color_00"), contract.COLOR_00.suffix, "photo"),
    ("nocs_00", ("NOCS 00", "first hit"), contract.NOCS_00.suffix, "map"),
    ("nocs_01", ("X-NOCS 01", "last hit"), contract.NOCS_01.suffix, "map"),
    ("peel_01", ("peeled colour", "Color_01"), contract.COLOR_01.suffix, "photo"),
    ("mask_00", ("mask 00", "white = object"), "Layers.exr:mask_00.Y", "map"),
    ("mask_01", ("mask 01", "white = object"), "Layers.exr:mask_01.Y", "map"),
    ("depth_00", ("depth 00", "model units"), "Layers.exr:depth_00.Z", "map"),
    ("depth_01", ("depth 01", "bar: near-far"), "Layers.exr:depth_01.Z", "map"),
    ("hits", ("hits", "per ray"), "Layers.exr:hits.Y", "map"),
)


def wrap(text: str, width: int, size: int) -> list[str]:
    """Greedy word wrap of ``text`` to lines at most ``width`` px wide."""
    lines, line = [], ""
    for word in text.split(" "):
        trial = f"{line} {word}".strip()
        if line and dr.text_size(trial, size)[0] > width:
            lines.append(line)
            line = word
        else:
            line = trial
    return lines + ([line] if line else [])


def tile_size(width: int, height: int, tile_width: int) -> tuple[int, int]:
    """(w, h) of a panel: ``tile_width`` wide at the images' native aspect."""
    return tile_width, max(1, int(round(tile_width * height / width)))


def first_n_values(total: int) -> list[int]:
    """The view counts of the cloud columns: 1, 2, 3, 5 where fewer than ``total``, then ``total``."""
    return [n for n in (1, 2, 3, 5) if n < total] + [total]


def _panel_images(view, tw: int, th: int) -> dict[str, np.ndarray]:
    """The panels of one view at (tw, th): uint8 RGB images, except ``hits`` (float counts,
    coloured once the sheet's largest count is known). Maps are sampled (NEAREST) before
    colour-mapping; the depth range is that of the full-size view."""
    m0, m1 = view.mask
    near, far = dr.depth_range([view.exr["depth_00.Z"], view.exr["depth_01.Z"]], [m0, m1])
    size = (tw, th)
    out = {
        "rgb": dr.resize(view.color_00, size, True),
        "nocs_00": dr.resize(view.nocs_00_png, size, False),
        "nocs_01": dr.resize(view.nocs_01_png, size, False),
        "peel_01": dr.resize(view.color_01, size, True),
    }
    for layer in ("00", "01"):
        mask = dr.resize_map(view.exr[f"mask_{layer}.Y"], size)
        out[f"mask_{layer}"] = np.repeat(np.round(255 * np.clip(mask, 0, 1)).astype(np.uint8)[..., None], 3, -1)
        depth = dr.resize_map(view.exr[f"depth_{layer}.Z"], size)
        out[f"depth_{layer}"] = dr.colour_depth(depth, mask > 0.5, near, far)
    out["hits"] = dr.resize_map(view.exr["hits.Y"], size)
    out["_depth_range"] = (near, far)
    return out


def _row_label(view, instance_views: int) -> list:
    cam = view.camera
    dist = cam.get("distance_normalised", cam.get("distance"))
    lines = [(f"view {view.index}", 16, dr.INK)]
    if cam.get("azimuth") is not None:
        lines.append(f"az {cam['azimuth']:.1f}°")
    if cam.get("elevation") is not None:
        lines.append(f"el {cam['elevation']:.1f}°")
    if dist is not None:
        lines.append(f"dist {dist:.2f}")
    lines.append(f"cover {100 * coverage(view.nocs_00_png):.1f}%")
    return lines


def _column_header(draw, xs, y, tw, max_hits, layout_labels) -> None:
    """Column labels at height ``y`` (the hits column with its colour legend, 1..max_hits)."""
    for (name, lines, _, _), x in zip(COLUMNS, xs):
        room = tw + GAP - 4  # labels never run into the next column
        block = [(ellipsize(lines[0], room, FONT), FONT, dr.INK), (ellipsize(lines[1], room, SMALL), SMALL, dr.MUTED)]
        box = dr.draw_lines(draw, (x, y), block, FONT)
        layout_labels.append({"text": lines[0], "column": name, "box": list(box)})
        if name == "hits":
            lut = dr.hits_colours(max_hits)
            sw = min(18.0, tw / max_hits)  # swatch width; the legend never exceeds the panel
            ly = box[3] + 3
            for k in range(1, max_hits + 1):
                x0, x1 = x + (k - 1) * sw, x + k * sw
                draw.rectangle((round(x0), ly, max(round(x0), round(x1) - 1), ly + 11),
                               fill=tuple(int(c) for c in lut[k]))
            draw.rectangle((x, ly, round(x + max_hits * sw) - 1, ly + 11), outline=dr.MUTED)
            room = dr.text_size(str(max_hits), 11)[0] + 6  # px per number
            label_step = max(1, int(np.ceil(room / sw)))
            for k in range(1, max_hits + 1):
                if ((k - 1) % label_step == 0 and max_hits - k >= label_step) or k == max_hits:
                    t = str(k)
                    w = dr.text_size(t, 11)[0]
                    draw.text((x + (k - 1) * sw + (sw - w) / 2, ly + 13), t, font=dr.font(11), fill=dr.INK)


def _header_height() -> int:
    """Height of the column header: label, sub-label, hits legend and its numbers."""
    h = dr.line_height(FONT) + 2 + dr.line_height(SMALL)
    return h + 3 + 13 + dr.line_height(11)


def contact_sheet(instance: Instance, rows: list[int] | None = None, tile_width: int = 192,
                  max_points: int = 300_000, *, seed: int = 0, cloud_size: int | None = None):
    """Contact sheet of an instance: one row per view in ``rows`` (default all), then the
    union point cloud of the first n views from three fixed viewpoints.

    Returns ``(image, layout, cloud)``: ``cloud`` is the union of both layers over all views.
    """
    rows = list(instance.views) if rows is None else list(rows)
    views_needed = set(rows)
    panels: dict[int, dict] = {}
    labels: dict[int, list] = {}
    clouds: list[Cloud] = []
    max_hits = 1
    dims = None
    distances = []
    tw = th = None
    for index in instance.views:
        view = load_view(instance.path, index)
        shape = view.color_00.shape[:2]
        if dims is None:
            dims = shape
            tw, th = tile_size(shape[1], shape[0], tile_width)
        elif shape != dims:
            raise PreviewError(f"{instance.path / frame_name(index, contract.COLOR_00.suffix)}: size {shape[1]}x{shape[0]} "
                               f"differs from view {instance.views[0]} ({dims[1]}x{dims[0]})")
        clouds.append(view_cloud(view))
        dist = view.camera.get("distance_normalised", view.camera.get("distance"))
        if dist is not None:
            distances.append(float(dist))
        if index in views_needed:
            max_hits = max(max_hits, int(np.rint(view.exr["hits.Y"].max())))
            panels[index] = _panel_images(view, tw, th)
            labels[index] = _row_label(view, len(instance.views))
        del view
    height, width = dims
    for index in panels:
        panels[index]["hits"] = dr.colour_hits(panels[index]["hits"], max_hits)
    cloud = Cloud.concat(clouds)

    # geometry of the view table
    # a fixed-width label column (the widest label any view can have), so the layout depends only on counts
    template = [("view 0000", 16, dr.INK), "az -000.0°", "el -00.0°", "dist 00.00", "cover 100.0%"]
    row_label_w = max([dr.block_size(labels[i], FONT)[0] for i in rows] + [dr.block_size(template, FONT)[0]]) + 12
    sbw = dr.scale_bar_width(SMALL, "00.00")
    xs = []
    x = MARGIN + row_label_w
    for name, *_ in COLUMNS:
        xs.append(x)
        x += tw + GAP
        if name == "depth_01":
            x += sbw + GAP  # the depth scale bar sits right of depth 01
    table_w = x - GAP + MARGIN
    row_h = [max(th, dr.block_size(labels[i], FONT)[1]) for i in rows]
    header_h = _header_height()

    # cloud grid geometry
    ns = first_n_values(len(instance.views))
    cloud_label_w = max(dr.block_size(_viewpoint_label(name), FONT)[0] for name, *_ in VIEWPOINTS) + 12
    if cloud_size is None:
        avail = max(table_w, 900) - 2 * MARGIN - cloud_label_w - GAP * (len(ns) - 1)
        cloud_size = int(np.clip(avail // len(ns), 160, 400))
    cs = cloud_size
    cloud_w = 2 * MARGIN + cloud_label_w + len(ns) * cs + (len(ns) - 1) * GAP
    sheet_w = max(table_w, cloud_w)

    # header text
    dist_text = (f"camera distance {min(distances):.2f} to {max(distances):.2f} bounding-box diagonals "
                 f"(median {np.median(distances):.2f}; per view at left)") if distances else "camera distance unknown"
    shown = "all" if rows == list(instance.views) else ",".join(map(str, rows))
    title = [(f"{instance.category} · {instance.model_id}", TITLE, dr.INK)]
    info = [f"synset {instance.synset} · split {instance.split} · seed "
            f"{instance.seed if instance.seed is not None else '?'}"
            + (f" · variant {instance.variant}" if instance.variant else "")
            + f" · {len(instance.views)} views (rows: {shown}) · {width}x{height} px",
            dist_text,
            "NOCS colour = (x, y, z) in the normalised bounding box; white = background. "
            "Depth: viridis from near (purple) to far (yellow), scale per view. "
            "Hits: intersections of the pixel's ray with the surface."]
    info_lines = []
    for line in info:
        info_lines += wrap(line, sheet_w - 2 * MARGIN, FONT)
    header_lines = title + [(l, FONT, dr.MUTED if k else dr.INK) for k, l in enumerate(info_lines)]
    head_h = dr.block_size(header_lines, FONT)[1]

    n_headers = 1 + (len(rows) - 1) // HEADER_EVERY if rows else 1
    table_h = sum(row_h) + ROW_GAP * max(0, len(rows) - 1) + n_headers * (header_h + ROW_GAP)
    section_lines = wrap("Union point cloud of both layers of the first n views: NOCS positions coloured by NOCS, "
                         "orthographic, the same scale in every panel. Voxels: share of the all-view cloud's "
                         "occupied 64^3 voxels. Complete: share of the all-view cloud's points within 0.01 of the n-view cloud.",
                         sheet_w - 2 * MARGIN, FONT)
    stats_lines = 4
    cloud_head_h = stats_lines * (dr.line_height(FONT) + 2)
    cloud_h = (dr.block_size(section_lines, FONT)[1] + 8 + cloud_head_h + 4
               + len(VIEWPOINTS) * cs + (len(VIEWPOINTS) - 1) * GAP)
    sheet_h = MARGIN + head_h + 14 + table_h + 18 + cloud_h + MARGIN

    canvas = Image.new("RGB", (sheet_w, sheet_h), dr.BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    layout = {"kind": "contact_sheet", "size": [sheet_w, sheet_h], "tile": [tw, th], "source_size": [width, height],
              "instance": instance.key, "views": list(instance.views), "rows": rows, "panels": [],
              "labels": [], "headers": [], "row_labels": [], "clouds": [], "cloud_labels": [],
              "cloud_columns": [], "scale_bars": []}
    box = dr.draw_lines(draw, (MARGIN, MARGIN), header_lines, FONT)
    layout["title"] = {"text": title[0][0], "box": list(box)}
    layout["header"] = [line if isinstance(line, str) else line[0] for line in header_lines]
    y = MARGIN + head_h + 14
    for r, (index, rh) in enumerate(zip(rows, row_h)):
        if r % HEADER_EVERY == 0:
            _column_header(draw, xs, y, tw, max_hits, layout["labels"])
            layout["headers"].append([MARGIN, y, table_w - MARGIN, y + header_h])
            y += header_h + ROW_GAP
        lbox = dr.draw_lines(draw, (MARGIN, y), labels[index], FONT)
        layout["row_labels"].append({"view": index, "text": labels[index][0][0], "box": list(lbox)})
        imgs = panels[index]
        for (name, lines, source, _), x in zip(COLUMNS, xs):
            canvas.paste(Image.fromarray(imgs[name]), (x, y))
            draw.rectangle((x - 1, y - 1, x + tw, y + th), outline=dr.PANEL_EDGE)
            file, _, channel = source.partition(":")
            layout["panels"].append({"view": index, "name": name, "label": lines[0], "box": [x, y, x + tw, y + th],
                                     "source": frame_name(index, file), "channel": channel or None})
            if name == "depth_01":
                near, far = imgs["_depth_range"]
                bx = x + tw + GAP
                dr.vertical_scale_bar(canvas, (bx, y, bx + sbw, y + th), near, far, SMALL)
                layout["scale_bars"].append({"view": index, "box": [bx, y, bx + sbw, y + th],
                                             "near": near, "far": far})
        y += rh + ROW_GAP
    y += 18 - ROW_GAP

    # clouds
    box = dr.draw_lines(draw, (MARGIN, y), section_lines, FONT)
    layout["cloud_title"] = {"text": section_lines[0], "box": list(box)}
    y = box[3] + 8
    all_xyz = cloud.xyz
    ref_vox = voxel_ids(all_xyz) if len(all_xyz) else np.zeros(0, np.int64)
    x0 = MARGIN + cloud_label_w
    columns = []
    for j, n in enumerate(ns):
        keep = np.isin(cloud.view, np.asarray(instance.views[:n], dtype=cloud.view.dtype))
        sub = cloud.select(keep)
        vox = voxel_ids(sub.xyz) if len(sub) else np.zeros(0, np.int64)
        share = len(vox) / max(1, len(ref_vox))
        complete = 1.0 if n == len(instance.views) else completeness(all_xyz, sub.xyz, seed=seed)
        head = [(("all " if n == len(instance.views) else "first ") + f"{n} view{'s' if n > 1 else ''}", FONT + 1, dr.INK),
                (f"{len(sub):,} points", FONT, dr.MUTED), (f"voxels {100 * share:.0f}%", FONT, dr.MUTED),
                (f"complete {100 * complete:.1f}%", FONT, dr.MUTED)]
        x = x0 + j * (cs + GAP)
        hbox = dr.draw_lines(draw, (x, y), head, FONT)
        layout["cloud_columns"].append({"n": n, "text": head[0][0], "box": list(hbox), "points": int(len(sub)),
                                        "voxel_share": share, "complete": complete})
        columns.append((x, n, sub, share))
    y += cloud_head_h + 4
    for i, (vp_name, direction, up) in enumerate(VIEWPOINTS):
        yy = y + i * (cs + GAP)
        lbox = dr.draw_lines(draw, (MARGIN, yy), _viewpoint_label(vp_name), FONT)
        layout["cloud_labels"].append({"text": vp_name, "box": list(lbox)})
        for x, n, sub, share in columns:
            shown_pts = sub.subsample(max_points, seed)
            img = render(shown_pts.xyz, shown_pts.nocs_rgb(), cs, direction, up)
            canvas.paste(Image.fromarray(img), (x, yy))
            layout["clouds"].append({"n": n, "viewpoint": vp_name, "box": [x, yy, x + cs, yy + cs],
                                     "points": int(len(sub)), "drawn": int(len(shown_pts)),
                                     "voxel_share": share})
    return canvas, layout, cloud


def _viewpoint_label(name: str) -> list:
    """'front 3/4 (az 35, el 25)' -> two lines: the name, then the angles (smaller, one per line)."""
    short, _, rest = name.partition(" (")
    return [(short, FONT, dr.INK)] + [(part.strip(" )"), SMALL, dr.MUTED) for part in rest.split(",") if part]


def ellipsize(text: str, width: int, size: int) -> str:
    """``text`` cut with '...' to fit ``width`` px."""
    if dr.text_size(text, size)[0] <= width:
        return text
    while text and dr.text_size(text + "...", size)[0] > width:
        text = text[:-1]
    return text + "..."


def dataset_grid(dataset: Dataset, n: int = 16, seed: int = 0, tile_width: int = 128,
                 *, coverage_instances: int = 100, columns: int = 4):
    """A grid of ``n`` random instances (seeded; RGB | NOCS 00 | X-NOCS 01 of one random view each),
    counts per split and category, and a histogram of object pixel coverage per view.

    Returns ``(image, layout)``.
    """
    rng = np.random.default_rng(seed)
    records = dataset.records
    pick = sorted(rng.choice(len(records), size=min(n, len(records)), replace=False).tolist())
    chosen = sorted((records[i] for i in pick), key=lambda r: (r.get("category", r["synset"]), r["split"], r["model_id"]))

    # coverage per view over a seeded sample of instances (all when coverage_instances <= 0)
    if coverage_instances and coverage_instances < len(records):
        cov_records = [records[i] for i in sorted(rng.choice(len(records), size=coverage_instances, replace=False))]
    else:
        cov_records = records
    values = []
    for r in cov_records:
        folder = dataset.instance_path(r)
        if not folder.is_dir():
            raise PreviewError(f"{folder}: missing instance folder (listed in {dataset.path / contract.MANIFEST})")
        for v in find_instance(folder, dataset.path, r).views:
            values.append(coverage(read_png(folder / frame_name(v, contract.NOCS_00.suffix))))
    values = np.asarray(values)

    # cells
    cells = []
    dims = None
    for r in chosen:
        inst = find_instance(dataset.instance_path(r), dataset.path, r)
        v = int(inst.views[int(rng.integers(len(inst.views)))])
        imgs = [read_png(inst.path / frame_name(v, t)) for t in GRID_SOURCES]
        dims = dims or imgs[0].shape[:2]
        cells.append((inst, v, imgs))
    height, width = dims
    tw, th = tile_size(width, height, tile_width)
    cell_w = 3 * tw + 2 * 3
    caption_h = 2 * (dr.line_height(FONT) + 2)
    cell_h = th + 4 + caption_h
    cols = max(1, min(columns, len(cells)))
    grid_rows = int(np.ceil(len(cells) / cols))

    # counts per split and category
    splits_order = ["train", "val", "test"]
    counts: dict[tuple[str, str], int] = {}
    cats = {}
    for r in records:
        cat = r.get("category") or r["synset"]
        cats[cat] = r["synset"]
        counts[(cat, r["split"])] = counts.get((cat, r["split"]), 0) + 1
        if r["split"] not in splits_order:
            splits_order.append(r["split"])
    table = [["category", "synset"] + splits_order + ["all"]]
    for cat in sorted(cats):
        row = [counts.get((cat, s), 0) for s in splits_order]
        table.append([cat, cats[cat]] + [str(c) for c in row] + [str(sum(row))])
    tot = [sum(counts.get((c, s), 0) for c in cats) for s in splits_order]
    table.append(["all", ""] + [str(c) for c in tot] + [str(sum(tot))])
    col_w = [max(dr.text_size(str(row[k]), FONT)[0] for row in table) + 18 for k in range(len(table[0]))]
    lh = dr.line_height(FONT) + 4
    table_w, table_h = sum(col_w), lh * len(table)
    hist_size = (520, 230)

    meta = dataset.meta
    cfg = meta.get("config", {})
    views_total = sum(int(r.get("views", 0)) for r in records)
    failures = 0
    fpath = dataset.path / "failures.jsonl"
    if fpath.exists():
        failures = sum(1 for line in fpath.read_text(errors="replace").splitlines() if line.strip())
    grid_w = cols * cell_w + (cols - 1) * 2 * GAP
    sheet_w = 2 * MARGIN + max(grid_w, table_w + 40 + hist_size[0])
    info = (f"format {meta.get('format', '?')} · variant {meta.get('variant', '?')} · seed {meta.get('seed', '?')} · "
            f"{cfg.get('width', width)}x{cfg.get('height', height)} px · {cfg.get('views', '?')} views per instance · "
            f"{len(records)} instances, {views_total} views · {failures} failed (failures.jsonl) · "
            f"generator {meta.get('generator', {}).get('version', '?')}")
    header = [(f"dataset {dataset.path.name}", TITLE, dr.INK)] + \
        [(l, FONT, dr.MUTED) for l in wrap(f"{dataset.path.resolve()}", sheet_w - 2 * MARGIN, FONT)] + \
        [(l, FONT, dr.INK) for l in wrap(info, sheet_w - 2 * MARGIN, FONT)]
    head_h = dr.block_size(header, FONT)[1]
    stats_h = max(table_h, hist_size[1])
    section = wrap(f"{len(cells)} random instances (seed {seed}) of {len(records)}: RGB | NOCS 00 | X-NOCS 01 "
                   "of one random view each", sheet_w - 2 * MARGIN, FONT)
    section_h = dr.block_size(section, FONT)[1]
    sheet_h = MARGIN + head_h + 14 + stats_h + 18 + section_h + 8 + grid_rows * cell_h + (grid_rows - 1) * 2 * GAP + MARGIN

    canvas = Image.new("RGB", (sheet_w, sheet_h), dr.BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    layout = {"kind": "dataset_grid", "size": [sheet_w, sheet_h], "tile": [tw, th], "source_size": [width, height],
              "instances": len(records), "cells": [], "counts": {}, "coverage": {}}
    box = dr.draw_lines(draw, (MARGIN, MARGIN), header, FONT)
    layout["title"] = {"text": header[0][0], "box": list(box)}
    y = MARGIN + head_h + 14

    # table
    ty = y
    for i, row in enumerate(table):
        x = MARGIN
        if i in (1, len(table) - 1):
            draw.line((MARGIN, ty - 2, MARGIN + table_w, ty - 2), fill=dr.PANEL_EDGE)
        for k, cell in enumerate(row):
            s = str(cell)
            w = dr.text_size(s, FONT)[0]
            tx = x + (col_w[k] - 18 - w if k >= 2 else 0)
            draw.text((tx, ty), s, font=dr.font(FONT), fill=dr.INK if i else dr.MUTED)
            x += col_w[k]
        ty += lh
    layout["counts"] = {"box": [MARGIN, y, MARGIN + table_w, y + table_h], "table": table}

    # histogram
    if len(values):
        title = (f"object coverage per view: {len(values)} views of {len(cov_records)} instances · "
                 f"median {100 * np.median(values):.1f}%")
    else:
        title = "object coverage per view: no views"
    hist = dr.histogram(values, hist_size, title, "share of the image the object covers (NOCS 00 not white)")
    hx = MARGIN + table_w + 40
    canvas.paste(hist, (hx, y))
    layout["coverage"] = {"box": [hx, y, hx + hist_size[0], y + hist_size[1]], "views": int(len(values)),
                          "instances": len(cov_records),
                          "min": float(values.min()) if len(values) else None,
                          "median": float(np.median(values)) if len(values) else None,
                          "max": float(values.max()) if len(values) else None}
    y += stats_h + 18
    box = dr.draw_lines(draw, (MARGIN, y), section, FONT)
    y = box[3] + 8

    names = ("rgb", "nocs_00", "nocs_01")
    sources = GRID_SOURCES
    for k, (inst, v, imgs) in enumerate(cells):
        cx = MARGIN + (k % cols) * (cell_w + 2 * GAP)
        cy = y + (k // cols) * (cell_h + 2 * GAP)
        panels = []
        for j, (img, name) in enumerate(zip(imgs, names)):
            if img.shape[:2] != (height, width):
                raise PreviewError(f"{inst.path / frame_name(v, sources[j])}: size {img.shape[1]}x{img.shape[0]} "
                                   f"differs from the other instances' {width}x{height}")
            px = cx + j * (tw + 3)
            canvas.paste(Image.fromarray(dr.resize(img, (tw, th), name == "rgb")), (px, cy))
            draw.rectangle((px - 1, cy - 1, px + tw, cy + th), outline=dr.PANEL_EDGE)
            panels.append({"name": name, "box": [px, cy, px + tw, cy + th], "source": frame_name(v, sources[j])})
        caption = [(ellipsize(f"{inst.category} · {inst.split}", cell_w, FONT), FONT, dr.INK),
                   (ellipsize(f"view {v} · {inst.model_id}", cell_w, FONT), FONT, dr.MUTED)]
        cbox = dr.draw_lines(draw, (cx, cy + th + 4), caption, FONT)
        layout["cells"].append({"instance": inst.key, "split": inst.split, "category": inst.category,
                                "path": str(inst.path.relative_to(dataset.path)), "view": v,
                                "panels": panels, "caption": {"text": caption[0][0], "box": list(cbox)}})
    return canvas, layout
