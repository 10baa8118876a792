"""Peak memory and time of preparing a mesh whose texture is at the pixel budget.

A glTF binary (GLB) with one textured cube: a ``--side`` x ``--side`` grey PNG (8000 x 8000 =
64 MP, :data:`shapenetcoco.meshes.textures.MAX_TEXTURE_PIXELS`, by default) and a non-white
base colour factor, so the texture is checked, copied and multiplied by the factor
(``textures.tint``). Each measurement runs ``meshes.prepare.prepare`` in a fresh Python
process (what the driver does for one instance, without Blender) and reports the process's
peak resident memory (``VmHWM`` of ``/proc/self/status``: the high-water mark of this
program alone; ``ru_maxrss`` would start at the spawning parent's peak, which Linux carries
across ``execve``), its resident memory after the imports (the constant part), the wall seconds of ``prepare`` and the bytes of the
decoded image as uint8 (width x height x 4, RGBA) for scale.

    .venv/bin/python benchmarks/texture_memory.py --side 8000 --mode L

Prints one JSON line per run.
"""

from __future__ import annotations

import argparse
import io
import json
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, sys, time
from pathlib import Path
from shapenetcoco.meshes import prepare
from shapenetcoco.sources.items import MeshItem

def hwm_kb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])

base = hwm_kb()
mesh, work = Path(sys.argv[1]), Path(sys.argv[2])
t0 = time.perf_counter()
result = prepare.prepare(MeshItem("chairs", "03001627", "m", path=mesh, asset_root=mesh.parent), work, None)
seconds = time.perf_counter() - t0
peak = hwm_kb()
print(json.dumps({"seconds": round(seconds, 2), "peak_rss_mb": round(peak / 1024, 1),
                  "after_imports_rss_mb": round(base / 1024, 1), "warnings": list(result.warnings),
                  "staged": sorted(p.name for p in (work / "mesh").glob("tex_*"))}))
"""


def cube_glb(path: Path, image: bytes, factor=(0.8, 0.5, 0.3, 1.0)) -> Path:
    """A GLB of a unit cube (8 vertices, 12 triangles, UVs) whose material's base colour is the
    PNG ``image`` times ``factor`` (linear RGBA)."""
    vertices = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], "<f4")
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7],
                      [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], "<u4")
    uv = np.random.default_rng(0).random((8, 2)).astype("<f4")
    parts = [vertices.tobytes(), uv.tobytes(), faces.tobytes(), image]
    views, blob = [], b""
    for part in parts:
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(part)})
        blob += part + b"\0" * (-len(part) % 4)
    header = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
              "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2,
                                          "material": 0}]}],
              "accessors": [{"bufferView": 0, "componentType": 5126, "count": 8, "type": "VEC3",
                             "min": [0, 0, 0], "max": [1, 1, 1]},
                            {"bufferView": 1, "componentType": 5126, "count": 8, "type": "VEC2"},
                            {"bufferView": 2, "componentType": 5125, "count": 36, "type": "SCALAR"}],
              "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": list(factor),
                                                                      "baseColorTexture": {"index": 0}}}],
              "textures": [{"source": 0}], "images": [{"bufferView": 3, "mimeType": "image/png"}],
              "bufferViews": views, "buffers": [{"byteLength": len(blob)}]}
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    path.write_bytes(struct.pack("<3I", 0x46546C67, 2, 28 + len(text) + len(blob))
                     + struct.pack("<2I", len(text), 0x4E4F534A) + text
                     + struct.pack("<2I", len(blob), 0x004E4942) + blob)
    return path


def grey_png(side: int, mode: str = "L", level: int = 128) -> bytes:
    """A ``side`` x ``side`` PNG of one grey level, in Pillow mode ``mode`` (L, RGB, RGBA)."""
    out = io.BytesIO()
    Image.new(mode, (side, side), (level,) * len(mode) if len(mode) > 1 else level).save(out, format="PNG")
    return out.getvalue()


def measure(mesh: Path, work: Path, timeout: float = 600) -> dict:
    """Prepare ``mesh`` into ``work`` in a fresh interpreter; its JSON report."""
    done = subprocess.run([sys.executable, "-c", CHILD, str(mesh), str(work)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"prepare failed (exit {done.returncode}): {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=8000, help="texture side in pixels (8000: 64 MP)")
    parser.add_argument("--mode", default="L", choices=["L", "RGB", "RGBA"], help="the PNG's Pillow mode")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        mesh = cube_glb(Path(tmp) / "cube.glb", grey_png(args.side, args.mode))
        for i in range(args.repeats):
            report = measure(mesh, Path(tmp) / f"work{i}")
            report.update(side=args.side, mode=args.mode, glb_kb=round(mesh.stat().st_size / 1024, 1),
                          rgba_uint8_mb=round(args.side * args.side * 4 / 2**20, 1))
            print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
