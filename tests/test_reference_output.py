"""The output of a fixed small run is pinned: a change that moves a pixel, a number in a
camera file or a byte of a job must update ``fixtures/reference_output.json`` on purpose
(``SHAPENETCOCO_UPDATE_REFERENCE=1 pytest tests/test_reference_output.py``) and say why in
its commit. Blender versions render differently, so each bpy version (3.11: 5.0.1, 3.13:
5.3.x) has its own pinned set.

Floating point differs in its last bits between CPUs with other instruction sets (AVX-512
against AVX2: 18 or 19 of the 84 files differ, camera numbers a few ulps apart, ``-0.000000`` for
``0.000000`` in an OBJ, maps in their last bits), so each set holds

* ``exact``: sha256 of every file, one entry per CPU instruction set it was made on: on
  such a CPU every file must be equal byte for byte;
* ``portable``: what must hold on any CPU: JSON numbers and OBJ/MTL tokens equal after
  rounding (9 decimals, then 6 significant digits), the manifest without its files'
  hashes; every image the same size and channels, with the channel means of each block of
  a 4 x 4 grid within 2 levels (PNG; 4 for the shaded ``Color_00``) or 1.2 % (EXR, with
  the share of finite values); other files byte for byte. A CPU without an ``exact`` entry
  is held to this.

Re-pinning on a CPU adds or replaces its own ``exact`` entry; when that changes its own
pinned bytes, or a first pin on a CPU does not hold the old portable summary (a deliberate
change either way), the entries of other CPUs are dropped as stale.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from importlib import metadata
from pathlib import Path

import pytest
import numpy as np
from PIL import Image

from conftest import run_cli
from shapenetcoco.dataset.exr import read_channels

FIXTURE = Path(__file__).parent / "fixtures" / "reference_output.json"
COMMON = ["--limit", "1", "--views", "2", "--width", "64", "--height", "48", "--samples", "4",
          "--seed", "11", "--no-progress", "--workers", "1"]
RUNS = {
    "coco": ["--categories", "cars,chairs"],
    "plain": ["--variant", "plain", "--categories", "airplanes,chairs"],
}
#: portable summaries of images: means over GRID x GRID blocks, within these tolerances (a
#: pixel of a 16x12 block moves its mean by 1/192 of its value: a few such ulp-made flips
#: pass, a shift, flip or offset of the object does not)
GRID = 4
PNG_TOLERANCE = {False: 2.0, True: 4.0}  # 8-bit levels; True: the shaded, denoised Color_00
EXR_TOLERANCE = 0.012                      # of max(1, |value|)
SKIP = {"dataset.json", ".lock"}  # dataset.json records the platform and versions: its config is pinned


def cpu_isa() -> list[str]:
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return []
    return sorted(f for f in flags.split(":", 1)[1].split() if f.startswith(("avx", "sse4", "fma")))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def output_files(out: Path) -> list[tuple[str, Path]]:
    return [(path.relative_to(out).as_posix(), path) for path in sorted(out.rglob("*"))
            if path.is_file() and path.relative_to(out).as_posix() not in SKIP
            and not path.relative_to(out).as_posix().startswith(".logs/")]


def config_of(out: Path) -> dict:
    return json.loads((out / "dataset.json").read_text())["config"]


def digest(out: Path) -> dict:
    """rel path -> sha256 of every file (dataset.json: its config only)."""
    files = {rel: sha256(path) for rel, path in output_files(out)}
    files["dataset.json#config"] = hashlib.sha256(json.dumps(config_of(out), sort_keys=True).encode()).hexdigest()
    return files


def rounded(value):
    """JSON value with every float rounded to 9 decimals, then 6 significant digits (-0 as 0),
    and the manifest's per-file ``sha256``/``bytes`` left out: what one ulp cannot change."""
    if isinstance(value, float):
        return float(f"{round(value, 9):.6g}") + 0.0
    if isinstance(value, list):
        return [rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items() if k not in ("sha256", "bytes")}
    return value


def text_digest(lines) -> str:
    return hashlib.sha256(json.dumps(list(lines), sort_keys=True).encode()).hexdigest()


def obj_token(token: str):
    try:
        return rounded(float(token))
    except ValueError:
        return token


def portable_summary(rel: str, path: Path) -> dict:
    """What of one file holds on any CPU (module docstring)."""
    suffix = path.suffix.lower()
    if suffix in (".json", ".jsonl"):
        lines = path.read_text().splitlines() if suffix == ".jsonl" else [path.read_text()]
        return {"json": text_digest(rounded(json.loads(line)) for line in lines if line.strip())}
    if suffix in (".obj", ".mtl"):
        return {"tokens": text_digest([obj_token(t) for t in line.split()] for line in path.read_text().splitlines())}
    if suffix == ".png":
        with Image.open(path) as img:
            pixels = np.asarray(img, dtype=np.float64).reshape(img.size[1], img.size[0], -1)
            return {"png": [img.size[0], img.size[1], img.mode], "mean": blocks(pixels).tolist()}
    if suffix == ".exr":
        channels = read_channels(path)
        stats = {}
        for name, data in sorted(channels.items()):
            finite = np.isfinite(data)
            stats[name] = blocks(np.stack([finite, np.where(finite, data, 0.0)], axis=-1)).tolist()
        first = next(iter(channels.values()))
        return {"exr": list(first.shape), "channels": stats}
    return {"sha256": sha256(path)}


def blocks(image: np.ndarray, grid: int = GRID) -> np.ndarray:
    """(grid, grid, C) means of the (H, W, C) ``image`` over a grid x grid partition of it:
    where things are, not just how much of them (a flip or a shift moves them)."""
    h, w = image.shape[:2]
    rows, cols = np.array_split(np.arange(h), grid), np.array_split(np.arange(w), grid)
    means = np.array([[image[r][:, c].reshape(-1, image.shape[2]).mean(axis=0) for c in cols] for r in rows])
    return np.vectorize(lambda v: float(f"{v:.5g}"))(means)  # stored short; far finer than the tolerances


def portable(out: Path) -> dict:
    files = {rel: portable_summary(rel, path) for rel, path in output_files(out)}
    files["dataset.json#config"] = {"json": text_digest([rounded(config_of(out))])}
    return files


def portable_problems(rel: str, have: dict, pinned: dict) -> list[str]:
    """How ``have`` (this CPU's :func:`portable_summary`) differs from the pinned one."""
    if set(have) != set(pinned):
        return [f"{rel}: kind {sorted(have)} != pinned {sorted(pinned)}"]
    if "mean" in pinned:
        if have["png"] != pinned["png"]:
            return [f"{rel}: image {have['png']} != pinned {pinned['png']}"]
        tol = PNG_TOLERANCE[rel.endswith("Color_00.png")]
        worst = float(np.abs(np.subtract(have["mean"], pinned["mean"])).max())
        return [] if worst <= tol else [f"{rel}: a block's channel mean is {worst:.3g} levels off (within {tol})"]
    if "channels" in pinned:
        if have["exr"] != pinned["exr"] or sorted(have["channels"]) != sorted(pinned["channels"]):
            return [f"{rel}: EXR size or channels differ from the pinned ones"]
        problems = []
        for name, stats in pinned["channels"].items():
            ref = np.asarray(stats)
            off = np.abs(np.asarray(have["channels"][name]) - ref) / np.maximum(1.0, np.abs(ref))
            if off.max() > EXR_TOLERANCE:
                problems.append(f"{rel}: channel {name}: a block's (finite share, mean) is {off.max():.3g} off "
                                f"(within {EXR_TOLERANCE})")
        return problems
    return [] if have == pinned else [f"{rel}: {next(iter(have.values()))[:12]} != pinned "
                                      f"{next(iter(pinned.values()))[:12]} ({next(iter(pinned))})"]


def update(fixture: dict, bpy: str, got: dict, summaries: dict) -> None:
    """Pin this CPU's output (module docstring: who keeps whose entries)."""
    fixture["args"] = {"common": COMMON, **RUNS}
    entry = fixture["by_bpy"].get(bpy, {})
    if "sha256" in entry:  # the layout before instruction sets were told apart
        entry = {"exact": [{"cpu_isa": entry["cpu_isa"], "sha256": entry["sha256"]}]}
    exact = entry.get("exact", [])
    mine = [e for e in exact if e["cpu_isa"] == cpu_isa()]
    if mine and mine[0]["sha256"] != got:
        exact = []  # this CPU's bytes changed: a deliberate change, the other CPUs' pins are stale
    elif not mine and exact and (not entry.get("portable") or compare(entry["portable"], None, got, summaries)):
        exact = []  # a first pin here that the old summary does not hold: the output itself changed
    others = [e for e in exact if e["cpu_isa"] != cpu_isa()]
    fixture["by_bpy"][bpy] = {"exact": [*others, {"cpu_isa": cpu_isa(), "sha256": got}], "portable": summaries}
    text = json.dumps(fixture, indent=1, sort_keys=True)
    # lists of plain numbers on one line each: a readable diff, a small file
    text = re.sub(r"\[\s*(-?[0-9][-0-9.eE+]*(?:,\s*-?[0-9][-0-9.eE+]*)*)\s*\]",
                  lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text)
    FIXTURE.write_text(text + "\n")


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("reference")
    made = {}
    for name, args in RUNS.items():
        run_cli("generate", root / name, *args, *COMMON, check=0)
        made[name] = root / name
    return made


def compare(portable_pins: dict, exact: dict | None, got: dict, summaries: dict) -> list[str]:
    """Problems of this run's output against the pins: file lists always, then sha256 where
    ``exact`` (this CPU's pin) is given, else the portable summaries."""
    problems = []
    for name, files in portable_pins.items():
        if sorted(summaries[name]) != sorted(files):
            problems.append(f"{name}: file list differs: missing {sorted(set(files) - set(summaries[name]))}, "
                            f"extra {sorted(set(summaries[name]) - set(files))}")
            continue
        if exact is not None:
            if sorted(exact[name]) != sorted(got[name]):
                problems.append(f"{name}: the exact pin lists other files than this run made")
                continue
            problems += [f"{name}/{rel}: sha256 {got[name][rel][:12]} != pinned {expected[:12]}"
                         for rel, expected in exact[name].items() if got[name][rel] != expected]
        else:
            for rel, summary in files.items():
                problems += [f"{name}/{p}" for p in portable_problems(rel, summaries[name][rel], summary)]
    return problems


def test_output_matches_pinned_output(outputs):
    got = {name: digest(out) for name, out in outputs.items()}
    summaries = {name: portable(out) for name, out in outputs.items()}
    bpy = metadata.version("bpy")
    fixture = json.loads(FIXTURE.read_text()) if FIXTURE.exists() else {"by_bpy": {}}
    if os.environ.get("SHAPENETCOCO_UPDATE_REFERENCE"):
        update(fixture, bpy, got, summaries)
    assert fixture["args"] == {"common": COMMON, **RUNS}, "the fixture was made with other arguments"
    if bpy not in fixture["by_bpy"]:
        pytest.skip(f"no output pinned for bpy {bpy} (pinned: {', '.join(fixture['by_bpy'])}); "
                    "pin it with SHAPENETCOCO_UPDATE_REFERENCE=1")
    pinned = fixture["by_bpy"][bpy]
    exact = next((e["sha256"] for e in pinned["exact"] if e["cpu_isa"] == cpu_isa()), None)
    problems = compare(pinned["portable"], exact, got, summaries)
    how = "byte for byte (this CPU's instruction sets are pinned)" if exact is not None else \
        "within float tolerance (no exact pin for this CPU's instruction sets)"
    assert not problems, (f"output changed, compared {how}; if on purpose, rerun with "
                          "SHAPENETCOCO_UPDATE_REFERENCE=1:\n" + "\n".join(problems))


def test_portable_comparison_can_fail(outputs, tmp_path):
    """The tolerant comparison catches what a real change does (a moved number, 64 changed
    pixels, a mirrored image or map) and lets one ulp pass."""
    from shapenetcoco.dataset.exr import write_channels

    out = outputs["plain"]
    rel, path = next((r, p) for r, p in output_files(out) if r.endswith("_Camera.json"))
    pinned = portable_summary(rel, path)
    camera = json.loads(path.read_text())
    moved = tmp_path / "moved_Camera.json"
    moved.write_text(json.dumps(dict(camera, K=[[v * 1.001 for v in row] for row in camera["K"]])))
    assert portable_problems(rel, portable_summary(rel, moved), pinned)
    ulp = tmp_path / "ulp_Camera.json"
    ulp.write_text(json.dumps(dict(camera, K=[[float(np.nextafter(v, 1e9)) for v in row] for row in camera["K"]])))
    assert portable_problems(rel, portable_summary(rel, ulp), pinned) == []
    rel, path = next((r, p) for r, p in output_files(out) if r.endswith("NOXRayTL_00.png"))
    with Image.open(path) as img:
        pixels = np.asarray(img).copy()
    pinned = portable_summary(rel, path)
    for name, changed in (("black", np.where(np.arange(64)[None, :, None] < 8, 0, pixels)),
                          ("mirrored", pixels[:, ::-1])):
        Image.fromarray(np.ascontiguousarray(changed)).save(tmp_path / f"{name}_NOXRayTL_00.png")
        assert portable_problems(rel, portable_summary(rel, tmp_path / f"{name}_NOXRayTL_00.png"), pinned), name
    rel, path = next((r, p) for r, p in output_files(out) if r.endswith("Layers.exr"))
    channels = read_channels(path)
    write_channels(tmp_path / "mirrored_Layers.exr", {k: np.ascontiguousarray(v[:, ::-1]) for k, v in channels.items()})
    assert portable_summary(rel, tmp_path / "mirrored_Layers.exr")["exr"] == list(channels["depth_00.Z"].shape)
    assert portable_problems(rel, portable_summary(rel, tmp_path / "mirrored_Layers.exr"), portable_summary(rel, path))
