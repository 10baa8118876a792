"""Driver of the Table 2 ablations (docs/experiments/table2.md): train one run, or evaluate
runs against the single-view union on the same test split.

    python docs/experiments/table2_runs.py train NAME DATA key=value ...   # TrainConfig fields
    python docs/experiments/table2_runs.py eval DATA OUT.json RUN[@EPOCH] ...

``train`` writes RUNS/NAME (``RUNS`` = $TABLE2_RUNS or /tmp/exp15/runs) and keeps a copy of the
checkpoint after every epoch listed in ``snapshots=a,b,c`` (RUNS/NAME/ep<N>.pt), so the gap can
be measured against training length from one run (training is deterministic in (seed, epoch),
so the snapshot after epoch N is the run trained to N). Defaults: cars, 32x24, width x0.25,
lr 1e-3, no progress bar, one torch thread. ``eval``: Chamfer x100 (reference: the ground-truth union of all views), no
cameras; per model the mean, and for every model after the first the paired difference to the
first (mean and standard error over the test instances).

Run it niced from the repository root: ``nice -n 19 .venv/bin/python docs/experiments/table2_runs.py``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from shapenetcoco.model import evaluate, train

# one thread: on the 2 shared cores, 2 threads under load ran 3-7x slower per step (54 vs 371 ms)
torch.set_num_threads(int(os.environ.get("TABLE2_THREADS", "1")))

RUNS = Path(os.environ.get("TABLE2_RUNS", "/tmp/exp15/runs"))


def _value(field, text: str):
    if text == "None":
        return None
    kind = str(field.type)
    if "bool" in kind:
        return text.lower() in ("1", "true", "yes")
    if "int" in kind:
        return int(text)
    if "float" in kind:
        return float(text)
    return text


def do_train(name: str, data: str, args: list[str]) -> None:
    kinds = {f.name: f for f in fields(train.TrainConfig)}
    kw = dict(category="cars", width_px=32, height_px=24, width=0.25, lr=1e-3, progress=False)
    snapshots: list[int] = []
    for a in args:
        k, v = a.split("=", 1)
        if k == "snapshots":
            snapshots = [int(x) for x in v.split(",")]
        else:
            kw[k] = _value(kinds[k], v)
    out = RUNS / name
    epochs = kw.pop("epochs", 10)
    stages = sorted({e for e in snapshots if e < epochs} | {epochs})
    t0 = time.time()
    for e in stages:
        cfg = train.TrainConfig(data=data, out=str(out), epochs=e, **kw)
        done = train.load_checkpoint(out)["epoch"] if (out / train.CHECKPOINT).exists() else 0
        if done > e or (done == e and e != epochs):
            if done == e and e in snapshots and not (out / f"ep{e}.pt").exists():
                shutil.copyfile(out / train.CHECKPOINT, out / f"ep{e}.pt")
            continue                  # resumed with a larger epochs: earlier stages are done
        train.train(cfg, echo=lambda s: print(f"[{name}] {s}", flush=True))
        if e in snapshots:
            shutil.copyfile(out / train.CHECKPOINT, out / f"ep{e}.pt")
    hist = train.load_checkpoint(out)["history"]
    record = {"name": name, "config": {**kw, "epochs": epochs}, "snapshots": snapshots,
              "train_seconds": round(sum(h["seconds"] for h in hist), 1),
              "wall_seconds_this_call": round(time.time() - t0, 1),
              "final": {k: hist[-1][k]["loss"] for k in ("train", "val") if k in hist[-1]}}
    with open(RUNS / "runs.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")
    print(json.dumps(record))


def _path(spec: str) -> Path:
    name, _, epoch = spec.partition("@")
    return RUNS / name / (f"ep{epoch}.pt" if epoch else train.CHECKPOINT)


def do_eval(data: str, out_json: str, specs: list[str], counts=(1, 2, 3, 5)) -> None:
    t0 = time.time()
    res = evaluate.evaluate(data, [_path(s) for s in specs], counts=counts, cameras=False, echo=print)
    res["specs"] = specs
    res["eval_seconds"] = round(time.time() - t0, 1)
    base = res["models"][0]["per_instance"]
    lines = [f"{'model':<40}" + "".join(f"{k:>9}" for k in counts)]
    for spec, row in zip(specs, res["models"]):
        lines.append(f"{spec:<40}" + "".join(f"{row['chamfer_x100'][str(k)]:>9.4f}" for k in counts))
    gaps = {}
    for spec, row in zip(specs[1:], res["models"][1:]):
        g = {}
        for k in counts:
            d = [r[str(k)] - b[str(k)] for r, b in zip(row["per_instance"], base)
                 if math.isfinite(r.get(str(k), math.nan)) and math.isfinite(b.get(str(k), math.nan))]
            g[str(k)] = [float(np.mean(d)), float(np.std(d, ddof=1) / math.sqrt(len(d)))]
        gaps[spec] = g
        lines.append(f"{'  - ' + specs[0]:<40}" + "".join(f"{g[str(k)][0]:>+9.4f}" for k in counts))
        lines.append(f"{'    (s.e.)':<40}" + "".join(f"{g[str(k)][1]:>9.4f}" for k in counts))
    lines.append(f"{'ground truth, k views':<40}" +
                 "".join(f"{res['ground_truth']['chamfer_x100'][str(k)]:>9.4f}" for k in counts))
    res["paired_difference_to_first"] = gaps
    evaluate.save(res, out_json)
    print("\n".join(lines))
    print(f"({res['instances']} test instances, {res['eval_seconds']} s)")


if __name__ == "__main__":
    cmd = sys.argv[1]
    if cmd == "train":
        do_train(sys.argv[2], sys.argv[3], sys.argv[4:])
    elif cmd == "eval":
        do_eval(sys.argv[2], sys.argv[3], sys.argv[4:])
    else:
        sys.exit(__doc__)
