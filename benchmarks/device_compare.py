"""Seconds per view on each Cycles device, against the CPU in the same run, and whether the
GPU's maps agree with the CPU's.

    python benchmarks/device_compare.py --views 5                 # cpu + every GPU kind Cycles finds
    python benchmarks/device_compare.py --devices cpu,optix --engine eevee

Each device makes the same small dataset (embedded default, same seed, one
worker with every core) with ``shapenetcoco generate --device D``. Printed per
device: the card (``nvidia-smi``), wall seconds per view and the median phases
per view. Against the CPU's files: mask and hit-count agreement over all pixels and the
99th percentile and largest NOCS difference (both layers) where both masks
hold. The maps are exact ray casts on every device, so they must agree up to float
rounding at silhouettes. The RGB differs by sampling noise and is only summarised.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shapenetcoco.dataset.exr import read_channels  # noqa: E402


def gpu_kinds() -> dict:
    probe = subprocess.run([sys.executable, str(ROOT / "blender_scripts" / "devices.py")], capture_output=True,
                           text=True, timeout=300)
    return {k: v for k, v in json.loads(probe.stdout.strip().splitlines()[-1]).items() if v}


def card_names() -> str:
    if not shutil.which("nvidia-smi"):
        return "no nvidia-smi"
    out = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                         capture_output=True, text=True)
    return out.stdout.strip().replace("\n", "; ") or out.stderr.strip()


def make(out: Path, device: str, args) -> dict:
    cmd = [sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), "--limit", str(args.instances),
           "--views", str(args.views), "--width", str(args.width), "--height", str(args.height),
           "--device", device, "--engine", args.engine, "--workers", "1", "--seed", "0", "--no-progress"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"--device {device} failed: {done.stderr.strip()[-400:]}")
    timings = [json.loads(line) for line in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    run = json.loads((out / ".logs" / "runs.jsonl").read_text().splitlines()[-1])
    views = run["views"]
    return {"wall_s_per_view": run["wall_s"] / views, "used": sorted({t["device"] for t in timings}),
            **{k: statistics.median(t[k] / args.views for t in timings) for k in ("rgb", "peel", "peel_last")}}


def agreement(a: Path, b: Path) -> dict:
    """Maps of dataset b against dataset a, over every Layers.exr the two share."""
    mask_same = hits_same = pixels = 0
    nocs_diffs, rgb_diffs = [], []
    for exr_a in sorted(a.glob("*/*/*/*_Layers.exr")):
        exr_b = b / exr_a.relative_to(a)
        ca, cb = read_channels(exr_a), read_channels(exr_b)
        ma, mb = ca["mask_00.Y"] > 0.5, cb["mask_00.Y"] > 0.5
        pixels += ma.size
        mask_same += int((ma == mb).sum())
        hits_same += int((ca["hits.Y"] == cb["hits.Y"]).sum())
        both = ma & mb
        for layer in ("00", "01"):
            nocs_diffs.append(np.max([np.abs(ca[f"nocs_{layer}.{c}"] - cb[f"nocs_{layer}.{c}"])[both] for c in "RGB"],
                                     axis=0))
        from PIL import Image

        png_a = np.asarray(Image.open(str(exr_a).replace("_Layers.exr", "_Color_00.png")), dtype=np.float32)
        png_b = np.asarray(Image.open(str(exr_b).replace("_Layers.exr", "_Color_00.png")), dtype=np.float32)
        rgb_diffs.append(np.abs(png_a - png_b).mean())
    nocs = np.concatenate(nocs_diffs) if nocs_diffs else np.zeros(1)
    return {"mask_agree": mask_same / max(pixels, 1), "hits_agree": hits_same / max(pixels, 1),
            "nocs_p99": float(np.percentile(nocs, 99)), "nocs_max": float(nocs.max()),
            "rgb_mean_abs_8bit": float(np.mean(rgb_diffs)) if rgb_diffs else 0.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", help="comma list (default: cpu and every GPU kind Cycles finds)")
    ap.add_argument("--engine", default="cycles", choices=["cycles", "eevee"])
    ap.add_argument("--instances", type=int, default=1, help="per category (3 categories)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    found = gpu_kinds()
    devices = args.devices.split(",") if args.devices else ["cpu"] + [k.lower() for k in ("OPTIX", "CUDA")
                                                                     if k in found]
    print(f"Cycles finds: {found or 'no GPU'}; cards: {card_names()}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for device in devices:
            results[device] = make(Path(tmp) / device, device, args)
        print(f"\n{args.instances * 3} instances x {args.views} views, {args.width}x{args.height}, RGB by {args.engine}")
        print(f"{'device':8s} {'used':6s} {'wall s/view':>12s} {'rgb':>8s} {'peel':>8s} {'peel_last':>10s} "
              f"{'vs cpu':>8s}")
        for device, r in results.items():
            ratio = results["cpu"]["wall_s_per_view"] / r["wall_s_per_view"] if "cpu" in results else float("nan")
            print(f"{device:8s} {','.join(r['used']):6s} {r['wall_s_per_view']:12.3f} {r['rgb']:8.3f} "
                  f"{r['peel']:8.3f} {r['peel_last']:10.3f} {ratio:7.2f}x")
        if "cpu" in results:
            for device in results:
                if device != "cpu":
                    a = agreement(Path(tmp) / "cpu", Path(tmp) / device)
                    print(f"{device} against cpu: masks agree on {100 * a['mask_agree']:.3f} % of pixels, hit "
                          f"counts on {100 * a['hits_agree']:.3f} %; NOCS difference p99 {a['nocs_p99']:.2e}, "
                          f"max {a['nocs_max']:.2e}; Color_00 mean |difference| {a['rgb_mean_abs_8bit']:.2f} / 255")


if __name__ == "__main__":
    main()
