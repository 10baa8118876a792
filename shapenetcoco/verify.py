"""``shapenetcoco verify OUT``: prove that a dataset is intact and geometrically right.

Checks (README "Verify" gives each tolerance and the measurement behind it):

- structure: dataset.json, manifest, splits and folders agree; every file of
  the contract is present, decodes, and matches its sha256 and size; splits are
  disjoint and cover every instance; no stray files or unlisted folders;
- content: image sizes; NOCS in [0, 1]; masks, NOCS, depth and hit counts
  agree with each other; depth_01 >= depth_00; the 8-bit PNGs equal the EXR
  maps quantised; Color_00 is the background away from the object (white, or
  the recorded photo when its source is at hand); no NaN or Inf;
- cameras: K equals dataset.json's; world_to_camera is rigid and the inverse
  of camera_to_world; "position"/"rotation" agree with it (README "Cameras");
- geometry: every pixel's NOCS point, mapped to the world, projects back onto
  that pixel at the recorded depth; points of one view that another view sees
  unoccluded agree with its depth; the DLT of the NOCS correspondences
  recovers the camera; the union of all views' points matches the mesh
  surface (Chamfer x100).

Exit code 0: everything holds; 1: something failed; 2: bad usage.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import click
import numpy as np

from . import cameras, geometry
from .io import manifest as mf
from .io.exr import ExrError, read_channels
from .splits import SPLITS

CONTRACT = ("Color_00.png", "Color_01.png", "NOXRayTL_00.png", "NOXRayTL_01.png", "Layers.exr",
            "CameraPose.json")
EXR_CHANNELS = ("nocs_00.R", "nocs_00.G", "nocs_00.B", "nocs_01.R", "nocs_01.G", "nocs_01.B",
                "mask_00.Y", "mask_01.Y", "depth_00.Z", "depth_01.Z", "peel_01.R", "peel_01.G",
                "peel_01.B", "hits.Y")


@dataclass(frozen=True)
class Tolerances:
    """Limits of the checks (README "Verify": each comes from measurements on clean data)."""

    nocs_range: float = 1e-4          # NOCS outside [0, 1] by more than this fails
    png_levels: int = 1               # 8-bit PNG vs round(255 * EXR), in levels
    reprojection_px_p99: float = 0.25  # NOCS point projected back onto its own pixel
    reprojection_px_max: float = 1.0
    depth_rel_p99: float = 1e-3       # |z - depth| / diagonal
    cross_view_fraction: float = 0.15  # points another view should see but does not agree with
    cross_view_depth: float = 0.01    # ... by more than this fraction of the diagonal
    cross_view_smooth: float = 0.05   # judged only where the 5x5 depth range is below this (diagonals)
    dlt_rms_px: float = 0.5           # DLT reprojection RMS
    chamfer_x100: float = 0.3         # union of the views' points vs the mesh surface


@dataclass
class Problem:
    path: str       # file or folder, relative to OUT
    check: str      # structure | content | camera | geometry
    message: str


@dataclass
class InstanceResult:
    key: str
    problems: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


class Report:
    def __init__(self):
        self.problems: list[Problem] = []
        self.instances: list[InstanceResult] = []
        self.in_progress: str | None = None

    def add(self, path, check, message):
        self.problems.append(Problem(str(path), check, message))

    @property
    def ok(self) -> bool:
        return not self.problems and not any(r.problems for r in self.instances)

    def all_problems(self) -> list[Problem]:
        return self.problems + [p for r in self.instances for p in r.problems]

    def to_json(self) -> dict:
        return {"ok": self.ok, "in_progress": self.in_progress,
                "problems": [asdict(p) for p in self.all_problems()],
                "instances": {r.key: {"ok": not r.problems, **r.stats} for r in self.instances}}


# --------------------------------------------------------------------------- structure


def read_dataset(out: Path, report: Report) -> tuple[dict | None, list[dict]]:
    """dataset.json and the manifest records (problems recorded, never raised)."""
    meta = None
    try:
        meta = json.loads((out / "dataset.json").read_text())
        if meta.get("format") != "shapenetcoco-v1":
            report.add("dataset.json", "structure", f"unknown format {meta.get('format')!r}")
    except FileNotFoundError:
        report.add("dataset.json", "structure", "missing")
    except (OSError, json.JSONDecodeError) as exc:
        report.add("dataset.json", "structure", f"does not parse: {exc}")
    records, seen = [], {}
    path = out / "manifest.jsonl"
    if not path.exists():
        report.add("manifest.jsonl", "structure", "missing")
        return meta, records
    for n, raw in enumerate(path.read_bytes().split(b"\n"), 1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw)
            key = f"{record['synset']}/{record['model_id']}"
            record["split"], record["files"], record["views"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            report.add(f"manifest.jsonl:{n}", "structure", f"unreadable line ({exc})")
            continue
        if key in seen:
            report.add(f"manifest.jsonl:{n}", "structure", f"{key} listed twice (first on line {seen[key]})")
            continue
        seen[key] = n
        records.append(record)
    return meta, records


def check_structure(out: Path, meta: dict | None, records: list[dict], report: Report) -> None:
    listed = {f"{r['synset']}/{r['model_id']}": r for r in records}
    members: dict[str, list[str]] = {}
    for split in SPLITS:
        path = out / "splits" / f"{split}.txt"
        if not path.exists():
            report.add(f"splits/{split}.txt", "structure", "missing")
            continue
        for line in path.read_text().split():
            members.setdefault(line, []).append(split)
    for key, splits in members.items():
        if len(splits) > 1:
            report.add("splits/", "structure", f"{key} is in more than one split: {', '.join(splits)}")
        if key not in listed:
            report.add(f"splits/{splits[0]}.txt", "structure", f"{key} is not in the manifest")
    for key, record in listed.items():
        if key not in members:
            report.add("splits/", "structure", f"{key} is in no split file")
        elif record["split"] not in members[key]:
            report.add(f"splits/{members[key][0]}.txt", "structure",
                       f"{key} is in split {members[key][0]} but the manifest says {record['split']}")
    for split in SPLITS:
        for folder in sorted((out / split).glob("*/*")):
            key = f"{folder.parent.name}/{folder.name}"
            if key not in listed or listed[key]["split"] != split:
                report.add(folder.relative_to(out), "structure",
                           "instance folder without a manifest line (half-written or stray): remove it "
                           "or re-run generate to finish it")
    if meta is not None and meta.get("counts", {}).get("instances") not in (None, len(records)):
        report.add("dataset.json", "structure",
                   f"counts.instances is {meta['counts']['instances']} but the manifest lists {len(records)}")


def generation_in_progress(out: Path) -> str | None:
    """The holder of OUT/.lock when a generate run is writing OUT, else None."""
    lock = out / ".lock"
    if not lock.exists():
        return None
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            return f.read().strip() or "another process"
        fcntl.flock(f, fcntl.LOCK_UN)
    return None


# --------------------------------------------------------------------------- one instance


def load_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        return np.asarray(im.convert("RGB"))


def check_instance(out: Path, record: dict, meta: dict, quick: bool, tol: Tolerances,
                   mesh_root: str | None) -> InstanceResult:
    key = f"{record['synset']}/{record['model_id']}"
    result = InstanceResult(key)
    folder = out / record["split"] / record["synset"] / record["model_id"]
    rel = Path(record["split"]) / record["synset"] / record["model_id"]

    def problem(path, check, message):
        result.problems.append(Problem(str(path), check, message))

    if not folder.is_dir():
        problem(rel, "structure", "instance folder listed in the manifest is missing")
        return result
    expected = {f"frame_{i:08d}_{t}" for i in range(record["views"]) for t in CONTRACT}
    present = {p.name for p in folder.iterdir()}
    for name in sorted(expected - present):
        problem(rel / name, "structure", "missing file")
    for name in sorted(present - expected):
        problem(rel / name, "structure", "stray file (not part of the data contract)")
    for relpath, info in sorted(record["files"].items()):
        path = out / relpath
        if not path.exists():
            if Path(relpath).name not in expected:
                problem(relpath, "structure", "missing file")
            continue
        size = path.stat().st_size
        if size != info["bytes"]:
            problem(relpath, "structure", f"size {size} bytes, manifest says {info['bytes']} (truncated or changed)")
        elif mf.sha256_file(path) != info["sha256"]:
            problem(relpath, "structure", "sha256 differs from the manifest (file changed)")
    intr = meta.get("intrinsics", {}) if meta else {}
    views = []
    for index in range(record["views"]):
        view = check_view(out, folder, rel, index, record, intr, tol, problem)
        if view is not None:
            views.append(view)
    if quick or not views:
        return result
    check_geometry(views, rel, tol, problem, result.stats)
    check_against_mesh(out, record, views, rel, tol, problem, result.stats, mesh_root)
    return result


def check_view(out, folder, rel, index, record, intr, tol: Tolerances, problem) -> dict | None:
    """Content and camera checks of one view; returns its maps for the geometry checks."""
    stem = f"frame_{index:08d}_"
    paths = {t: folder / f"{stem}{t}" for t in CONTRACT}
    if not all(p.exists() for p in paths.values()):
        return None
    try:
        ch = read_channels(paths["Layers.exr"])
    except ExrError as exc:
        problem(rel / paths["Layers.exr"].name, "content", f"does not decode ({exc.__cause__ or exc})")
        return None
    missing = [c for c in EXR_CHANNELS if c not in ch]
    if missing:
        problem(rel / paths["Layers.exr"].name, "content", f"missing channels {', '.join(missing)} (truncated, or not a shapenetcoco EXR)")
        return None
    pngs = {}
    for name in ("Color_00.png", "Color_01.png", "NOXRayTL_00.png", "NOXRayTL_01.png"):
        try:
            pngs[name] = load_png(paths[name])
        except Exception as exc:
            problem(rel / paths[name].name, "content", f"does not decode ({type(exc).__name__}: {exc})")
    try:
        pose = json.loads(paths["CameraPose.json"].read_text())
        K = np.array(pose["K"], dtype=np.float64)
        w2c = np.array(pose["world_to_camera"], dtype=np.float64)
        c2w = np.array(pose["camera_to_world"], dtype=np.float64)
        centre, diag = np.array(pose["nocs"]["centre"], dtype=np.float64), float(pose["nocs"]["diagonal"])
    except Exception as exc:
        problem(rel / paths["CameraPose.json"].name, "camera", f"unreadable camera ({type(exc).__name__}: {exc})")
        return None
    exr_name = rel / paths["Layers.exr"].name
    H, W = ch["mask_00.Y"].shape
    if intr and (W, H) != (intr.get("width"), intr.get("height")):
        problem(exr_name, "content", f"maps are {W}x{H}, dataset.json says {intr.get('width')}x{intr.get('height')}")
    for name, img in pngs.items():
        if img.shape[:2] != (H, W):
            problem(rel / f"{stem}{name}", "content", f"image is {img.shape[1]}x{img.shape[0]}, maps are {W}x{H}")
            return None
    for name, array in ch.items():
        if not np.isfinite(array).all():
            problem(exr_name, "content", f"channel {name} holds NaN or Inf")
            return None
    mask = ch["mask_00.Y"] > 0.5
    nocs0 = np.stack([ch[f"nocs_00.{c}"] for c in "RGB"], -1).astype(np.float64)
    nocs1 = np.stack([ch[f"nocs_01.{c}"] for c in "RGB"], -1).astype(np.float64)
    d0, d1, hits = ch["depth_00.Z"].astype(np.float64), ch["depth_01.Z"].astype(np.float64), ch["hits.Y"]
    content_ok = True

    def bad(message, path=exr_name, check="content"):
        nonlocal content_ok
        content_ok = False  # the maps themselves are inconsistent: no geometry on them
        problem(path, check, message)

    def note(message, path, check="content"):
        problem(path, check, message)

    if not np.isin(ch["mask_00.Y"], (0.0, 1.0)).all():
        bad("mask_00 is not binary")
    if not np.array_equal(ch["mask_01.Y"] > 0.5, mask):
        bad("mask_01 disagrees with mask_00 (the last hit exists exactly where the first does)")
    for name, nocs in (("nocs_00", nocs0), ("nocs_01", nocs1)):
        if nocs.min() < -tol.nocs_range or nocs.max() > 1 + tol.nocs_range:
            bad(f"{name} outside [0, 1] (min {nocs.min():.4g}, max {nocs.max():.4g})")
        if np.abs(nocs[~mask]).max(initial=0) > 0:
            bad(f"{name} is non-zero outside mask_00 (mask disagrees with the NOCS)")
        if mask.any() and (np.abs(nocs[mask]).sum(-1) == 0).mean() > 0.001:
            bad(f"{name} is zero inside mask_00 (mask disagrees with the NOCS)")
    for name, depth in (("depth_00", d0), ("depth_01", d1)):
        if (depth[mask] <= 0).any() or (depth[~mask] != 0).any():
            bad(f"{name} is not positive exactly inside mask_00")
    if (d1[mask] < d0[mask] - 1e-5 * diag).any():
        bad("depth_01 is smaller than depth_00 (the last hit lies in front of the first)")
    if (hits[mask] < 1).any() or (hits[~mask] != 0).any() or (np.rint(hits) != hits).any():
        bad("hits is not a count >= 1 inside mask_00 and 0 outside")
    from .composite import nocs_png, to_uint8
    from .sources.backgrounds import linear_to_srgb

    for png, nocs in (("NOXRayTL_00.png", nocs0), ("NOXRayTL_01.png", nocs1)):
        if png in pngs:
            diff = np.abs(pngs[png].astype(int) - nocs_png(nocs, mask).astype(int))
            if diff.max() > tol.png_levels:
                frac = (diff.max(-1) > tol.png_levels).mean()
                note(f"differs from {paths['Layers.exr'].name}'s nocs_{png[9:11]} quantised "
                    f"({100 * frac:.1f} % of pixels, up to {diff.max()} levels)", rel / f"{stem}{png}")
    if "Color_01.png" in pngs:
        peel = to_uint8(linear_to_srgb(np.clip(np.stack([ch[f"peel_01.{c}"] for c in "RGB"], -1), 0, 1)))
        peel[~mask] = 255
        if np.abs(pngs["Color_01.png"].astype(int) - peel).max() > tol.png_levels:
            note(f"differs from {paths['Layers.exr'].name}'s peel_01 quantised", rel / f"{stem}Color_01.png")
    check_color(pngs.get("Color_00.png"), mask, pose, out, record, rel / f"{stem}Color_00.png", note)
    # camera
    cam_name = rel / paths["CameraPose.json"].name
    if intr and not np.allclose(K, intr.get("K", K), rtol=0, atol=1e-9):
        note(f"K {K.tolist()} differs from dataset.json's intrinsics {intr.get('K')}", cam_name, "camera")
    R = w2c[:3, :3]
    if (not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6
            or not np.allclose(w2c[3], [0, 0, 0, 1])):
        bad("world_to_camera is not a rigid transform", cam_name, "camera")
    if not np.allclose(c2w @ w2c, np.eye(4), atol=1e-6):
        bad("camera_to_world is not the inverse of world_to_camera", cam_name, "camera")
    try:
        if not np.allclose(cameras.from_unity(pose), w2c, atol=1e-6):
            note("position/rotation disagree with world_to_camera", cam_name, "camera")
    except (KeyError, TypeError, ValueError):
        bad("position/rotation missing or malformed", cam_name, "camera")
    if record.get("nocs") and (not np.allclose(centre, record["nocs"]["centre"], atol=1e-9)
                               or abs(diag - record["nocs"]["diagonal"]) > 1e-9 * max(diag, 1)):
        bad("nocs transform differs from the manifest's", cam_name, "camera")
    if not content_ok:
        return None
    return {"index": index, "K": K, "w2c": w2c, "centre": centre, "diag": diag, "mask": mask,
            "nocs": (nocs0, nocs1), "depth": (d0, d1), "exr": exr_name, "pose": cam_name.name}


def check_color(color, mask, pose, out, record, name, bad) -> None:
    """Away from the object (3 px), Color_00 is the background: white, or the recorded photo."""
    if color is None:
        return
    from scipy import ndimage

    far = ~ndimage.binary_dilation(mask, iterations=3)
    if not far.any():
        return
    spec = pose.get("background")
    if spec is None:
        expect = np.full_like(color, 255)
    else:
        try:
            from .sources.backgrounds import linear_to_srgb, open_source

            meta = json.loads((out / "dataset.json").read_text())
            desc = meta["config"]["background"]
            desc = desc.get("per_category", {}).get(record["category"], desc) if "per_category" in desc else desc
            image = open_source(desc).load(spec, color.shape[1], color.shape[0])
            expect = np.round(linear_to_srgb(image) * 255).astype(np.uint8)
        except Exception:
            return  # the photo source is not at hand: nothing to compare with
    diff = np.abs(color.astype(int) - expect.astype(int)).max(-1)[far]
    if (diff > 2).mean() > 0.001:
        bad(f"differs from the recorded background away from the object on {100 * (diff > 2).mean():.1f} % "
            "of those pixels (mask_00 disagrees with the object in Color_00, the image was altered, or "
            "the CameraPose.json with the background record belongs to another view)", name)


# --------------------------------------------------------------------------- geometry


def check_geometry(views: list[dict], rel, tol: Tolerances, problem, stats: dict) -> None:
    rng = np.random.default_rng(0)
    worst_rep, worst_depth, dlt_rms, centre_err, cross = 0.0, 0.0, [], [], []
    for v in views:
        mask = v["mask"]
        if not mask.any():
            problem(v["exr"], "geometry", "the object is not in the view (empty mask)")
            continue
        pixels = geometry.pixel_grid(mask)
        for layer in (0, 1):
            points = geometry.nocs_to_world(v["nocs"][layer][mask], v["centre"], v["diag"])
            uv, z = geometry.project(points, v["K"], v["w2c"])
            err = np.linalg.norm(uv - pixels, axis=1)
            derr = np.abs(z - v["depth"][layer][mask]) / v["diag"]
            p99, mx, dp99 = np.percentile(err, 99), err.max(), np.percentile(derr, 99)
            worst_rep, worst_depth = max(worst_rep, p99), max(worst_depth, dp99)
            if p99 > tol.reprojection_px_p99 or mx > tol.reprojection_px_max:
                problem(v["exr"], "geometry", f"layer 0{layer} NOCS points do not project onto their pixels "
                        f"with the camera of {v['pose']} (p99 {p99:.3g} px, max {mx:.3g} px)")
            if dp99 > tol.depth_rel_p99:
                problem(v["exr"], "geometry", f"layer 0{layer} depth disagrees with the NOCS points seen by "
                        f"the camera of {v['pose']} (p99 {dp99:.3g} diagonals)")
        points = geometry.nocs_to_world(v["nocs"][0][mask], v["centre"], v["diag"])
        if len(points) >= 12:
            pick = rng.choice(len(points), size=min(len(points), 4000), replace=False)
            P = geometry.dlt(pixels[pick], points[pick])
            rms = geometry.reprojection_rms(P, pixels[pick], points[pick])
            _, _, _, c = geometry.decompose(P)
            true_c = cameras.invert_rigid(v["w2c"])[:3, 3]
            dlt_rms.append(rms)
            centre_err.append(float(np.linalg.norm(c - true_c) / v["diag"]))
            if rms > tol.dlt_rms_px:
                problem(v["exr"], "geometry", f"DLT from the NOCS map does not recover the camera "
                        f"(reprojection RMS {rms:.3g} px)")
    for v in views:
        if not v["mask"].any():
            continue
        points = geometry.nocs_to_world(v["nocs"][0][v["mask"]], v["centre"], v["diag"])
        pick = rng.choice(len(points), size=min(len(points), 2000), replace=False)
        points = points[pick]
        footprint = v["depth"][0][v["mask"]][pick] / v["K"][0, 0]  # pixel size at the point in view v
        for other in views:
            if other is v or not other["mask"].any():
                continue
            frac = cross_view_disagreement(points, footprint, other, tol)
            if frac is not None:
                cross.append(frac)
                if frac > tol.cross_view_fraction:
                    problem(v["exr"], "geometry", f"{100 * frac:.1f} % of its points that view "
                            f"{other['index']} should see disagree with view {other['index']}'s depth")
    stats.update({"reprojection_px_p99": worst_rep, "depth_rel_p99": worst_depth,
                  "dlt_rms_px_max": max(dlt_rms, default=None),
                  "dlt_centre_error_diagonals_max": max(centre_err, default=None),
                  "cross_view_disagreement_max": max(cross, default=None)})


def cross_view_disagreement(points: np.ndarray, footprint: np.ndarray, other: dict,
                            tol: Tolerances) -> float | None:
    """Fraction of ``points`` (world, (n, 3)) in front of what ``other`` sees where it should see them.

    Only points that ``other`` samples at least as finely as the view they come
    from are judged (``footprint``: (n,) pixel size at each point in its own
    view, in world units): a thin part a few pixels wide in a near view can fall
    between the pixel-centre rays of a far one.

    A point projecting into ``other``'s image is visible there unless something
    lies in front of it; it disagrees when it lies in front of every first-hit
    depth in its 5x5 neighbourhood by more than ``cross_view_depth`` diagonals
    (``other`` should have seen it). Only points landing where ``other`` sees the
    object on a smooth 5x5 patch are judged: a thin part can fall between
    pixel-centre rays, and a grazing surface changes depth fast across a pixel.
    """
    from scipy import ndimage

    H, W = other["mask"].shape
    uv, z = geometry.project(points, other["K"], other["w2c"])
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    finer = z / other["K"][0, 0] <= footprint
    inside = (u >= 1) & (u < W - 1) & (v >= 1) & (v < H - 1) & (z > 0) & finer
    if inside.sum() < 20:
        return None
    depth = other["depth"][0]
    nearest = ndimage.minimum_filter(np.where(other["mask"], depth, np.inf), size=5)[v[inside], u[inside]]
    farthest = ndimage.maximum_filter(np.where(other["mask"], depth, -np.inf), size=5)[v[inside], u[inside]]
    # judge where ``other`` sees the object on a smooth patch: near silhouettes, depth steps and
    # grazing surfaces a pixel's depth says little about a point a fraction of a pixel away
    seen = np.isfinite(nearest) & (farthest - nearest < tol.cross_view_smooth * other["diag"])
    if seen.sum() < 100:  # too few to judge a fraction (small or distant objects)
        return None
    front = z[inside][seen] < nearest[seen] - tol.cross_view_depth * other["diag"]
    return float(front.mean())


def check_against_mesh(out, record, views, rel, tol: Tolerances, problem, stats, mesh_root) -> None:
    """Chamfer x100 between the union of both layers over the views and the mesh surface."""
    import trimesh

    from .chamfer import chamfer, prune

    mesh_path = None
    source = record.get("source")
    if isinstance(source, dict):
        mesh_path = out / "sources" / record["synset"] / record["model_id"] / "model.obj"
    elif isinstance(source, str):
        mesh_path = Path(source)
        if mesh_root is not None and not mesh_path.exists():
            mesh_path = Path(mesh_root) / mesh_path.name
    if mesh_path is None or not mesh_path.exists():
        stats["chamfer_x100"] = None
        return
    try:
        mesh = trimesh.load(str(mesh_path), force="mesh", process=False, skip_materials=True)
        surface, _ = trimesh.sample.sample_surface(mesh, 8000, seed=0)
    except Exception as exc:
        problem(str(mesh_path), "geometry", f"cannot sample the mesh ({type(exc).__name__}: {exc})")
        return
    union = np.concatenate([v["nocs"][layer][v["mask"]] for v in views for layer in (0, 1)])
    centre, diag = views[0]["centre"], views[0]["diag"]
    truth = (np.asarray(surface) - centre) / diag + 0.5
    d = 100 * chamfer(prune(union, 8000, 0), truth)
    stats["chamfer_x100"] = d
    if d > tol.chamfer_x100:
        problem(rel, "geometry", f"union of the views' points is far from the mesh surface "
                f"(Chamfer x100 {d:.3g} > {tol.chamfer_x100})")


# --------------------------------------------------------------------------- run


def _check_one(args):
    return check_instance(*args)


def verify(out: Path, quick: bool = False, workers: int = 1, progress: bool = True,
           tol: Tolerances = Tolerances(), mesh_root: str | None = None) -> Report:
    from tqdm import tqdm

    report = Report()
    report.in_progress = generation_in_progress(out)
    meta, records = read_dataset(out, report)
    check_structure(out, meta, records, report)
    if (out / ".partial").exists() and any((out / ".partial").iterdir()):
        report.add(".partial", "structure", "unfinished instances are being written or were left by a "
                   "killed run (re-run generate to finish)")
    tasks = [(out, r, meta or {}, quick, tol, mesh_root) for r in records]
    bar = tqdm(total=len(tasks), unit="inst", desc="verify", disable=not progress, file=sys.stderr)
    if workers > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for result in pool.map(_check_one, tasks):
                report.instances.append(result)
                bar.update(1)
    else:
        for task in tasks:
            report.instances.append(_check_one(task))
            bar.update(1)
    bar.close()
    return report


@click.command("verify")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True, help="Structure and content only (no geometry).")
@click.option("--json", "json_path", type=click.Path(path_type=Path), help="Write a machine-readable report.")
@click.option("--workers", type=int, default=1, show_default=True, help="Processes checking instances.")
@click.option("--meshes", "mesh_root", type=click.Path(path_type=Path),
              help="Folder of the source meshes when they moved (matched by file name).")
@click.option("--chamfer-max", type=float, default=Tolerances.chamfer_x100, show_default=True,
              help="Largest Chamfer x100 between the views' union and the mesh.")
@click.option("--no-progress", is_flag=True)
def command(out, quick, json_path, workers, mesh_root, chamfer_max, no_progress):
    """Check that dataset OUT is intact and geometrically right (exit 0 ok, 1 failed, 2 usage)."""
    if not (out / "dataset.json").exists() and not (out / "manifest.jsonl").exists():
        click.echo(f"shapenetcoco verify: error: OUT: {out} is not a dataset (no dataset.json or "
                   "manifest.jsonl)", err=True)
        sys.exit(2)
    if workers < 1:
        click.echo("shapenetcoco verify: error: --workers: must be >= 1", err=True)
        sys.exit(2)
    if not (chamfer_max > 0 and math.isfinite(chamfer_max)):
        click.echo("shapenetcoco verify: error: --chamfer-max: must be a positive number", err=True)
        sys.exit(2)
    tol = Tolerances(chamfer_x100=chamfer_max)
    report = verify(out, quick=quick, workers=workers, progress=not no_progress, tol=tol,
                    mesh_root=str(mesh_root) if mesh_root else None)
    if json_path:
        json_path.write_text(json.dumps(report.to_json(), indent=1, default=float))
    if report.in_progress:
        click.echo(f"generation in progress ({report.in_progress}): the dataset is not finished", err=True)
    problems = report.all_problems()
    for p in problems[:50]:
        click.echo(f"FAIL {p.check}: {p.path}: {p.message}")
    if len(problems) > 50:
        click.echo(f"... and {len(problems) - 50} more (see --json)")
    chamfers = [r.stats.get("chamfer_x100") for r in report.instances if r.stats.get("chamfer_x100") is not None]
    n_bad = sum(1 for r in report.instances if r.problems)
    summary = f"{len(report.instances)} instances, {n_bad} with problems, {len(report.problems)} dataset problems"
    if chamfers:
        summary += f"; Chamfer x100 median {np.median(chamfers):.3g}, max {max(chamfers):.3g}"
    click.echo(("OK: " if report.ok and not report.in_progress else "FAILED: ") + summary)
    sys.exit(0 if report.ok and not report.in_progress else 1)
