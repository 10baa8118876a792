"""Content and camera checks of one view (:func:`check_view`), from its files' bytes read once.

Every check compares the same values as it did when verify made full-frame float64 copies of
each map, but only where a value can differ: the 8-bit PNGs are compared with the EXR
quantised inside the mask, and with white (a comparison with a constant) outside it; sRGB is
computed for the object's pixels only (Color_01 is white elsewhere); float64 copies are made
of the masked pixels only, where a sum or a difference needs them. Where a check fails, its
message gives the same figures (fraction of pixels, largest difference) as before.
"""

from __future__ import annotations

import io
import json

import numpy as np

from ..dataset import contract
from ..dataset.exr import ExrError, read_channels
from ..geometry import cameras
from ..geometry.colour import linear_to_srgb
from ..pipeline.composite import to_uint8
from .background import check_color, sample_rng
from .mesh import InstanceMesh
from .report import Tolerances


def decode_png(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG's bytes."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        im.load()
        return np.asarray(im if im.mode == "RGB" else im.convert("RGB"))


def nonzero(a: np.ndarray) -> int:
    """``np.count_nonzero(a)`` of a float array (counted on a boolean one: several times faster)."""
    return int(np.count_nonzero(a != 0))


def any3(a: np.ndarray) -> np.ndarray:
    """``a.any(-1)`` of an (..., 3) boolean array (three slices: several times faster)."""
    return a[..., 0] | a[..., 1] | a[..., 2]


def png_against(png: np.ndarray, inside: np.ndarray, mask: np.ndarray, levels: int,
                where: np.ndarray | None = None) -> tuple[float, int] | None:
    """Where ``png`` differs from the map it encodes by more than ``levels``: the map is
    ``inside`` (``(n, 3)`` uint8) at the ``mask`` pixels (``where``: their flat indices) and
    white elsewhere. None where it does not, else (fraction of pixels, largest difference)."""
    low = png < contract.WHITE - levels  # off white by more than ``levels``
    seen = png.reshape(-1, 3)[np.flatnonzero(mask) if where is None else where]
    diff_in = np.abs(seen.astype(np.int16) - inside)
    over = diff_in > levels
    if np.count_nonzero(low) == np.count_nonzero(seen < contract.WHITE - levels) and not over.any():
        return None  # every pixel off white lies inside the mask, and there it equals the map
    outside = any3(low) & ~mask
    over_in = any3(over)
    worst = max(int(diff_in.max(initial=0)), int((contract.WHITE - png[~mask]).max(initial=0)))
    return (int(outside.sum()) + int(over_in.sum())) / mask.size, worst


def check_view(out, folder, rel, index, record, intr, tol: Tolerances, problem,
               skip=lambda check, reason: None, *, mesh: InstanceMesh | None = None, blobs: dict | None = None,
               meta: dict | None = None, pixels: int | None = None, seed: int = 0, coverage: dict | None = None,
               geometry: bool = True) -> dict | None:
    """Content and camera checks of one view; returns its maps for the geometry checks (None
    where the maps are unusable, or ``geometry`` is False).

    ``blobs``: the view's files' bytes by file name (read here where missing). ``mesh``: the
    instance's mesh, used where Color_00 differs from the background beyond the mask's reach
    (:func:`~.background.check_color`, with ``pixels``, ``seed`` and ``coverage``)."""
    paths = {f: contract.frame_path(folder, index, f) for f in contract.VIEW_FILES}
    blobs = dict(blobs or {})
    for path in paths.values():
        if path.name not in blobs:
            from .files import read_bytes

            blobs[path.name] = read_bytes(path)
    exr_name = rel / paths[contract.LAYERS].name
    try:
        ch = read_channels(paths[contract.LAYERS], data=blobs[paths[contract.LAYERS].name])
    except ExrError as exc:
        problem(exr_name, "content", f"does not decode ({exc.__cause__ or exc})")
        return None
    missing = [c for c in contract.EXR_CHANNELS if c not in ch]
    if missing:
        problem(exr_name, "content", f"missing channels {', '.join(missing)} (truncated, or not a shapenetcoco EXR)")
        return None
    shapes = {ch[c].shape for c in contract.EXR_CHANNELS}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2 or 0 in next(iter(shapes)):
        problem(exr_name, "content", f"channels of different or empty sizes {sorted(shapes)}")
        return None
    pngs = {}
    for name in contract.PNG_FILES:
        try:
            pngs[name] = decode_png(blobs[paths[name].name])
        except Exception as exc:
            problem(rel / paths[name].name, "content", f"does not decode ({type(exc).__name__}: {exc})")
    try:
        camera = json.loads(blobs[paths[contract.CAMERA].name])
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
        pose = json.loads(blobs[paths[contract.POSE].name])
    except Exception as exc:
        problem(rel / paths[contract.POSE].name, "camera", f"unreadable camera pose ({type(exc).__name__}: {exc})")
        return None
    H, W = contract.channel(ch, contract.EXR_MASK_00).shape
    if intr and (W, H) != (intr.get("width"), intr.get("height")):
        problem(exr_name, "content", f"maps are {W}x{H}, dataset.json says {intr.get('width')}x{intr.get('height')}")
    for name, img in pngs.items():
        if img.shape[:2] != (H, W):
            problem(rel / paths[name].name, "content", f"image is {img.shape[1]}x{img.shape[0]}, maps are {W}x{H}")
            return None
    extremes = {}  # channel -> (min, max): a NaN or an infinity shows in one of them
    for name, array in ch.items():
        extremes[name] = (float(array.min()), float(array.max()))
        if not (np.isfinite(extremes[name][0]) and np.isfinite(extremes[name][1])):
            problem(exr_name, "content", f"channel {name} holds NaN or Inf")
            return None
    mask00, mask01 = contract.channel(ch, contract.EXR_MASK_00), contract.channel(ch, contract.EXR_MASK_01)
    mask = mask00 > 0.5
    where = np.flatnonzero(mask)  # the mask's pixels, flat: cheaper to gather than a boolean index

    def at_mask(array):
        return array.reshape(-1, *array.shape[2:])[where]

    nocs = [[ch[c] for c in layer.channel_names] for layer in (contract.EXR_NOCS_00, contract.EXR_NOCS_01)]
    d0, d1 = contract.channel(ch, contract.EXR_DEPTH_00), contract.channel(ch, contract.EXR_DEPTH_01)
    hits = contract.channel(ch, contract.EXR_HITS)
    content_ok = True

    def bad(message, path=exr_name, check="content"):
        nonlocal content_ok
        content_ok = False  # the maps themselves are inconsistent: no geometry on them
        problem(path, check, message)

    def fail(message, path, check="content"):  # a problem that leaves the maps usable
        problem(path, check, message)

    if not ((mask00 == 0.0) | (mask00 == 1.0)).all():
        bad("mask_00 is not binary")
    if not np.array_equal(mask01 > 0.5, mask):
        bad("mask_01 disagrees with mask_00 (the last hit exists exactly where the first does)")
    points = []  # each layer's NOCS at the mask's pixels, (n, 3) float64
    for name, layer in ((contract.EXR_NOCS_00, nocs[0]), (contract.EXR_NOCS_01, nocs[1])):
        low = min(extremes[c][0] for c in name.channel_names)
        high = max(extremes[c][1] for c in name.channel_names)
        if low < -tol.nocs_range or high > 1 + tol.nocs_range:
            bad(f"{name.name} outside [0, 1] (min {low:.4g}, max {high:.4g})")
        inside = np.stack([at_mask(c) for c in layer], axis=-1).astype(np.float64)
        # non-zero outside the mask: more non-zero values than inside it
        if any(nonzero(c) != np.count_nonzero(inside[:, i]) for i, c in enumerate(layer)):
            bad(f"{name.name} is non-zero outside mask_00 (mask disagrees with the NOCS)")
        points.append(inside)
        if where.size and (inside == 0).all(-1).mean() > 0.001:
            bad(f"{name.name} is zero inside mask_00 (mask disagrees with the NOCS)")
    depths = (at_mask(d0).astype(np.float64), at_mask(d1).astype(np.float64))
    for name, depth, inside in (("depth_00", d0, depths[0]), ("depth_01", d1, depths[1])):
        if (inside <= 0).any() or nonzero(depth) != np.count_nonzero(inside):
            bad(f"{name} is not positive exactly inside mask_00")
    if (depths[1] < depths[0] - tol.depth_order * diag).any():
        bad("depth_01 is smaller than depth_00 (the last hit lies in front of the first)")
    hits_in = at_mask(hits)
    if (hits_in < 1).any() or nonzero(hits) != np.count_nonzero(hits_in) or (np.rint(hits) != hits).any():
        bad("hits is not a count >= 1 inside mask_00 and 0 outside")
    for png, layer, inside in ((contract.NOCS_00, contract.EXR_NOCS_00, points[0]),
                               (contract.NOCS_01, contract.EXR_NOCS_01, points[1])):
        if png in pngs:
            found = png_against(pngs[png], to_uint8(inside), mask, tol.png_levels, where)
            if found is not None:
                frac, worst = found
                fail(f"differs from {paths[contract.LAYERS].name}'s {layer.name} quantised "
                     f"({100 * frac:.1f} % of pixels, up to {worst} levels)", rel / paths[png].name)
    if contract.COLOR_01 in pngs:
        peel = np.stack([at_mask(ch[c]) for c in contract.EXR_PEEL_01.channel_names], axis=-1)
        peel = to_uint8(linear_to_srgb(np.clip(peel, 0, 1)))
        if png_against(pngs[contract.COLOR_01], peel, mask, tol.png_levels, where) is not None:
            fail(f"differs from {paths[contract.LAYERS].name}'s peel_01 quantised",
                 rel / paths[contract.COLOR_01].name)
    check_color(pngs.get(contract.COLOR_00), mask, camera, out, record, rel / paths[contract.COLOR_00].name, fail,
                skip, tol=tol, mesh=mesh, K=K, w2c=w2c, meta=meta, pixels=pixels,
                rng=sample_rng(seed, contract.record_key(record), index), coverage=coverage)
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
    if not content_ok or not geometry:
        return None
    return {"index": index, "K": K, "w2c": w2c, "centre": centre, "diag": diag, "mask": mask,
            "points": tuple(points), "depths": depths, "depth0": d0, "exr": exr_name, "pose": cam_name.name}
