"""Predict the maps of a folder of RGB images of one object, and their union point cloud.

Every image (``*.png``, ``*.jpg``, ``*.jpeg``, ``*.bmp``, ``*.webp``, in name order; alpha
over white) is resized with nearest neighbour to the network's size. A
single-view network predicts each image alone, a multi-view one all of them as
one set. Written to OUT, per image ``<stem>``:

- ``<stem>_NOXRayTL_00.png``, ``<stem>_NOXRayTL_01.png``: 8-bit NOCS of both layers
  where the mask probability exceeds the threshold, white elsewhere (the data
  contract's encoding), ``<stem>_Color_01.png``: the peeled colour (not for a run trained with
  ``--no-peel``);
- ``<stem>_maps.npz``: the float maps, ``nocs_00``/``nocs_01``/``peel`` (3, H, W),
  ``mask_00``/``mask_01`` (H, W) probabilities;

and ``union.ply`` (the union of both layers of all views, coloured by the input
image for layer 00 and by the peeled colour for layer 01) and ``cameras.json``
(per image the DLT camera in NOCS space: K, R, centre, reprojection RMS).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from ..geometry import dlt
from .data import MASK_00, MASK_01, NOCS_00, NOCS_01, PEEL, load_image
from .evaluate import THRESHOLD, foreground, predict_views, readout
from .train import load_checkpoint, model_from_checkpoint, pick_device

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def list_images(folder: str | Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def write_ply(path: str | Path, points: np.ndarray, colours: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of (n, 3) points, with (n, 3) colours in [0, 1] if given."""
    points = np.asarray(points, dtype="<f4")
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}",
              "property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header.append("end_header")
    rec = np.empty(len(points), dtype=fields)
    rec["x"], rec["y"], rec["z"] = points.T
    if colours is not None:
        c = np.round(np.clip(colours, 0, 1) * 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c.T
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())


def _png(values: np.ndarray, mask: np.ndarray) -> Image.Image:
    img = np.round(np.clip(values, 0, 1) * 255).astype(np.uint8).transpose(1, 2, 0)
    img[~mask] = 255
    return Image.fromarray(img)


def predict_folder(checkpoint: str | Path, images: str | Path, out: str | Path, threshold: float = THRESHOLD,
                   device: str = "auto") -> dict:
    """Predict, write the files above, return a summary (images, points, files)."""
    paths = list_images(images)
    if not paths:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {images}")
    dev = pick_device(device)
    ckpt = load_checkpoint(checkpoint, dev)
    cfg = ckpt["config"]
    model = model_from_checkpoint(ckpt, dev)
    size = (cfg["width_px"], cfg["height_px"])
    rgb = np.stack([load_image(p, size) for p in paths])
    pred = predict_views(model, cfg["mode"], rgb, dev)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    all_pts, all_cols, cameras = [], [], []
    for path, p, im in zip(paths, pred, rgb):
        fg00 = foreground(p, "00", threshold, cfg["loss"])
        fg01 = foreground(p, "01", threshold, cfg["loss"])
        _png(p[NOCS_00], fg00).save(out / f"{path.stem}_NOXRayTL_00.png")
        _png(p[NOCS_01], fg01).save(out / f"{path.stem}_NOXRayTL_01.png")
        if cfg.get("peel", True):  # a run trained without the peeled colour has no colour to give
            _png(p[PEEL], fg01).save(out / f"{path.stem}_Color_01.png")
        np.savez_compressed(out / f"{path.stem}_maps.npz", nocs_00=p[NOCS_00], nocs_01=p[NOCS_01],
                            peel=p[PEEL], mask_00=p[MASK_00], mask_01=p[MASK_01])
        pts, cols = readout(p, threshold, cfg["loss"], colours=im)
        all_pts.append(pts)
        all_cols.append(cols)
        cam = dlt.camera_from_map(p[NOCS_00], fg00)
        cameras.append({"image": path.name, **({"K": cam["K"].tolist(), "R": cam["R"].tolist(),
                                                "centre": cam["C"].tolist(), "P": cam["P"].tolist(),
                                                "rms_px": cam["rms_px"], "inliers": cam["inliers"],
                                                "pixels": cam["pixels"]} if cam else {"error": "too few pixels"})})
    points, colours = np.concatenate(all_pts), np.concatenate(all_cols)
    write_ply(out / "union.ply", points, colours)
    (out / "cameras.json").write_text(json.dumps({
        "space": "NOCS (canonical, bounding-box diagonal 1); pixel centres at integers; "
                 f"image size {size[0]}x{size[1]}", "cameras": cameras}, indent=1) + "\n")
    return {"images": len(paths), "points": int(len(points)), "out": str(out), "mode": cfg["mode"],
            "size": list(size)}
