"""Evaluation in the paper's Table 2 form, and the camera from predicted NOCS maps by DLT.

For every instance of a split (default ``test``) and every view count k (default
1, 2, 3, 5; counts above the instance's views are skipped):

- single-view network: each view predicted alone, the union of the first k
  views' point clouds;
- multi-view network: the first k views predicted together, their union;

a view's point cloud is the predicted NOCS of both layers at the pixels whose
predicted mask probability exceeds ``threshold`` (0.7), clipped to the NOCS
cube [0, 1]^3 (which can only bring it closer to the truth; a model trained with the
plain L2 loss predicts no mask, its pixels are those whose NOCS is farther
than ``L2_BACKGROUND`` from the background value 0). The reference is the
ground-truth union of both layers over *all* the instance's views, from the
full-resolution ``Layers.exr``; both sets are pruned to ``max_points`` (8000,
seeded) and the 2-way Chamfer distance x100 is averaged over instances. The
row "ground truth, k views" is the union of the true maps of the first k
views against the same reference: what a perfect per-view prediction scores.

Camera: for every view, the normalised DLT on the predicted layer-00 NOCS map
(the single-view prediction, or the multi-view prediction with the most views)
at the network's resolution, decomposed into K, R, C in NOCS space and
compared with the recorded camera (centre error in bounding-box diagonals,
rotation error, relative focal error, reprojection RMS); and the pose with the
true K (DLT on normalised pixels, refined on the reprojection error), which
noisy NOCS points leave far better conditioned than the 11-parameter camera.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ..geometry import chamfer as ch
from ..dataset import contract
from ..geometry import dlt
from ..dataset.points import view_points
from .data import MASK_00, MASK_01, NOCS_00, NOCS_01, PEEL, frame, list_instances, load_view
from .train import load_checkpoint, model_from_checkpoint, pick_device

THRESHOLD = 0.7
COUNTS = (1, 2, 3, 5)
L2_BACKGROUND = 0.25
ROBUST = False


@torch.no_grad()
def predict_views(model, mode: str, rgb: np.ndarray, device="cpu") -> np.ndarray:
    """(V, 3, H, W) images -> (V, 11, H, W) maps with mask channels as probabilities.
    ``single``: each view alone; ``multi``: all V views as one set."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).float().to(device)
    y = model(x) if mode == "single" else model(x[None])[0]
    y = y.clone()
    y[:, MASK_00] = torch.sigmoid(y[:, MASK_00])
    y[:, MASK_01] = torch.sigmoid(y[:, MASK_01])
    return y.cpu().numpy()


def foreground(pred: np.ndarray, layer: str, threshold: float = THRESHOLD, loss: str = "mask-l2") -> np.ndarray:
    """(H, W) bool: the pixels of one layer ('00' or '01') of a (11, H, W) prediction."""
    nocs, m = (NOCS_00, MASK_00) if layer == "00" else (NOCS_01, MASK_01)
    if loss == "l2":
        return np.linalg.norm(pred[nocs], axis=0) > L2_BACKGROUND
    return pred[m] > threshold


def readout(pred: np.ndarray, threshold: float = THRESHOLD, loss: str = "mask-l2",
            colours: np.ndarray | None = None):
    """(n, 3) NOCS points of both layers of one (11, H, W) prediction; with ``colours``
    (3, H, W) input RGB also (n, 3) colours (layer 00: the input, layer 01: the peel)."""
    pts, cols = [], []
    for layer, nocs in (("00", NOCS_00), ("01", NOCS_01)):
        fg = foreground(pred, layer, threshold, loss)
        pts.append(np.clip(pred[nocs][:, fg].T, 0.0, 1.0))
        if colours is not None:
            cols.append((colours if layer == "00" else pred[PEEL])[:, fg].T)
    points = np.concatenate(pts).astype(np.float64)
    if colours is None:
        return points
    return points, np.clip(np.concatenate(cols), 0.0, 1.0)


def gt_points(folder: Path, views: list[int]) -> np.ndarray:
    return np.concatenate([view_points(frame(folder, v, contract.LAYERS)) for v in views])


def chamfer_x100(pred: np.ndarray, ref: np.ndarray, max_points: int, seed: int) -> float:
    if len(pred) == 0:
        return math.nan
    return 100.0 * ch.chamfer(ch.prune(pred, max_points, seed), ref)


def camera_errors(pred_nocs: np.ndarray, mask: np.ndarray, K, world_to_camera, nocs, *, seed=0) -> dict | None:
    """DLT camera of one view against the recorded one; None if too few pixels."""
    K = np.asarray(K, dtype=np.float64)
    est = dlt.camera_from_map(pred_nocs, mask, K=K, robust=ROBUST, seed=seed)
    if est is None:
        return None
    _, R, C = dlt.true_nocs_camera(K, world_to_camera, nocs[:3], float(nocs[3]))
    return {"centre_error": float(np.linalg.norm(est["C"] - C)),
            "rotation_error_deg": dlt.rotation_error_deg(est["R"], R),
            "focal_error_rel": float(abs(est["K"][0, 0] / K[0, 0] - 1.0)),
            "rms_px": est["rms_px"], "inlier_fraction": est["inliers"] / est["pixels"], "front": est["front"],
            "centre_error_known_K": float(np.linalg.norm(est["C_known_K"] - C)),
            "rotation_error_deg_known_K": dlt.rotation_error_deg(est["R_known_K"], R),
            "rms_px_known_K": est["rms_px_known_K"]}


def _summary(records: list[dict]) -> dict:
    if not records:
        return {"views": 0}
    keys = records[0].keys()
    return {"views": len(records), **{f"median_{k}": float(np.median([r[k] for r in records])) for k in keys}}


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def evaluate(data: str | Path, checkpoints: list[str | Path], counts=COUNTS, split: str = "test",
             threshold: float = THRESHOLD, max_points: int = 8000, seed: int = 0, device: str = "auto",
             limit: int | None = None, progress: bool = False, echo=print, cameras: bool = True) -> dict:
    """Chamfer x100 per view count for each checkpoint (and the ground-truth union), and
    the DLT camera errors (unless ``cameras`` is False); the returned dict is what
    ``model eval`` writes as JSON."""
    dev = pick_device(device)
    loaded = []
    for path in checkpoints:
        ckpt = load_checkpoint(path, dev)
        loaded.append((str(path), ckpt["config"], model_from_checkpoint(ckpt, dev), ckpt["epoch"]))
    category = loaded[0][1]["category"]
    try:
        instances = list_instances(data, split, category)
    except ValueError as exc:  # a category of the training data that DATA does not have
        raise FileNotFoundError(f"the checkpoint's category {category!r} is not one of {data}: {exc}") from None
    if limit is not None:
        instances = instances[:limit]
    if not instances:
        raise FileNotFoundError(f"no {split} instances of {category or 'any category'} in {data}")
    counts = sorted({int(k) for k in counts})
    rows = [{"checkpoint": p, "mode": cfg["mode"], "loss": cfg["loss"], "epochs": ep,
             "size": [cfg["width_px"], cfg["height_px"]], "views_trained": cfg["views"],
             "variable": cfg["variable"], "per_instance": [], "cameras": []}
            for p, cfg, _, ep in loaded]
    gt_row = {"per_instance": [], "cameras": []}
    it = instances
    if progress:
        from tqdm import tqdm

        it = tqdm(instances, desc="eval", unit="instance", leave=False, dynamic_ncols=True)
    for n, inst in enumerate(it):
        views = list(inst.indices)
        ks = [k for k in counts if k <= len(views)]
        ref = ch.prune(gt_points(inst.folder, views), max_points, seed)
        gt_row["per_instance"].append({"instance": inst.key, **{
            str(k): chamfer_x100(gt_points(inst.folder, views[:k]), ref, max_points, seed + 1) for k in ks}})
        for r, (_, cfg, model, _) in enumerate(loaded):
            row = rows[r]
            size = (cfg["width_px"], cfg["height_px"])
            items = [load_view(inst.folder, v, size, cfg["source"]) for v in views]
            rgb = np.stack([it_["rgb"] for it_ in items])
            if r == 0 and cameras:      # the DLT on the true maps at the (first) network's resolution
                for item in items:
                    t = item["target"]
                    err = camera_errors(t[NOCS_00], t[MASK_00] > 0.5, item["K"], item["world_to_camera"],
                                        item["nocs"], seed=seed + n)
                    if err is not None:
                        gt_row["cameras"].append(err)
            res = {"instance": inst.key}
            if cfg["mode"] == "single":
                pred = predict_views(model, "single", rgb, dev)
                clouds = [readout(p, threshold, cfg["loss"]) for p in pred]
                for k in ks:
                    res[str(k)] = chamfer_x100(np.concatenate(clouds[:k]), ref, max_points, seed + 1)
            else:
                for k in ks:
                    pred = predict_views(model, "multi", rgb[:k], dev)
                    clouds = [readout(p, threshold, cfg["loss"]) for p in pred]
                    res[str(k)] = chamfer_x100(np.concatenate(clouds), ref, max_points, seed + 1)
                if cameras:
                    pred = predict_views(model, "multi", rgb[:max(ks)], dev) if ks else pred
            row["per_instance"].append(res)
            for j, item in enumerate(items[:len(pred)] if cameras else []):
                fg = foreground(pred[j], "00", threshold, cfg["loss"])
                err = camera_errors(pred[j][NOCS_00], fg, item["K"], item["world_to_camera"], item["nocs"],
                                    seed=seed + n)
                if err is not None:
                    row["cameras"].append(err)
    result = {"data": str(data), "split": split, "category": category, "instances": len(instances),
              "counts": counts, "threshold": threshold, "max_points": max_points, "seed": seed,
              "reference": "union of both ground-truth layers over all views (full-resolution Layers.exr)",
              "models": [], "ground_truth": {}}
    for row in rows:
        per = row["per_instance"]
        row["chamfer_x100"] = {str(k): _mean([r[str(k)] for r in per if str(k) in r]) for k in counts}
        row["empty"] = {str(k): sum(1 for r in per if str(k) in r and not math.isfinite(r[str(k)]))
                        for k in counts}
        row["camera"] = _summary(row.pop("cameras"))
        result["models"].append(row)
    gper = gt_row["per_instance"]
    result["ground_truth"] = {"chamfer_x100": {str(k): _mean([r[str(k)] for r in gper if str(k) in r])
                                               for k in counts}, "per_instance": gper,
                              "camera": _summary(gt_row["cameras"])}
    return result


def _label(row: dict, others: list[dict]) -> str:
    if row["mode"] == "single":
        name = "single-view network + union"
    else:
        name = f"multi-view network ({'1-' if row['variable'] else ''}{row['views_trained']} views)"
    if row["loss"] == "l2":
        name += ", L2 loss"
    if sum(1 for o in others if o["mode"] == row["mode"] and o["loss"] == row["loss"]) > 1:
        name += f" [{Path(row['checkpoint']).parent.name or row['checkpoint']}]"
    return name


def format_table(result: dict) -> str:
    """The paper's Table 2 layout: a row per model, a column per view count."""
    counts = result["counts"]
    labels = [_label(r, result["models"]) for r in result["models"]] + ["ground truth, k views (bound)"]
    w = max(30, *(len(s) for s in labels)) + 2
    head = "".join(f"{f'{k} view' + ('s' if k > 1 else ''):>10}" for k in counts)
    lines = [f"Chamfer distance x100 ({result['split']} split, {result['instances']} instances"
             f"{', ' + result['category'] if result['category'] else ''}; reference: ground-truth union "
             f"of all views; {result['max_points']} points)",
             f"{'model':<{w}}{head}"]

    def cells(values: dict) -> str:
        return "".join(f"{'-' if values.get(str(k)) is None else format(values[str(k)], '.4f'):>10}"
                       for k in counts)

    for label, row in zip(labels, result["models"]):
        lines.append(f"{label:<{w}}{cells(row['chamfer_x100'])}")
    lines.append(f"{labels[-1]:<{w}}{cells(result['ground_truth']['chamfer_x100'])}")
    empty = [(lab, r["empty"]) for lab, r in zip(labels, result["models"]) if any(r["empty"].values())]
    for lab, e in empty:
        lines.append(f"  ({lab}: empty predictions left out: {e})")
    lines.append("")
    lines.append(f"Camera by DLT from the predicted layer-00 NOCS maps (mask > {result['threshold']}), "
                 "medians over views:")
    lines.append(f"{'':<{w}}{'':>7}{'--- DLT (K estimated) ---':>40}{'--- pose with true K ---':>34}")
    lines.append(f"{'model':<{w}}{'views':>7}{'centre':>10}{'rotation':>10}{'focal':>9}{'reproj':>11}"
                 f"{'centre':>10}{'rotation':>10}{'reproj':>11}")
    cam_rows = list(zip(labels, result["models"])) + [("ground-truth maps", result["ground_truth"])]
    for label, row in cam_rows:
        c = row["camera"]
        if not c["views"]:
            lines.append(f"{label:<{w}}{0:>7}")
            continue
        lines.append(f"{label:<{w}}{c['views']:>7}{c['median_centre_error']:>10.4f}"
                     f"{c['median_rotation_error_deg']:>9.2f}d{100 * c['median_focal_error_rel']:>8.1f}%"
                     f"{c['median_rms_px']:>9.2f}px"
                     f"{c['median_centre_error_known_K']:>10.4f}{c['median_rotation_error_deg_known_K']:>9.2f}d"
                     f"{c['median_rms_px_known_K']:>9.2f}px")
    lines.append("(centre error in NOCS units = bounding-box diagonals; rotation in degrees; focal: relative "
                 "error of fx)")
    return "\n".join(lines)


def save(result: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_finite(result), indent=1, allow_nan=False) + "\n")
    tmp.replace(path)


def _finite(x):
    """JSON-ready: numpy scalars to Python, NaN / inf (empty predictions) to null."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
