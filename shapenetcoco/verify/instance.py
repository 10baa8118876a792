"""Per-instance checks: files against the manifest, then each view's content and camera."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import cameras, contract
from ..colour import linear_to_srgb
from ..composite import nocs_png, to_uint8
from ..io import manifest as mf
from ..io.exr import ExrError, read_channels
from .geometry import check_against_mesh, check_geometry
from .report import InstanceResult, Problem, Tolerances


def load_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        return np.asarray(im.convert("RGB"))


def check_instance(out: Path, record: dict, meta: dict, quick: bool, tol: Tolerances,
                   mesh_root: str | None) -> InstanceResult:
    key = contract.record_key(record)
    result = InstanceResult(key)
    rel = Path(contract.instance_rel(record["split"], key))
    folder = out / rel

    def problem(path, check, message):
        result.problems.append(Problem(str(path), check, message))

    if not folder.is_dir():
        problem(rel, "structure", "instance folder listed in the manifest is missing")
        return result
    expected = {name for i in range(record["views"]) for name in contract.view_files(i)}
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
        view = check_view(out, folder, rel, index, record, intr, tol, problem, result.skip)
        if view is not None:
            views.append(view)
    if quick or not views:
        return result
    check_geometry(views, rel, tol, problem, result.stats)
    check_against_mesh(out, record, views, rel, tol, problem, result.stats, mesh_root)
    return result


def check_view(out, folder, rel, index, record, intr, tol: Tolerances, problem,
               skip=lambda check, reason: None) -> dict | None:
    """Content and camera checks of one view; returns its maps for the geometry checks."""
    paths = {f: contract.frame_path(folder, index, f) for f in contract.VIEW_FILES}
    if not all(p.exists() for p in paths.values()):
        return None
    try:
        ch = read_channels(paths[contract.LAYERS])
    except ExrError as exc:
        problem(rel / paths[contract.LAYERS].name, "content", f"does not decode ({exc.__cause__ or exc})")
        return None
    missing = [c for c in contract.EXR_CHANNELS if c not in ch]
    if missing:
        problem(rel / paths[contract.LAYERS].name, "content", f"missing channels {', '.join(missing)} (truncated, or not a shapenetcoco EXR)")
        return None
    pngs = {}
    for name in contract.PNG_FILES:
        try:
            pngs[name] = load_png(paths[name])
        except Exception as exc:
            problem(rel / paths[name].name, "content", f"does not decode ({type(exc).__name__}: {exc})")
    try:
        camera = json.loads(paths[contract.CAMERA].read_text())
        K = np.array(camera["K"], dtype=np.float64)
        w2c = np.array(camera["world_to_camera"], dtype=np.float64)
        c2w = np.array(camera["camera_to_world"], dtype=np.float64)
        centre, diag = np.array(camera["nocs"]["centre"], dtype=np.float64), float(camera["nocs"]["diagonal"])
    except Exception as exc:
        problem(rel / paths[contract.CAMERA].name, "camera", f"unreadable camera ({type(exc).__name__}: {exc})")
        return None
    try:
        pose = json.loads(paths[contract.POSE].read_text())
    except Exception as exc:
        problem(rel / paths[contract.POSE].name, "camera", f"unreadable camera pose ({type(exc).__name__}: {exc})")
        return None
    exr_name = rel / paths[contract.LAYERS].name
    H, W = contract.channel(ch, contract.EXR_MASK_00).shape
    if intr and (W, H) != (intr.get("width"), intr.get("height")):
        problem(exr_name, "content", f"maps are {W}x{H}, dataset.json says {intr.get('width')}x{intr.get('height')}")
    for name, img in pngs.items():
        if img.shape[:2] != (H, W):
            problem(rel / paths[name].name, "content", f"image is {img.shape[1]}x{img.shape[0]}, maps are {W}x{H}")
            return None
    for name, array in ch.items():
        if not np.isfinite(array).all():
            problem(exr_name, "content", f"channel {name} holds NaN or Inf")
            return None
    mask00, mask01 = contract.channel(ch, contract.EXR_MASK_00), contract.channel(ch, contract.EXR_MASK_01)
    mask = mask00 > 0.5
    nocs0 = contract.stack(ch, contract.EXR_NOCS_00).astype(np.float64)
    nocs1 = contract.stack(ch, contract.EXR_NOCS_01).astype(np.float64)
    d0 = contract.channel(ch, contract.EXR_DEPTH_00).astype(np.float64)
    d1 = contract.channel(ch, contract.EXR_DEPTH_01).astype(np.float64)
    hits = contract.channel(ch, contract.EXR_HITS)
    content_ok = True

    def bad(message, path=exr_name, check="content"):
        nonlocal content_ok
        content_ok = False  # the maps themselves are inconsistent: no geometry on them
        problem(path, check, message)

    def fail(message, path, check="content"):  # a problem that leaves the maps usable
        problem(path, check, message)

    if not np.isin(mask00, (0.0, 1.0)).all():
        bad("mask_00 is not binary")
    if not np.array_equal(mask01 > 0.5, mask):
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
    for png, layer, nocs in ((contract.NOCS_00, contract.EXR_NOCS_00, nocs0),
                             (contract.NOCS_01, contract.EXR_NOCS_01, nocs1)):
        if png in pngs:
            diff = np.abs(pngs[png].astype(int) - nocs_png(nocs, mask).astype(int))
            if diff.max() > tol.png_levels:
                frac = (diff.max(-1) > tol.png_levels).mean()
                fail(f"differs from {paths[contract.LAYERS].name}'s {layer.name} quantised "
                     f"({100 * frac:.1f} % of pixels, up to {diff.max()} levels)", rel / paths[png].name)
    if contract.COLOR_01 in pngs:
        peel = to_uint8(linear_to_srgb(np.clip(contract.stack(ch, contract.EXR_PEEL_01), 0, 1)))
        peel[~mask] = contract.WHITE
        if np.abs(pngs[contract.COLOR_01].astype(int) - peel).max() > tol.png_levels:
            fail(f"differs from {paths[contract.LAYERS].name}'s peel_01 quantised",
                 rel / paths[contract.COLOR_01].name)
    check_color(pngs.get(contract.COLOR_00), mask, camera, out, record, rel / paths[contract.COLOR_00].name, fail,
                skip)
    # camera
    cam_name = rel / paths[contract.CAMERA].name
    if intr and not np.allclose(K, intr.get("K", K), rtol=0, atol=1e-9):
        fail(f"K {K.tolist()} differs from dataset.json's intrinsics {intr.get('K')}", cam_name, "camera")
    R = w2c[:3, :3]
    if (not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6
            or not np.allclose(w2c[3], [0, 0, 0, 1])):
        bad("world_to_camera is not a rigid transform", cam_name, "camera")
    if not np.allclose(c2w @ w2c, np.eye(4), atol=1e-6):
        bad("camera_to_world is not the inverse of world_to_camera", cam_name, "camera")
    pose_name = rel / paths[contract.POSE].name
    if sorted(camera) != sorted(contract.CAMERA_KEYS):
        fail(f"keys {sorted(camera)} differ from the contract's {sorted(contract.CAMERA_KEYS)}", cam_name, "camera")
    if not isinstance(pose, dict) or sorted(pose) != ["position", "rotation"]:
        fail("holds other keys than position and rotation (the original training code json-dumps it)",
             pose_name, "camera")
    try:
        if not np.allclose(cameras.from_unity(pose, centre, diag), w2c, atol=1e-6 * max(1.0, diag)):
            fail("position/rotation disagree with world_to_camera", pose_name, "camera")
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        bad("position/rotation missing or malformed", pose_name, "camera")
    if record.get("nocs") and (not np.allclose(centre, record["nocs"]["centre"], atol=1e-9)
                               or abs(diag - record["nocs"]["diagonal"]) > 1e-9 * max(diag, 1)):
        bad("nocs transform differs from the manifest's", cam_name, "camera")
    if not content_ok:
        return None
    return {"index": index, "K": K, "w2c": w2c, "centre": centre, "diag": diag, "mask": mask,
            "nocs": (nocs0, nocs1), "depth": (d0, d1), "exr": exr_name, "pose": cam_name.name}


def check_color(color, mask, camera, out, record, name, bad, skip=lambda check, reason: None) -> None:
    """Away from the object (3 px), Color_00 is the background: white, or the recorded photo."""
    if color is None:
        return
    from scipy import ndimage

    far = ~ndimage.binary_dilation(mask, iterations=3)
    if not far.any():
        return
    spec = camera.get("background")
    if spec is None or spec.get("kind") == "white":
        expect = np.full_like(color, contract.WHITE)
    else:
        try:
            from ..sources.backgrounds import open_source

            meta = json.loads((out / contract.DATASET_JSON).read_text())
            desc = meta["config"]["background"]
            desc = desc.get("per_category", {}).get(record["category"], desc) if "per_category" in desc else desc
            image = open_source(desc).load(spec, color.shape[1], color.shape[0])
            expect = np.round(linear_to_srgb(image) * 255).astype(np.uint8)
        except Exception:
            return skip("Color_00 against the background photo", "photo source not at hand")
    diff = np.abs(color.astype(int) - expect.astype(int)).max(-1)[far]
    if (diff > 2).mean() > 0.001:
        bad(f"differs from the recorded background away from the object on {100 * (diff > 2).mean():.1f} % "
            "of those pixels (mask_00 disagrees with the object in Color_00, the image was altered, or "
            "the Camera.json with the background record belongs to another view)", name)
