"""Texture references of OBJ files: keep what is safe to read, drop the rest with a warning.

An MTL may name textures that are missing, absolute (``/etc/...``), outside the
model's folder (``../../``), corrupt, or gigantic. Blender would show missing
ones as magenta and read whatever a path points at; instead each bad map line
is dropped (the material keeps its plain colour), and the OBJ is imported
through a sanitised copy of its MTL files.
"""

from __future__ import annotations

import re
from pathlib import Path

MAP_KEYS = {"map_kd", "map_ka", "map_ks", "map_ke", "map_ns", "map_d", "map_bump", "bump", "disp",
            "decal", "refl", "norm", "map_pr", "map_pm", "map_ps"}
MAX_TEXTURE_PIXELS = 64_000_000
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def texture_path(rest: str) -> str:
    """The file name of a map statement, after its options (``-bm 0.5``, ``-clamp on`` ...)."""
    tokens = rest.split()
    i = 0
    while i < len(tokens) and tokens[i].startswith("-") and not _NUMBER.match(tokens[i]):
        i += 1
        while i < len(tokens) - 1 and (_NUMBER.match(tokens[i]) or tokens[i] in ("on", "off")):
            i += 1
    return " ".join(tokens[i:])


def check_texture(path_text: str, mtl_dir: Path, root: Path) -> tuple[Path | None, str | None]:
    """(resolved path, None) for a usable texture, (None, reason) otherwise."""
    from PIL import Image

    if not path_text:
        return None, "empty texture name"
    raw = Path(path_text.replace("\\", "/"))
    if raw.is_absolute():
        return None, f"absolute texture path {path_text!r} ignored"
    resolved = (mtl_dir / raw).resolve()
    if not resolved.is_relative_to(root.resolve()):
        return None, f"texture {path_text!r} lies outside the model folder {root}; ignored"
    if not resolved.is_file():
        return None, f"texture {path_text!r} is missing"
    try:
        with Image.open(resolved) as im:
            w, h = im.size
            if w * h > MAX_TEXTURE_PIXELS:
                return None, f"texture {path_text!r} is {w}x{h}, over the {MAX_TEXTURE_PIXELS // 10**6} MP budget"
            im.verify()
    except Exception as exc:
        return None, f"texture {path_text!r} is unreadable ({type(exc).__name__})"
    return resolved, None


def mtllibs(obj: Path) -> list[str]:
    """MTL file names referenced by an OBJ (``mtllib a.mtl b.mtl``)."""
    names = []
    with open(obj, "rb") as f:
        for raw in f:
            if raw.startswith(b"mtllib"):
                names += raw[6:].decode("utf-8", "replace").split()
    return names


def sanitise(obj: Path, root: Path, work: Path) -> tuple[Path, list[str]]:
    """(OBJ to import, warnings). Returns ``obj`` itself when every texture is fine."""
    warnings, fixed_mtls = [], {}
    for name in mtllibs(obj):
        mtl = (obj.parent / name)
        if not mtl.resolve().is_relative_to(root.resolve()) or not mtl.is_file():
            warnings.append(f"material library {name!r} is missing or outside the model folder; ignored")
            fixed_mtls[name] = None
            continue
        lines = []
        for line in mtl.read_text(errors="replace").splitlines():
            parts = line.strip().split(None, 1)
            if parts and parts[0].lower() in MAP_KEYS and len(parts) == 2:
                resolved, reason = check_texture(texture_path(parts[1]), mtl.parent, root)
                if reason:
                    warnings.append(reason)
                    continue
                line = f"{parts[0]} {resolved}"  # absolute: a sanitised copy lives elsewhere
            lines.append(line)
        fixed_mtls[name] = "\n".join(lines) + "\n"
    if not warnings:
        return obj, []
    out = work / "sanitised"
    out.mkdir(parents=True, exist_ok=True)
    kept = []
    for i, (name, text) in enumerate(fixed_mtls.items()):
        if text is not None:
            (out / f"material{i}.mtl").write_text(text)
            kept.append(f"material{i}.mtl")
    with open(obj, "rb") as src, open(out / "model.obj", "wb") as dst:
        for raw in src:
            if raw.startswith(b"mtllib"):
                if kept:
                    dst.write(("mtllib " + " ".join(kept) + "\n").encode())
                    kept = []
                continue
            dst.write(raw)
    return out / "model.obj", warnings
