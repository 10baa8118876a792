"""Per-instance checks: files against the manifest, then each view's content and camera.

Every path taken from the manifest is data: its keys, and the split, synset and model id that
name the instance folder, are resolved with ``contract.inside`` (no ``..``, no absolute path, no
symlink out of OUT) and only regular files are opened, so a hand-edited manifest can neither
make verify read outside the dataset nor block it on a device or a FIFO. Anything unexpected
while checking one instance becomes one problem line of that instance, never a traceback.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np

from ..geometry import cameras
from ..dataset import contract
from ..geometry.colour import linear_to_srgb
from ..pipeline.composite import nocs_png, to_uint8
from ..dataset import manifest as mf
from ..dataset.exr import ExrError, read_channels
from .geometry import check_against_mesh, check_geometry
from .mesh import InstanceMesh, edge_footprint
from .record import check_record
from .report import InstanceResult, Problem, Tolerances

PHOTO = "Color_00 against the background photo"  # skip names in the summary line
THIN = "Color_00 next to geometry thinner than a pixel"


def load_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        return np.asarray(im.convert("RGB"))


def is_regular(path: Path) -> bool:
    """A regular file itself (a symlink, even to one, does not count; nothing is opened)."""
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except (OSError, ValueError):
        return False


def check_instance(out: Path, record: dict, meta: dict, quick: bool, tol: Tolerances,
                   mesh_root: str | None) -> InstanceResult:
    try:
        key = contract.record_key(record)
    except Exception:
        key = repr(record)[:80]
    result = InstanceResult(key)
    stage = {"check": "structure", "path": key}
    try:
        _check_instance(Path(out), record, meta, quick, tol, mesh_root, result, stage)
    except Exception as exc:  # a bug or an input no check foresaw: one line, the other instances go on
        result.problems.append(Problem(stage["path"], stage["check"], f"verify stopped on an unexpected "
                                       f"error ({type(exc).__name__}: {exc}); the rest of this instance is "
                                       "not checked"))
    return result


def _check_instance(out: Path, record: dict, meta: dict, quick: bool, tol: Tolerances, mesh_root, result,
                    stage: dict) -> None:
    key = result.key
    rel = Path(contract.instance_rel(record["split"], key))
    stage["path"] = str(rel)

    def problem(path, check, message):
        result.problems.append(Problem(str(path), check, message))

    try:
        folder = contract.inside(out, str(rel))
    except contract.UnsafePath as exc:
        problem(rel, "structure", f"the manifest names an instance folder outside the dataset ({exc}); not read")
        return
    try:
        mode = os.lstat(folder).st_mode
    except FileNotFoundError:
        problem(rel, "structure", "instance folder listed in the manifest is missing")
        return
    if not stat.S_ISDIR(mode):
        problem(rel, "structure", "is not a folder (a file or a symlink where the instance folder belongs)")
        return
    expected = {name for i in range(record["views"]) for name in contract.view_files(i)}
    present = {p.name for p in folder.iterdir()}
    regular = {name for name in present if is_regular(folder / name)}
    for name in sorted(expected - present):
        problem(rel / name, "structure", "missing file")
    for name in sorted(present - expected):
        problem(rel / name, "structure", "stray file (not part of the data contract)")
    for name in sorted((expected & present) - regular):
        problem(rel / name, "structure", "not a regular file (a symlink, FIFO, device or folder); not read")
    files = record["files"]
    for relpath in sorted(files, key=str):
        info = files[relpath]
        try:
            path = contract.inside(out, relpath)
        except contract.UnsafePath as exc:
            problem(relpath, "structure", f"manifest key is not a path inside the dataset ({exc}); not read")
            continue
        in_folder = path.parent == folder and path.name in expected
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            if not in_folder:
                problem(relpath, "structure", "missing file")
            continue
        except OSError as exc:
            problem(relpath, "structure", f"cannot be read ({exc})")
            continue
        if not stat.S_ISREG(st.st_mode):
            if not in_folder:
                problem(relpath, "structure", "not a regular file (a symlink, FIFO, device or folder); not read")
            continue
        if not (isinstance(info, dict) and isinstance(info.get("bytes"), int) and isinstance(info.get("sha256"), str)):
            problem(relpath, "structure", f"manifest entry {info!r} is not {{\"sha256\": ..., \"bytes\": ...}}")
        elif st.st_size != info["bytes"]:
            problem(relpath, "structure", f"size {st.st_size} bytes, manifest says {info['bytes']} (truncated or changed)")
        elif mf.sha256_file(path) != info["sha256"]:
            problem(relpath, "structure", "sha256 differs from the manifest (file changed)")
    stage["check"] = "record"
    check_record(out, record, meta, problem)
    intr = meta.get("intrinsics", {}) if isinstance(meta, dict) else {}
    intr = intr if isinstance(intr, dict) else {}
    mesh = InstanceMesh(out, record, mesh_root)
    views = []
    stage["check"] = "content"
    for index in range(record["views"]):
        if not all(name in regular for name in contract.view_files(index)):
            continue
        stage["path"] = str(rel / contract.frame_name(index, "*"))
        view = check_view(out, folder, rel, index, record, intr, tol, problem, result.skip, mesh=mesh)
        if view is not None:
            views.append(view)
    if quick or not views:
        return
    stage.update(check="geometry", path=str(rel))
    check_geometry(views, rel, tol, problem, result.stats)
    check_against_mesh(out, record, views, rel, tol, problem, result.stats, mesh_root, mesh=mesh)


def check_view(out, folder, rel, index, record, intr, tol: Tolerances, problem,
               skip=lambda check, reason: None, *, mesh: InstanceMesh | None = None) -> dict | None:
    """Content and camera checks of one view; returns its maps for the geometry checks.

    ``mesh``: the instance's mesh, used where Color_00 differs from the background beyond
    the mask's reach (:func:`check_color`)."""
    paths = {f: contract.frame_path(folder, index, f) for f in contract.VIEW_FILES}
    if not all(is_regular(p) for p in paths.values()):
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
    shapes = {ch[c].shape for c in contract.EXR_CHANNELS}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2 or 0 in next(iter(shapes)):
        problem(rel / paths[contract.LAYERS].name, "content", f"channels of different or empty sizes {sorted(shapes)}")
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
        if K.shape != (3, 3) or w2c.shape != (4, 4) or c2w.shape != (4, 4) or centre.shape != (3,):
            raise ValueError("K, world_to_camera, camera_to_world or nocs.centre has the wrong shape")
        if not (np.isfinite(K).all() and np.isfinite(w2c).all() and np.isfinite(c2w).all()
                and np.isfinite(centre).all() and np.isfinite(diag) and diag > 0 and K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError("non-finite values, a diagonal <= 0 or a focal length <= 0")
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
    if (d1[mask] < d0[mask] - tol.depth_order * diag).any():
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
                skip, tol=tol, mesh=mesh, K=K, w2c=w2c)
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


def check_color(color, mask, camera, out, record, name, bad, skip=lambda check, reason: None,
                *, tol: Tolerances = Tolerances(), mesh: InstanceMesh | None = None, K=None, w2c=None) -> None:
    """Color_00 is the recorded background (white, or the photo) wherever no geometry reaches.

    The antialiased RGB sees any geometry within the pixel filter's reach of a pixel centre
    (Blackman-Harris, 1.5 px wide: ``verify/mesh.py``), and the denoiser carries some of it a
    pixel further; the mask samples each pixel centre only. So Color_00 may differ from the
    background near the mask, and also along geometry thinner than a pixel that no pixel
    centre hits (an edge-on wing, a thin chair leg at a small size). First the pixels more
    than ``tol.background_halo_px`` (filter footprint and denoiser) from the mask are
    judged; where more than ``tol.background_fraction`` of them differ by more than
    ``tol.background_levels``, the same is judged beyond ``tol.background_denoise_px``
    of every pixel whose footprint the mask or a projected mesh edge reaches
    (:func:`edge_footprint`). Without the mesh only gross differences (over
    ``tol.background_gross_fraction``) fail; smaller ones are named as not checked.
    docs/accuracy.md, "Verify tolerances", has the measurements.
    """
    if color is None:
        return
    from scipy import ndimage

    far = ~ndimage.binary_dilation(mask, iterations=tol.background_halo_px)
    if not far.any():
        return
    spec = camera.get("background")
    if spec is None or (isinstance(spec, dict) and spec.get("kind") == "white"):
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
            return skip(PHOTO, "photo source not at hand")
    differs = np.abs(color.astype(int) - expect.astype(int)).max(-1) > tol.background_levels
    fraction = differs[far].mean()
    if fraction <= tol.background_fraction:
        return
    loaded = mesh.get() if mesh is not None and K is not None and w2c is not None else None
    if loaded is not None:
        # the footprint of every edge (the filter's reach included) and of the mask, plus the denoiser's
        reach = ndimage.binary_dilation(mask, structure=np.ones((3, 3), dtype=bool))
        reach |= edge_footprint(loaded.vertices, mesh.edges(), K, w2c, mask.shape)
        far = ~ndimage.binary_dilation(reach, iterations=tol.background_denoise_px)
        fraction = differs[far].mean() if far.any() else 0.0
        if fraction <= tol.background_fraction:
            return
    elif fraction <= tol.background_gross_fraction:
        return skip(THIN, mesh.reason if mesh is not None and mesh.reason else "mesh not at hand")
    where = "where no geometry of the mesh reaches" if loaded is not None else "away from the object"
    bad(f"differs from the recorded background {where} on {100 * fraction:.1f} % of those pixels "
        "(mask_00 disagrees with the object in Color_00, the image was altered, or the Camera.json with the "
        "background record belongs to another view)", name)
