"""The dataset card: ``OUT/README.md`` in the form of a Hugging Face dataset card, and the
contact sheet it shows (``OUT/contact_sheet.png``).

``generate`` and ``merge`` write both where they write the index (``out.write_index``); each
export writes its own into DEST (``layout`` = the export's format). The card holds YAML front
matter (licence, size category, task categories, configs), the counts by split and category
(instances and views), the image size and the camera, how the data was made (an equivalent
command, the seed, the versions), the sources and their licences, the object-coverage
histogram, the contact sheet and how to load the data. It is a function of dataset.json, the
manifest and the PNGs of a few instances only: no time, no path of this machine, so the same
inputs give the same bytes (a resumed run or a merge of shards writes the card one run does).
``verify`` reads the counts and the size category back (:func:`read_counts`).
"""

from __future__ import annotations

import io
import json
import os
import shlex
from pathlib import Path

import numpy as np

from . import contract

CARD = contract.CARD
SHEET = contract.CONTACT_SHEET
#: At most this many instances are read for the coverage histogram (evenly spaced in key order).
COVERAGE_INSTANCES = 64
#: At most this many instances are drawn in the contact sheet (round robin over categories).
SHEET_INSTANCES = 8
SHEET_TILE = 128  # pixels, the width of one panel
SHEET_PANELS = (("RGB", contract.COLOR_00), ("NOCS 00", contract.NOCS_00), ("X-NOCS 01", contract.NOCS_01),
                ("peeled colour", contract.COLOR_01))
BINS = 20  # coverage histogram: 5 % per bin
#: Hugging Face's size categories, by the number of rows (views).
SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
                   (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M"), (1_000_000_000, "100M<n<1B"))
TASKS = ("image-to-3d", "depth-estimation", "image-segmentation")
TAGS = ("nocs", "x-nocs", "multi-view", "3d", "synthetic", "blender", "shapenetcoco")
#: Where each layout's data lives, by split: the configs of the front matter.
DATA_FILES = {"out": "{split}/*/*/frame_*_Color_00.png", "xnocs": "{split}/*/*/frame_*_Color_00.png",
              "webdataset": "{split}-*.tar", "parquet": "{split}-*.parquet"}
CITATION = """@inproceedings{sridhar2019multiview,
  title     = {Multiview Aggregation for Learning Category-Specific Shape Reconstruction},
  author    = {Sridhar, Srinath and Rempe, Davis and Valentin, Julien and Bouaziz, Sofien and Guibas, Leonidas J.},
  booktitle = {Advances in Neural Information Processing Systems (NeurIPS)},
  year      = {2019}
}"""


def size_category(views: int) -> str:
    for limit, name in SIZE_CATEGORIES:
        if views < limit:
            return name
    return "n>1B"


def counts(records: list[dict]) -> dict[tuple[str, str, str], list[int]]:
    """``{(split, category, synset): [instances, views]}`` of the records."""
    table: dict[tuple[str, str, str], list[int]] = {}
    for r in records:
        row = table.setdefault((r["split"], str(r.get("category") or r["synset"]), r["synset"]), [0, 0])
        row[0] += 1
        row[1] += int(r["views"])
    return dict(sorted(table.items(), key=lambda kv: (contract.SPLITS.index(kv[0][0]), kv[0][1])))


def counts_table(records: list[dict]) -> list[str]:
    rows = ["| split | category | synset | instances | views |", "|---|---|---|---:|---:|"]
    for (split, category, synset), (n, v) in counts(records).items():
        rows.append(f"| {split} | {category} | {synset} | {n} | {v} |")
    rows.append(f"| all | | | {len(records)} | {sum(int(r['views']) for r in records)} |")
    return rows


def read_counts(text: str) -> tuple[dict[tuple[str, str, str], list[int]], list[int] | None, str | None]:
    """What a card says: its counts rows, its ``all`` row and its size category (as
    :func:`counts_table` and the front matter write them)."""
    rows, total, size = {}, None, None
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.strip() == "size_categories:" and i + 1 < len(lines):
            size = lines[i + 1].strip().lstrip("- ").strip()
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if len(cells) == 5 and cells[3].isdigit() and cells[4].isdigit():
            if cells[0] == "all":
                total = [int(cells[3]), int(cells[4])]
            elif cells[0] in contract.SPLITS:
                rows[(cells[0], cells[1], cells[2])] = [int(cells[3]), int(cells[4])]
    return rows, total, size


# ---------------------------------------------------------------- sources and licences

def _mesh_sources(config: dict) -> tuple[str, str]:
    """(what the meshes are and their licence, the licence's class: cc0 / other / unknown)."""
    kind = (config.get("source") or {}).get("kind")
    if kind == "procedural":
        return ("procedural meshes and textures made by shapenetcoco's embedded default from the seed: no "
                "third-party content", "cc0")
    if kind == "shapenet":
        return ("ShapeNetCore models, under ShapeNet's terms of use (non-commercial research and education; "
                "https://shapenet.org/terms): the renders may be shared only as those terms allow", "shapenet")
    if kind == "bop":
        name = (config.get("source") or {}).get("dataset") or "the BOP dataset"
        return (f"the object models of {name} (BOP): under that dataset's licence; state it here", "unknown")
    return ("the user's own meshes (--meshes): their licence is the user's to state here", "unknown")


def _one_background(spec: dict) -> tuple[str, str]:
    kind, root = spec.get("kind"), str(spec.get("root") or "")
    if kind == "white":
        return "a white background: no photographs", "none"
    if kind == "panoramas":
        if root.startswith("bpy:"):
            return ("the HDR panoramas that ship with Blender (studiolights/world, CC0)", "cc0")
        return "HDR panoramas of a folder of the user's: their licence is the user's to state here", "unknown"
    if root == "skimage:data":
        return "the sample photographs that ship with scikit-image (CC0 or public domain)", "cc0"
    if spec.get("coco_annotations"):
        return ("COCO photographs (Flickr images under the licences that the COCO annotation file lists for "
                "each image, and COCO's terms of use: https://cocodataset.org/#termsofuse)", "other")
    licences = spec.get("licences")
    if isinstance(licences, dict) and licences:
        listed = ", ".join(f"{name}: {n}" for name, n in sorted(licences.items()))
        free = set(licences) <= {"CC0-1.0", "CC0", "public-domain"}
        return (f"photographs of a folder with a LICENSES.json (photos per licence: {listed})",
                "cc0" if free else "other")
    return "photographs of a folder of the user's: their licence is the user's to state here", "unknown"


def sources(config: dict) -> tuple[list[str], str]:
    """(lines on the sources and licences, the front matter's licence: cc0-1.0 or other)."""
    meshes, mesh_kind = _mesh_sources(config)
    background = config.get("background") or {"kind": "white"}
    specs = background.get("per_category", {"": background})
    found = [(name, *_one_background(spec)) for name, spec in sorted(specs.items())]
    lines = [f"- Meshes: {meshes}."]
    for name, text, _ in found:
        lines.append(f"- Backgrounds{f' ({name})' if name else ''}: {text}.")
    kinds = {mesh_kind} | {kind for _, _, kind in found}
    free = kinds <= {"cc0", "none"}
    lines.append("- The renders, maps and records themselves are made by shapenetcoco (MIT licence) from these "
                 "inputs; " + ("every input is CC0, public domain or made by the tool, so the card says cc0-1.0."
                               if free else "the licence above is `other`: the inputs' terms apply."))
    return lines, "cc0-1.0" if free else "other"


# ---------------------------------------------------------------- the command

def _pair(value) -> str:
    if isinstance(value, (list, tuple)):
        lo, hi = value
        return f"{lo:g}" if lo == hi else f"{lo:g},{hi:g}"
    return f"{value:g}"


def samples_text(cfg: dict) -> str:
    """"14 samples", or "14 samples (12 where the panorama lights the view)"."""
    text = f"{cfg.get('samples')} samples"
    if cfg.get("environment_samples"):
        text += f" ({cfg['environment_samples']} where the panorama lights the view)"
    return text


def command(meta: dict, records: list[dict]) -> str:
    """An equivalent ``shapenetcoco generate`` command, paths as placeholders."""
    cfg = meta.get("config") or {}
    source = cfg.get("source") or {}
    kind = source.get("kind")
    names = sorted({str(r.get("category") or r["synset"]) for r in records})
    parts = ["shapenetcoco generate OUT"]
    if kind == "procedural":
        limit = max([r["source"]["procedural"][1] + 1 for r in records
                     if isinstance(r.get("source"), dict) and "procedural" in r["source"]] or [0])
        parts += [f"--categories {shlex.quote(','.join(names))}"] + ([f"--limit {limit}"] if limit else [])
    elif kind == "shapenet":
        parts += ["--shapenet SHAPENET_DIR", f"--categories {shlex.quote(','.join(names))}"]
    elif kind == "meshes":
        parts += ["--meshes MESH_DIR", f"--category {shlex.quote(names[0]) if names else 'NAME'}",
                  f"--up {source.get('up', 'y')}",
                  f"--front {source.get('front', '-z')}"]
    elif kind == "bop":
        parts += ["--bop BOP_DIR"] + (["--per-object"] if len(names) > 1 else [])
    parts += [f"--variant {meta.get('variant', cfg.get('variant'))}", f"--quality {cfg.get('quality', 'default')}",
              f"--views {cfg.get('views')}", f"--width {cfg.get('width')}", f"--height {cfg.get('height')}"]
    if cfg.get("fx") == cfg.get("fy") and cfg.get("fx") is not None:
        parts.append(f"--focal {cfg['fx']!r}")
    if cfg.get("cx") is not None:
        parts += [f"--cx {cfg['cx']!r}", f"--cy {cfg['cy']!r}"]
    if not cfg.get("environment_samples"):  # --samples sets every view's, the preset's panorama-lit ones too
        parts.append(f"--samples {cfg.get('samples')}")
    parts.append(f"--denoise {cfg.get('denoise')}")
    for option in ("distance", "elevation", "azimuth"):
        if cfg.get(option) is not None:
            parts.append(f"--{option} {_pair(cfg[option])}")
    parts.append(f"--layers {cfg.get('layers', 1)}")
    if cfg.get("half"):
        parts.append("--half")
    parts += [f"--engine {cfg.get('engine', 'cycles')}", f"--lighting {cfg.get('lighting', 'auto')}"]
    if cfg.get("peel_colour", "albedo") != "albedo":  # recorded only where it is not the default
        parts.append(f"--peel-colour {cfg['peel_colour']}")
    background = cfg.get("background") or {}
    bkind, root = background.get("kind", "per-category"), str(background.get("root") or "")
    if bkind in ("white", "panoramas") and (bkind == "white" or root.startswith("bpy:")):
        parts.append(f"--backgrounds {bkind}")
    elif root == "skimage:data":
        parts.append("--backgrounds skimage")
    else:
        parts.append("--backgrounds BACKGROUND_DIR")
        if background.get("coco_annotations") or "per_category" in background:
            parts.append("--coco-annotations COCO_ANNOTATIONS")
    split = cfg.get("split") or {}
    if "fractions" in split:
        parts.append("--split " + ",".join(f"{f:g}" for f in split["fractions"]))
    else:
        parts.append("--split-file SPLIT_FILE")
    parts.append(f"--seed {meta.get('seed', cfg.get('seed'))}")
    return " \\\n    ".join(parts)


# ---------------------------------------------------------------- coverage and the contact sheet

def _png(path: Path) -> np.ndarray | None:
    """(H, W, 3) uint8 of a PNG of the dataset, or None when it is not a readable regular file
    (a record made by hand; verify judges the files)."""
    from PIL import Image

    try:
        if not path.is_file() or path.is_symlink():
            return None
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except Exception:  # PIL's many decode errors, OSError
        return None


def _folder(out: Path, record: dict) -> Path:
    return contract.inside(out, str(contract.instance_rel(record["split"], contract.record_key(record))))


def spaced(records: list[dict], n: int) -> list[dict]:
    """At most ``n`` records evenly spaced over ``records`` (sorted by key)."""
    if len(records) <= n:
        return list(records)
    return [records[i * len(records) // n] for i in range(n)]


def coverage(out: Path, records: list[dict]) -> tuple[np.ndarray, int]:
    """The share of the image the object covers (NOXRayTL_00 not white) in every view of at most
    :data:`COVERAGE_INSTANCES` instances; ``(values, instances read)``."""
    chosen = spaced(records, COVERAGE_INSTANCES)
    values = []
    for r in chosen:
        for v in range(int(r["views"])):
            nocs = _png(contract.frame_path(_folder(out, r), v, contract.NOCS_00))
            if nocs is not None:
                values.append(float((nocs != contract.WHITE).any(axis=-1).mean()))
    return np.asarray(values, dtype=np.float64), len(chosen)


def histogram(values: np.ndarray, instances: int) -> list[str]:
    if not len(values):
        return ["No views yet."]
    bins = np.minimum((values * BINS).astype(np.int64), BINS - 1)
    hist = np.bincount(bins, minlength=BINS)
    last = int(np.nonzero(hist)[0].max())
    lines = [f"The share of the image the object covers (NOXRayTL_00 not white), per view: {len(values)} views "
             f"of {instances} instances (evenly spaced in key order); median {100 * np.median(values):.1f} %, "
             f"min {100 * values.min():.1f} %, max {100 * values.max():.1f} %.", "",
             "| coverage | views | |", "|---|---:|---|"]
    for b in range(last + 1):
        bar = "█" * int(round(30 * hist[b] / hist.max()))
        lines.append(f"| {100 * b // BINS}-{100 * (b + 1) // BINS} % | {hist[b]} | {bar} |")
    return lines


def sheet_records(records: list[dict]) -> list[dict]:
    """The instances of the contact sheet: round robin over the categories, each category's
    instances evenly spaced in key order."""
    by_category: dict[str, list[dict]] = {}
    for r in records:
        by_category.setdefault(str(r.get("category") or r["synset"]), []).append(r)
    per = {c: spaced(rs, SHEET_INSTANCES) for c, rs in sorted(by_category.items())}
    chosen = []
    for k in range(SHEET_INSTANCES):
        chosen += [rs[k] for rs in per.values() if k < len(rs)]
    return chosen[:SHEET_INSTANCES]


def contact_sheet(out: Path, records: list[dict]) -> tuple[bytes | None, list[dict]]:
    """``(PNG, the records drawn)``: one row per :func:`sheet_records` instance whose PNGs can be
    read, its view 0 as RGB | NOCS 00 | X-NOCS 01 | peeled colour (nearest-neighbour thumbnails,
    no text); ``(None, [])`` when there is none."""
    from PIL import Image

    rows, drawn = [], []
    for r in sheet_records(records):
        folder = _folder(out, r)
        panels = [_png(contract.frame_path(folder, 0, file)) for _, file in SHEET_PANELS]
        if any(p is None or p.shape != panels[0].shape for p in panels):
            continue
        h, w = panels[0].shape[:2]
        th = max(1, round(SHEET_TILE * h / w))
        ys = np.minimum(((np.arange(th) + 0.5) * h / th).astype(np.int64), h - 1)
        xs = np.minimum(((np.arange(SHEET_TILE) + 0.5) * w / SHEET_TILE).astype(np.int64), w - 1)
        gap = np.full((th, 2, 3), 255, np.uint8)
        row = [p[ys][:, xs] for p in panels]
        rows.append(np.concatenate([x for p in row for x in (p, gap)][:-1], axis=1))
        drawn.append(r)
    if not rows:
        return None, []
    width = max(r.shape[1] for r in rows)
    blocks = []
    for r in rows:
        blocks += [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255),
                   np.full((2, width, 3), 255, np.uint8)]
    image = np.concatenate(blocks[:-1], axis=0)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", optimize=False, compress_level=9)
    return buffer.getvalue(), drawn


# ---------------------------------------------------------------- the card

def front_matter(meta: dict, records: list[dict], licence: str, layout: str) -> list[str]:
    views = sum(int(r["views"]) for r in records)
    lines = ["---", f"license: {licence}"]
    if licence == "other":
        lines.append("license_name: inputs-terms")
    lines += [f"pretty_name: {json.dumps(title(meta, records))}", "size_categories:", f"- {size_category(views)}",
              "task_categories:", *(f"- {t}" for t in TASKS), "tags:", *(f"- {t}" for t in TAGS)]
    present = [s for s in contract.SPLITS if any(r["split"] == s and int(r["views"]) for r in records)]
    if present:
        lines += ["configs:", "- config_name: default", "  data_files:"]
        for split in present:
            lines += [f"  - split: {split}", f"    path: {json.dumps(DATA_FILES[layout].format(split=split))}"]
    return lines + ["---"]


def title(meta: dict, records: list[dict]) -> str:
    variant = meta.get("variant") or (meta.get("config") or {}).get("variant")
    name = {"coco": "ShapeNetCOCO", "plain": "ShapeNetPlain"}.get(variant, "NOCS")
    kind = ((meta.get("config") or {}).get("source") or {}).get("kind")
    what = {"procedural": "procedural objects", "shapenet": "ShapeNetCore"}.get(kind, "own objects")
    return f"{name}-style NOCS / X-NOCS renders of {what}"


CARD_MEANINGS = {contract.LAYERS.suffix: "float maps: the layers below (lossless)",
                 contract.POSE.suffix: 'exactly {"position": {x, y, z}, "rotation": {w, x, y, z}}, the original '
                                       "X-NOCS authors' convention",
                 contract.CAMERA.suffix: "the full camera and view record: K, width, height, world_to_camera, "
                                         "camera_to_world, nocs, the sampled pose, background, lighting, warnings"}


def _maps_lines() -> list[str]:
    lines = ["| file | what it holds |", "|---|---|"]
    lines += [f"| `frame_XXXXXXXX_{f.suffix}` | {CARD_MEANINGS.get(f.suffix, f.meaning)} |" for f in contract.VIEW_FILES]
    lines += ["", "| Layers.exr layer | channels | what it holds |", "|---|---|---|"]
    lines += [f"| `{layer.name}` | {', '.join(layer.channels)} | {layer.meaning} |" for layer in contract.EXR_LAYERS]
    return lines


def camera_lines(meta: dict) -> list[str]:
    cfg, intr = meta.get("config") or {}, meta.get("intrinsics") or {}
    lines = [f"Every view is {intr.get('width')} x {intr.get('height')} pixels, a pinhole camera with fx "
             f"{intr.get('fx')!r}, fy {intr.get('fy')!r}, cx {intr.get('cx')!r}, cy {intr.get('cy')!r} pixels "
             "(OpenCV: pixel centres at integers, x right, y down, z forward); `K` and the pose of each view are "
             "in its `Camera.json` (`world_to_camera`, world = the model file's frame), and `CameraPose.json` "
             "holds the pose in the original X-NOCS authors' convention."]
    ranges = [f"{name} {_pair(cfg[key])}{unit}" for key, name, unit in
              (("distance", "distance", " bounding-box diagonals"), ("elevation", "elevation", " degrees"),
               ("azimuth", "azimuth", " degrees")) if cfg.get(key) is not None]
    if ranges:
        lines += ["", f"Cameras are drawn uniformly in these ranges (a single value: fixed): {'; '.join(ranges)}; "
                      "the camera looks at the bounding-box centre."]
    return lines


def loading_lines(layout: str) -> list[str]:
    reading = ["```python", "import shapenetcoco", "ds = shapenetcoco.open_dataset(\"OUT\")     # this folder",
               "v = ds.instances(split=\"train\")[0].view(0)", "v[\"rgb\"], v[\"nocs_00\"], v[\"mask_00\"], v.K, "
               "v.world_to_camera", "", "from shapenetcoco.torch import ViewDataset, MultiViewDataset, collate_views",
               "views = ViewDataset(\"OUT\", \"train\", maps=(\"rgb\", \"nocs_00\", \"mask_00\"), size=(160, 120))",
               "```", "", "Shards for training or the Hub: `shapenetcoco export OUT DEST --format webdataset` "
               "(or `parquet`, `xnocs`)."]
    if layout == "parquet":
        return ["```python", "import datasets", "ds = datasets.load_dataset(\"parquet\", data_dir=\"DEST\")  "
                "# or the Hub repository holding DEST", "row = ds[\"train\"].with_format(\"numpy\")[0]   "
                "# rgb (an image), nocs_00 (H, W, 3), K (3, 3), ...", "", "import pyarrow.parquet as pq",
                "table = pq.read_table(\"DEST/train-00000-of-00001.parquet\", columns=[\"key\", \"nocs_00\"])",
                "```"]
    if layout == "webdataset":
        return ["```python", "import webdataset as wds",
                "ds = wds.WebDataset(\"DEST/train-{000000..000009}.tar\").decode()   # the shards of export.json",
                "sample = next(iter(ds))   # rgb.png (H, W, 3) float, nocs_00.npy (H, W, 3), camera.json, meta.json",
                "```"]
    if layout == "xnocs":
        return ["The original X-NOCS layout without Layers.exr and Camera.json: the authors' loaders read it as "
                "they read their published data (8-bit PNGs and CameraPose.json)."]
    return reading


def render(meta: dict, records: list[dict], *, layout: str = "out", coverage_values=None,
           coverage_instances: int = 0, sheet_rows: list[dict] | None = None, extra: list[str] | None = None) -> str:
    """The card's text (see the module); ``extra`` lines go after the contents (an export's files)."""
    records = sorted(records, key=lambda r: (r["synset"], r["model_id"]))
    cfg = meta.get("config") or {}
    source_lines, licence = sources(cfg)
    generator = meta.get("generator") or {}
    lines = front_matter(meta, records, licence, layout)
    lines += ["", f"# {title(meta, records)}", "",
              "Multi-view renders with Normalized Object Coordinate Space maps: per view the RGB image, the NOCS "
              "map of the first surface each pixel's ray meets, the X-NOCS map of the last one, the peeled colour, "
              "masks, depths, hit counts and the camera, as in \"Multiview Aggregation for Learning "
              "Category-Specific Shape Reconstruction\" (X-NOCS, NeurIPS 2019). Made with "
              f"shapenetcoco {generator.get('version', '?')}, data format "
              f"`{meta.get('format', contract.FORMAT)}`.", "", "## Contents", "", *counts_table(records), ""]
    where = ("Files of each view (`<split>/<synset>/<model_id>/`):" if layout in ("out", "xnocs") else
             "The maps and records of each sample come from these files of each view of the dataset (the "
             "names are the same):")
    lines += [*(extra or []), where, "", *_maps_lines(), ""]
    if (meta.get("config") or {}).get("peel_colour", "albedo") == "shaded":
        lines += ["In this dataset `Color_01` and `peel_01` hold the last hit's shaded colour (`--peel-colour "
                  "shaded`): Cycles' render of the last-hit surface under the view's lights and world, the "
                  "surfaces in front of it transparent, in place of the albedo.", ""]
    lines += ["## Camera", "", *camera_lines(meta), ""]
    versions = meta.get("versions") or {}
    completion = meta.get("completion") or {}
    lines += ["## How it was made", "", "An equivalent command (paths as placeholders; dataset.json holds every "
              "setting):", "", "```bash", command(meta, records), "```", "",
              f"Seed {meta.get('seed')}, variant {meta.get('variant')}, {samples_text(cfg)} per pixel. "
              f"Completion: {completion.get('state', 'unknown')} ({completion.get('made', '?')} of "
              f"{completion.get('planned', '?')} planned instances made).", "",
              "| package | version |", "|---|---|",
              *(f"| {k} | {v} |" for k, v in sorted(versions.items()) if not isinstance(v, (dict, list))), ""]
    lines += ["## Sources and licences", "", *source_lines, ""]
    if coverage_values is not None:
        lines += ["## Object coverage", "", *histogram(coverage_values, coverage_instances), ""]
    chosen = sheet_rows or []
    if chosen:
        lines += ["## Contact sheet", "", f"![View 0 of {len(chosen)} instances: "
                  f"{' | '.join(name for name, _ in SHEET_PANELS)}]({SHEET})", "",
                  f"Rows, top to bottom (view 0; {' | '.join(name for name, _ in SHEET_PANELS)}):", "",
                  "| row | instance | category | split |", "|---:|---|---|---|",
                  *(f"| {i + 1} | `{contract.record_key(r)}` | {r.get('category')} | {r['split']} |"
                    for i, r in enumerate(chosen)), ""]
    lines += ["## Loading", "", *loading_lines(layout), "", "## Citation", "", "```bibtex", CITATION, "```", ""]
    return "\n".join(lines)


def build(out: Path, records: list[dict], meta: dict, layout: str = "out", extra=None) -> tuple[str, bytes | None]:
    """``(card text, contact sheet PNG or None)`` of the dataset ``out`` for ``layout``."""
    records = sorted(records, key=lambda r: (r["synset"], r["model_id"]))
    values, read = coverage(out, records)
    sheet, drawn = contact_sheet(out, records)
    return (render(meta, records, layout=layout, coverage_values=values, coverage_instances=read,
                   sheet_rows=drawn, extra=extra), sheet)


def write_card(out: Path, records: list[dict], meta: dict) -> None:
    """``OUT/README.md`` and ``OUT/contact_sheet.png``, each staged and renamed (OSError when the
    disk fills: nothing half-written is left); unchanged files are not rewritten."""
    text, sheet = build(Path(out), records, meta)
    for name, data in ((SHEET, sheet), (CARD, text.encode("utf-8"))):
        path = Path(out) / name
        if data is None:
            path.unlink(missing_ok=True)
            continue
        if path.is_file() and not path.is_symlink() and path.read_bytes() == data:
            continue
        tmp = path.with_name(f".{name}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
