"""How large the objects of a preset appear in its images, measured without Blender.

    python benchmarks/object_size.py                          # coco preset vs candidate distance ranges
    python benchmarks/object_size.py --distance 1.4,2.6 --distance 1.4,2.2 --jitter 0.8
    python benchmarks/object_size.py --check OUT              # projection vs the masks of a rendered OUT

Instances: the embedded default (procedural cars, chairs, airplanes; ``--limit``
per category, default 4 as in a default run, ``--seed`` 0). Views: sampled exactly
as ``generate`` samples them (``plan.stream(seed, key, "cameras")`` and
``cameras.sample_view`` with the preset's ``RenderSettings`` from
``options.render_settings``), so view i of an instance here is view i of a run
with the same settings. Only the distance range (and ``--jitter``) is replaced
per candidate; the random draws stay the same.

Each view's silhouette is rasterised with numpy: the mesh's triangles are
projected with the view's K and world_to_camera and every pixel whose centre
lies inside a projected triangle is set (the ray through the pixel centre hits
the mesh: what Cycles renders with its 0.01 px box filter). Per view:

- width share: columns spanned by the silhouette's bounding box / image width;
- area share: silhouette pixels / image pixels;
- in frame: the bounding sphere (box centre, radius diagonal / 2) lies inside
  all four image-edge planes; ``sphere out`` counts views where it does not,
  ``min margin`` is the smallest distance of the sphere to an edge plane in
  diagonals (>= 0: in frame); ``edge`` counts views whose silhouette touches
  the image border;
- in band: the fraction of views 30-45 % of the image wide, the width of the
  cars in the published ShapeNetCOCO images.

Printed: per range and category (and all together), the 10 / 50 / 90 %
quantiles of both shares over all views; per range the worst sphere margin
of ``sample_view`` over a grid of elevations, distances and the largest
look-at offsets (negative: some camera of the range can cut the sphere);
the area share of the car views that lie in the band; the in-frame limit of
the lower distance bound (0.5 / sin of the smallest half field of view).
Default: the preset and six candidate ranges, 4 instances x 20 views per
category, about 15 s on one core. ``--check OUT`` re-samples OUT's views from its dataset.json,
checks they equal the cameras in Camera.json, and compares the projected
silhouettes with the rendered masks (NOCS_00 PNG: not white = object).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shapenetcoco.geometry import cameras  # noqa: E402
from shapenetcoco.dataset import contract  # noqa: E402
from shapenetcoco.meshes import prepare  # noqa: E402
from shapenetcoco import options  # noqa: E402
from shapenetcoco.pipeline import plan  # noqa: E402
from shapenetcoco.pipeline.settings import RenderSettings  # noqa: E402
from shapenetcoco.sources import procedural, select  # noqa: E402

CANDIDATES = ("1.4,3.2", "1.4,3.0", "1.4,2.8", "1.4,2.6", "1.4,2.4", "1.4,2.2")
CATEGORIES = "cars,chairs,airplanes"
BAND = (0.30, 0.45)  # width share of the cars in the published ShapeNetCOCO images


# --------------------------------------------------------------------------
# Projection
# --------------------------------------------------------------------------

def _pow2(n: np.ndarray) -> np.ndarray:
    return (1 << np.ceil(np.log2(np.maximum(n, 1))).astype(np.int64)).astype(np.int64)


def silhouette(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, w2c: np.ndarray,
               width: int, height: int, cull: bool = True) -> np.ndarray:
    """(height, width) bool: pixels whose centre (OpenCV: integer coordinates) lies inside a
    projected triangle. Every vertex must be in front of the camera (true outside the
    bounding sphere), so projected edges are straight and the fill is exact.

    ``cull``: fill only the triangles facing the camera, which gives the same silhouette for
    closed meshes wound CCW seen from outside (every procedural part is: a ray that hits
    the mesh enters it through a front face) in half the time."""
    cam = vertices @ w2c[:3, :3].T + w2c[:3, 3]
    if not (cam[:, 2] > 0).all():
        raise ValueError("a vertex lies behind the camera")
    if cull:
        p0, p1, p2 = cam[faces[:, 0]], cam[faces[:, 1]], cam[faces[:, 2]]
        faces = faces[np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), p0) < 0]
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    tu, tv = u[faces], v[faces]                                   # (m, 3)
    area = (tu[:, 1] - tu[:, 0]) * (tv[:, 2] - tv[:, 0]) - (tv[:, 1] - tv[:, 0]) * (tu[:, 2] - tu[:, 0])
    u0 = np.clip(np.ceil(tu.min(1)), 0, width - 1).astype(np.int64)
    u1 = np.clip(np.floor(tu.max(1)), 0, width - 1).astype(np.int64)
    v0 = np.clip(np.ceil(tv.min(1)), 0, height - 1).astype(np.int64)
    v1 = np.clip(np.floor(tv.max(1)), 0, height - 1).astype(np.int64)
    keep = (np.abs(area) > 1e-12) & (u1 >= u0) & (v1 >= v0) & (tu.max(1) >= 0) & (tu.min(1) <= width - 1) \
        & (tv.max(1) >= 0) & (tv.min(1) <= height - 1)
    tu, tv, area, u0, u1, v0, v1 = (x[keep] for x in (tu, tv, area, u0, u1, v0, v1))
    sign = np.sign(area)
    mask = np.zeros(height * width, dtype=bool)
    bw, bh = _pow2(u1 - u0 + 1), _pow2(v1 - v0 + 1)
    for sx, sy in set(zip(bw.tolist(), bh.tolist())):
        sel = np.flatnonzero((bw == sx) & (bh == sy))
        ox = np.tile(np.arange(sx), sy)[None, :]
        oy = np.repeat(np.arange(sy), sx)[None, :]
        step = max(1, (1 << 20) // (sx * sy))
        for start in range(0, len(sel), step):
            i = sel[start:start + step]
            px, py = u0[i, None] + ox, v0[i, None] + oy
            inside = (px <= u1[i, None]) & (py <= v1[i, None])
            s = sign[i, None]
            for a, b in ((0, 1), (1, 2), (2, 0)):
                ua, va, ub, vb = tu[i, a, None], tv[i, a, None], tu[i, b, None], tv[i, b, None]
                inside &= s * ((ub - ua) * (py - va) - (vb - va) * (px - ua)) >= -1e-9
            mask[(py * width + px)[inside]] = True
    return mask.reshape(height, width)


def sphere_margin(intr: cameras.Intrinsics, w2c: np.ndarray, centre: np.ndarray, radius: float) -> float:
    """Smallest signed distance of the sphere's surface to the four image-edge planes
    (pixel borders u = -0.5, W - 0.5, v = -0.5, H - 0.5); >= 0: the sphere is in frame."""
    c = w2c[:3, :3] @ centre + w2c[:3, 3]
    tl, tr = (-0.5 - intr.cx) / intr.fx, (intr.width - 0.5 - intr.cx) / intr.fx
    tt, tb = (-0.5 - intr.cy) / intr.fy, (intr.height - 0.5 - intr.cy) / intr.fy
    normals = np.array([[1.0, 0.0, -tl], [-1.0, 0.0, tr], [0.0, 1.0, -tt], [0.0, -1.0, tb]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return float((normals @ c).min() - radius)


def measures(mask: np.ndarray) -> tuple[float, float, bool]:
    """(width share, area share, touches the border) of a silhouette."""
    w = mask.shape[1]
    cols = np.flatnonzero(mask.any(0))
    if len(cols) == 0:
        return 0.0, 0.0, False
    edge = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
    return (cols[-1] - cols[0] + 1) / w, float(mask.mean()), edge


# --------------------------------------------------------------------------
# Sampling as generate does
# --------------------------------------------------------------------------

def instances(limit: int, seed: int, categories: str = CATEGORIES) -> list[tuple]:
    """(item, vertices, faces, centre, diagonal) of the embedded default's instances."""
    items, _, _ = select.find_items(select.SourceOptions(categories=categories, limit=limit, seed=seed))
    out = []
    for item in items:
        model = procedural.generate(*item.procedural)
        centre, diagonal = prepare.nocs_transform(model.vertices, model.faces)
        out.append((item, np.asarray(model.vertices), np.asarray(model.faces), centre, diagonal))
    return out


def views_of(key: str, centre, diagonal, settings: RenderSettings) -> list[dict]:
    """The views of instance ``key`` as plan.build_job samples them (its "cameras" stream)."""
    rng = plan.stream(int(settings.seed), key, "cameras")
    return [cameras.sample_view(rng, settings.intrinsics, settings, diagonal, centre)
            for _ in range(int(settings.views))]


def measure(models, settings: RenderSettings) -> dict[str, dict]:
    """Per category: arrays of width and area shares, sphere margins and border contacts."""
    intr = settings.intrinsics
    out: dict[str, dict] = {}
    for item, verts, faces, centre, diagonal in models:
        row = out.setdefault(item.category, {"width": [], "area": [], "margin": [], "edge": 0})
        for view in views_of(item.key, centre, diagonal, settings):
            w2c = view["world_to_camera"]
            width, area, edge = measures(silhouette(verts, faces, intr.K, w2c, intr.width, intr.height))
            row["width"].append(width)
            row["area"].append(area)
            row["edge"] += edge
            row["margin"].append(sphere_margin(intr, w2c, centre, diagonal / 2) / diagonal)
    return out


def q(values, p) -> float:
    return 100.0 * float(np.percentile(values, p))


def table(args) -> None:
    base = options.render_settings("coco", views=args.views, width=args.width, height=args.height,
                                   seed=args.seed)
    if args.jitter is not None:
        base = base.replace(jitter=args.jitter)
    preset = "{:g},{:g}".format(*base.distance)
    ranges = args.distance or ([preset] + [r for r in CANDIDATES if r != preset])
    t0 = time.perf_counter()
    models = instances(args.limit, args.seed)
    print(f"coco preset: {base.width}x{base.height}, f = {base.fx:g}, jitter {base.jitter:g}, "
          f"{base.views} views x {args.limit} instances per category, seed {base.seed}; "
          f"shares in % of the image (10 / 50 / 90 % quantiles)")
    print(f"{'distance':<11} {'category':<10} {'width share':>17} {'area share':>17} {'in band':>7} "
          f"{'sphere out':>10} {'min margin':>10} {'edge':>4}")
    cars_in_band = []
    for text in ranges:
        settings = options.render_settings("coco", views=args.views, width=args.width, height=args.height,
                                           distance=text, seed=args.seed).replace(jitter=base.jitter)
        label = "{:g}-{:g}".format(*settings.distance) + ("*" if text == preset else "")
        rows = measure(models, settings)
        rows["all"] = {k: sum((r[k] for r in rows.values()), [] if k != "edge" else 0)
                       for k in ("width", "area", "margin", "edge")}
        for cat, row in rows.items():
            w, a, m = np.asarray(row["width"]), np.asarray(row["area"]), np.asarray(row["margin"])
            band = (w >= BAND[0]) & (w <= BAND[1])
            if cat == "cars":
                cars_in_band += a[band].tolist()
            print(f"{label:<11} {cat:<10} {q(w, 10):5.1f} {q(w, 50):5.1f} {q(w, 90):5.1f} "
                  f"{q(a, 10):5.1f} {q(a, 50):5.1f} {q(a, 90):5.1f} {100 * band.mean():6.0f}% "
                  f"{int((m < 0).sum()):>10d} {m.min():>10.4f} {row['edge']:>4d}")
            label = ""
        print(f"{'':<11} {'worst case (grid of elevation x distance x jitter corners): sphere margin':<77} "
              f"{worst_margin(settings):>10.4f}")
    print(f"* the preset (manifests/variants/coco.json); in band: views {100 * BAND[0]:g}-{100 * BAND[1]:g} % "
          f"of the image wide (published cars)")
    if cars_in_band:
        print(f"area share of the car views in that band (ranges above): median {q(cars_in_band, 50):.1f} %, "
              f"10-90 % {q(cars_in_band, 10):.1f}-{q(cars_in_band, 90):.1f} %")
    print(f"in-frame limit of the lower bound: {in_frame_limit(base.intrinsics):.4f} diagonals; "
          f"{time.perf_counter() - t0:.1f} s")


class _Draws:
    """Stands in for the camera stream: returns the given values in order."""

    def __init__(self, values):
        self.values = list(values)

    def uniform(self, lo=0.0, hi=1.0, size=None):
        if size is None:
            return self.values.pop(0)
        return np.array([self.values.pop(0) for _ in range(size)])


def worst_margin(settings: RenderSettings) -> float:
    """Smallest sphere margin (diagonals) of ``cameras.sample_view`` over a grid of elevations and
    distances (16 x 8, ends included) with the look-at offset at -1, 0, 1 times its room on each
    axis (the worst case is a corner: largest offset, steepest elevation)."""
    intr, worst = settings.intrinsics, math.inf
    for el in np.linspace(*settings.elevation, 16):
        for d in np.linspace(*settings.distance, 8):
            for jx in (-1.0, 0.0, 1.0):
                for jy in (-1.0, 0.0, 1.0):
                    view = cameras.sample_view(_Draws([0.0, el, d, jx, jy]), intr, settings, 1.0, np.zeros(3))
                    worst = min(worst, sphere_margin(intr, view["world_to_camera"], np.zeros(3), 0.5))
    return worst


def in_frame_limit(intr: cameras.Intrinsics) -> float:
    """Smallest distance (diagonals) at which the bounding sphere fits the image (no jitter room)."""
    return 0.5 / math.sin(min(intr.half_fov()))


# --------------------------------------------------------------------------
# Cross-check against a rendered dataset
# --------------------------------------------------------------------------

def check(out: Path) -> None:
    from PIL import Image

    record = json.loads((out / "dataset.json").read_text())
    settings = RenderSettings.from_record(record["config"])
    intr = settings.intrinsics
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines() if x.strip()]
    print(f"{out}: {len(lines)} instances, {intr.width}x{intr.height}, distance {settings.distance}")
    print(f"{'instance':<34} {'view':>4} {'pose err':>9} {'IoU':>6} {'px differ':>9} "
          f"{'area render':>11} {'area ours':>9} {'width render':>12} {'width ours':>10}")
    ious, diffs, pose_errs = [], [], []
    for line in sorted(lines, key=lambda r: (r["category"], r["model_id"])):
        if "procedural" not in line["source"]:
            raise SystemExit(f"{out}: --check needs a run of the embedded default (procedural meshes)")
        category, index, seed = line["source"]["procedural"]
        model = procedural.generate(category, index, seed)
        centre, diagonal = prepare.nocs_transform(model.vertices, model.faces)
        key = contract.record_key(line)
        folder = out / contract.instance_rel(line["split"], key)
        for i, view in enumerate(views_of(key, centre, diagonal, settings.replace(views=line["views"]))):
            cam = json.loads(contract.frame_path(folder, i, "Camera.json").read_text())
            err = float(np.abs(np.asarray(cam["world_to_camera"]) - view["world_to_camera"]).max())
            nocs = np.asarray(Image.open(contract.frame_path(folder, i, contract.NOCS_00)).convert("RGB"))
            rendered = (nocs != contract.WHITE).any(axis=2)
            ours = silhouette(model.vertices, model.faces, intr.K, view["world_to_camera"], intr.width, intr.height)
            iou = (rendered & ours).sum() / max(1, (rendered | ours).sum())
            differ = int((rendered ^ ours).sum())
            (wr, ar, _), (wo, ao, _) = measures(rendered), measures(ours)
            ious.append(iou)
            diffs.append(abs(ar - ao) / max(ar, 1e-12))
            pose_errs.append(err)
            print(f"{category + '/' + str(index):<34} {i:>4} {err:>9.1e} {iou:>6.3f} {differ:>9d} "
                  f"{100 * ar:>10.2f}% {100 * ao:>8.2f}% {100 * wr:>11.1f}% {100 * wo:>9.1f}%")
    print(f"views {len(ious)}: cameras equal to Camera.json within {max(pose_errs):.1e}; IoU median "
          f"{np.median(ious):.4f}, min {min(ious):.4f}; |area ours - render| / render median "
          f"{100 * np.median(diffs):.2f} %, max {100 * max(diffs):.2f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--distance", action="append", metavar="LO,HI",
                    help="distance range in diagonals (repeatable; default: the preset and candidates)")
    ap.add_argument("--jitter", type=float, default=None, help="look-at jitter (default: the preset's)")
    ap.add_argument("--limit", type=int, default=4, help="instances per category (default 4, as generate)")
    ap.add_argument("--views", type=int, default=None, help="views per instance (default: the preset's 20)")
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--check", type=Path, metavar="OUT", help="compare with the masks of a rendered dataset")
    args = ap.parse_args()
    if args.check is not None:
        check(args.check)
    else:
        table(args)


if __name__ == "__main__":
    main()
