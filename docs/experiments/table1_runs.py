"""Driver of the paper's Table 1 (docs/experiments/table1.md) and Table 3 (table3.md) at CPU scale.

    python docs/experiments/table1_runs.py train NAME DATA key=value ...   # TrainConfig fields
    python docs/experiments/table1_runs.py eval1 DATA OUT.json RUN ...      # Table 1: single views
    python docs/experiments/table1_runs.py eval DATA OUT.json RUN ...       # Table 3: k = 2, 3, 5 views

``train`` is table2_runs.py's (RUNS = $TABLE2_RUNS; defaults: 32x24, width x0.25, lr 1e-3, one
torch thread; give ``category=``), with one more key: ``keys_from=OTHER`` trains only on the
training instances that dataset OTHER also holds (two datasets of the same instances, one a
subset of the other: the albedo/shaded pair on the same instances). ``eval1``: every view of every test instance predicted
alone, its Chamfer x100 against the ground-truth union of both layers over all the instance's
views (table2_runs.py's reference), averaged over the instance's views; ``eval``: the first
k = 2, 3, 5 views (multi-view: predicted together). Both give two point sets per prediction:
``pred`` (the paper's: the predicted mask > 0.7) and ``true_mask`` (the predicted NOCS at the
ground-truth masks' pixels); per model the mean over instances, and for each model after the
first the paired difference to the first (mean, standard error, instances finite in both).
Run it niced from the repository root.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import table2_runs  # noqa: E402  (one torch thread, RUNS, train)

from shapenetcoco.geometry import chamfer as ch  # noqa: E402
from shapenetcoco.model import evaluate  # noqa: E402
from shapenetcoco.model.data import MASK_00, MASK_01, NOCS_00, NOCS_01, list_instances, load_view  # noqa: E402
from shapenetcoco.model import train  # noqa: E402
from shapenetcoco.model.train import load_checkpoint, model_from_checkpoint  # noqa: E402


def keep_keys_of(other: str) -> None:
    """Train only on the training instances that dataset ``other`` holds as well."""
    original = train.training_instances

    def filtered(cfg):
        keep = {inst.key for inst in list_instances(other, "train", cfg.category)}
        chosen = [inst for inst in original(cfg) if inst.key in keep]
        print(f"keys_from={other}: {len(chosen)} training instances", flush=True)
        return chosen

    train.training_instances = filtered


def paired(rows: list[dict], base: list[dict], key: str) -> tuple[float, float, int]:
    """Mean and standard error over instances of rows - base (instances finite in both), and their count."""
    d = [r[key] - b[key] for r, b in zip(rows, base) if math.isfinite(r[key]) and math.isfinite(b[key])]
    if len(d) < 2:
        return math.nan, math.nan, len(d)
    return float(np.mean(d)), float(np.std(d, ddof=1) / math.sqrt(len(d))), len(d)


def true_mask_points(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The predicted NOCS of both layers at the ground-truth masks' pixels (clipped to the cube)."""
    pts = [np.clip(pred[nocs][:, target[m] > 0.5].T, 0.0, 1.0) for nocs, m in ((NOCS_00, MASK_00), (NOCS_01, MASK_01))]
    return np.concatenate(pts).astype(np.float64)


def _mean(values):
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def run_eval(data: str, out_json: str, specs: list[str], counts, max_points: int = 8000, seed: int = 0) -> None:
    """Per model and instance: ``pred`` (the paper's metric: points where the predicted mask
    exceeds 0.7, or for the plain L2 where the NOCS is off the background) and ``true_mask``
    (the predicted NOCS at the ground-truth masks' pixels: the NOCS alone, whatever the mask).
    counts None: every view alone (Table 1), averaged over the instance's views; else the first
    k views (single-view: the union; multi-view: predicted together)."""
    t0 = time.time()
    loaded = []
    for spec in specs:
        ckpt = load_checkpoint(table2_runs._path(spec))
        loaded.append((spec, ckpt["config"], model_from_checkpoint(ckpt), ckpt["epoch"]))
    category = loaded[0][1]["category"]
    instances = list_instances(data, "test", category)
    columns = ["1"] if counts is None else [str(k) for k in counts]
    per_model: dict[str, list[dict]] = {spec: [] for spec in specs}
    truth: list[dict] = []
    for inst in instances:
        views = list(inst.indices)
        ref = ch.prune(evaluate.gt_points(inst.folder, views), max_points, seed)
        score = lambda pts: evaluate.chamfer_x100(pts, ref, max_points, seed + 1)  # noqa: E731
        if counts is None:
            truth.append({"1": _mean([score(evaluate.gt_points(inst.folder, [v])) for v in views])})
        else:
            truth.append({str(k): score(evaluate.gt_points(inst.folder, views[:k])) for k in counts})
        for spec, cfg, model, _ in loaded:
            size = (cfg["width_px"], cfg["height_px"])
            items = [load_view(inst.folder, v, size, cfg["source"]) for v in views]
            rgb = np.stack([it["rgb"] for it in items])
            row = {"instance": inst.key}
            if counts is None:
                pred = evaluate.predict_views(model, "single", rgb)
                pairs = [(p, it["target"]) for p, it in zip(pred, items)]
                row["pred_1"] = _mean([score(evaluate.readout(p, evaluate.THRESHOLD, cfg["loss"])) for p, _ in pairs])
                row["true_mask_1"] = _mean([score(true_mask_points(p, t)) for p, t in pairs])
                row["empty_views"] = sum(1 for p, _ in pairs if len(evaluate.readout(p, evaluate.THRESHOLD, cfg["loss"])) == 0)
            else:
                single = evaluate.predict_views(model, "single", rgb) if cfg["mode"] == "single" else None
                for k in counts:
                    pred = single[:k] if single is not None else evaluate.predict_views(model, "multi", rgb[:k])
                    row[f"pred_{k}"] = score(np.concatenate([evaluate.readout(p, evaluate.THRESHOLD, cfg["loss"])
                                                             for p in pred]))
                    row[f"true_mask_{k}"] = score(np.concatenate([true_mask_points(p, it["target"])
                                                                  for p, it in zip(pred, items)]))
            per_model[spec].append(row)
    base = per_model[specs[0]]
    result = {"data": data, "split": "test", "category": category, "instances": len(instances), "specs": specs,
              "metric": "Chamfer x100 against the ground-truth union of both layers over all the instance's views; "
                        + ("each view alone, mean over the instance's views" if counts is None else
                           "the first k views") + "; pred: points at the predicted mask (> 0.7), true_mask: the "
                        "predicted NOCS at the ground-truth masks' pixels",
              "ground_truth": {c: _mean([t[c] for t in truth]) for c in columns}, "models": []}
    head = "".join(f"{f'{m} {c}':>13}" for m in ("pred", "true_mask") for c in columns)
    lines = [f"{'model':<28}{'epoch':>6}{head}"]
    for spec, cfg, _, epoch in loaded:
        rows = per_model[spec]
        entry = {"spec": spec, "epoch": epoch, "loss": cfg["loss"], "peel": cfg.get("peel", True), "data": cfg["data"],
                 "mode": cfg["mode"], "variable": cfg["variable"], "views": cfg["views"], "per_instance": rows}
        for m in ("pred", "true_mask"):
            for c in columns:
                key = f"{m}_{c}"
                entry[key] = _mean([r[key] for r in rows])
                entry[key + "_finite"] = sum(1 for r in rows if math.isfinite(r[key]))
                if spec != specs[0]:
                    entry[key + "_minus_first"] = paired(rows, base, key)
        if counts is None:
            entry["empty_views"] = sum(r["empty_views"] for r in rows)
        result["models"].append(entry)
        lines.append(f"{spec:<28}{epoch:>6}" + "".join(f"{entry[f'{m}_{c}']:>13.4f}" for m in ("pred", "true_mask")
                                                      for c in columns))
        if spec != specs[0]:
            lines.append(f"{'  - ' + specs[0]:<34}" + "".join(
                f"{entry[f'{m}_{c}_minus_first'][0]:>+13.4f}" for m in ("pred", "true_mask") for c in columns))
            lines.append(f"{'    (s.e., n)':<34}" + "".join(
                f"{entry[f'{m}_{c}_minus_first'][1]:>9.4f} {entry[f'{m}_{c}_minus_first'][2]:>3d}"
                for m in ("pred", "true_mask") for c in columns))
    lines.append(f"{'ground truth':<34}" + "".join(f"{result['ground_truth'][c]:>13.4f}" for c in columns))
    result["eval_seconds"] = round(time.time() - t0, 1)
    Path(out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(out_json).write_text(json.dumps(result, indent=1) + "\n")
    print("\n".join(lines))
    print(f"({len(instances)} test instances of {category}, {result['eval_seconds']} s)")


if __name__ == "__main__":
    cmd = sys.argv[1]
    if cmd == "train":
        args = [a for a in sys.argv[4:] if not a.startswith("keys_from=")]
        for a in sys.argv[4:]:
            if a.startswith("keys_from="):
                keep_keys_of(a.split("=", 1)[1])
        table2_runs.do_train(sys.argv[2], sys.argv[3], args)
    elif cmd == "eval1":
        run_eval(sys.argv[2], sys.argv[3], sys.argv[4:], None)
    elif cmd == "eval":
        run_eval(sys.argv[2], sys.argv[3], sys.argv[4:], (2, 3, 5))
    else:
        sys.exit(__doc__)
