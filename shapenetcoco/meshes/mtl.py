"""The materials of an OBJ: its MTL files read the way Blender's importer reads them, turned
into canonical materials (``canonical.CanonMaterial``) whose maps name checked copies.

Which MTL files: every ``mtllib`` line (its whole text is one file name, as Blender reads
it; where no such file exists, each whitespace-separated word is tried) and then, as
Blender does, ``<obj stem>.mtl`` beside the OBJ if it exists. Each must lie inside the model
folder and be a regular file of at most ``textures.MAX_MTL_BYTES``. Statements before any
``newmtl`` are ignored; a material defined twice (or in two files) is one material, later
statements winning, as in Blender. Keywords match in any case.

A map statement's file name is read as Blender reads it: its options (``-o``/``-s`` up to
three numbers, ``-bm`` one number, ``-type`` one word, the unsupported ``-blendu``,
``-blendv``, ``-boost``, ``-cc``, ``-clamp``, ``-imfchan``, ``-texres`` one word, ``-mm`` two,
``-t`` three) are skipped and the rest of the line, trimmed and without surrounding double
quotes, is the name (so ``-o 0 0 0 0 tex.png`` names ``0 tex.png``). Where that file does
not exist, the name with ``\\`` as ``/``, the line's last word and the name's base name
are tried, in that order; the first that exists is the one checked (a path that exists but
fails a check is dropped, never replaced by a guess). Absolute names are never used. Map
options are not carried over; where they change the look (``-o``, ``-s``, ``-bm``,
``-type``) a warning says so.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .canonical import VALUES, CanonMaterial, ParsedObj
from .textures import KEEP, MAX_MTL_BYTES, Rejected, TextureStage, read_contained

MAP_KEYS = {"map_kd": "map_Kd", "map_ks": "map_Ks", "map_ns": "map_Ns", "map_d": "map_d", "refl": "map_refl",
            "map_refl": "map_refl", "map_ke": "map_Ke", "bump": "map_Bump", "map_bump": "map_Bump",
            "map_pr": "map_Pr", "map_pm": "map_Pm", "map_ps": "map_Ps"}
VALUE_KEYS = {k.lower(): k for k in VALUES} | {"tf": "Kt"}
# option -> (most arguments, arguments must be numbers)
OPTIONS = {"-o": (3, True), "-s": (3, True), "-bm": (1, True), "-type": (1, False), "-blendu": (1, False),
           "-blendv": (1, False), "-boost": (1, False), "-cc": (1, False), "-clamp": (1, False),
           "-imfchan": (1, False), "-texres": (1, False), "-mm": (2, False), "-t": (3, False)}
_DEFAULTS = {"-o": 0.0, "-s": 1.0, "-bm": 1.0}
_WS = " \t\r\v\f"
_SPLIT = re.compile(r"[ \t\r\v\f]+")
_NUMBER = re.compile(r"[-+]?((\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|inf|infinity|nan)", re.IGNORECASE)


def _word(text: str) -> tuple[str, str]:
    """(first whitespace-separated word, the text after it)."""
    text = text.lstrip(_WS)
    parts = _SPLIT.split(text, maxsplit=1)
    return parts[0], (parts[1] if len(parts) > 1 else "")


def split_map(rest: str) -> tuple[str, list[list[str]]]:
    """(file name, options) of a map statement's text after its keyword, as Blender reads it."""
    options = []
    while True:
        word, after = _word(rest)
        if word not in OPTIONS:
            break
        count, numeric = OPTIONS[word]
        taken = [word]
        for _ in range(count):
            value, later = _word(after)
            if not value or (numeric and not _NUMBER.fullmatch(value)):
                break
            taken.append(value)
            after = later
        options.append(taken)
        rest = after
    name = rest.strip(_WS)
    if len(name) > 2 and name.startswith('"') and name.endswith('"'):
        name = name[1:-1]
    return name, options


def _looks_changed(options: list[list[str]]) -> list[str]:
    changed = []
    for opt in options:
        if opt[0] == "-type" or (opt[0] in _DEFAULTS and any(float(v) != _DEFAULTS[opt[0]] for v in opt[1:])):
            changed.append(" ".join(opt))
    return changed


def parse_mtl(data: bytes, folder: str, into: dict[bytes, list[tuple[str, str, str]]]) -> None:
    """Add the statements of one MTL file (in ``folder``) to ``into``: material name ->
    [(keyword in lower case, the text after it, the folder its file names start from)]."""
    current = None
    for raw in data.split(b"\n"):
        line = raw.strip(b" \t\r\v\f")
        if not line or line.startswith(b"#"):
            continue
        word, *after = re.split(rb"[ \t\r\v\f]+", line, maxsplit=1)
        rest = after[0] if after else b""
        if word == b"newmtl":
            current = into.setdefault(rest.strip(b" \t\r\v\f"), [])
        elif current is not None:
            current.append((word.decode("ascii", "replace").lower(), os.fsdecode(rest), folder))


def _values(key: str, rest: str) -> tuple[float, ...] | None:
    count, fallback = VALUES[key]
    values = []
    for word in _SPLIT.split(rest.strip(_WS))[:count]:
        if not _NUMBER.fullmatch(word):
            break
        values.append(float(word))
    values += [fallback] * (count - len(values))
    if not all(abs(v) < 3e38 for v in values):  # also refuses NaN
        return None
    return tuple(values)


def _library_paths(obj: Path, names: list[bytes], stage: TextureStage) -> list[tuple[str, str]]:
    """[(label, path)] of the MTL files Blender would read for ``obj``, in its order."""
    found: dict[str, str] = {}
    for raw in names:
        text = os.fsdecode(raw)
        if len(text) > 2 and text.startswith('"') and text.endswith('"'):
            text = text[1:-1]
        whole = os.path.join(obj.parent, text)
        words = [text] if "\0" in text or os.path.lexists(whole) or not _SPLIT.search(text) else _SPLIT.split(text)
        for word in words:
            if os.path.isabs(word):
                stage.warn(f"material library {word!r} is an absolute path; ignored: name it relative to the "
                           "OBJ inside the model folder (its materials render in Blender's default grey)")
            elif word:
                found.setdefault(os.path.normpath(os.path.join(obj.parent, word)), word)
    default = os.path.normpath(obj.with_suffix(".mtl"))
    if os.path.lexists(default):
        found.setdefault(default, os.path.basename(default))
    return [(label, path) for path, label in found.items()]


def _map_file(rest: str, mtl_dir: str) -> tuple[str, str | None, list[list[str]], bool]:
    """(name as written, path to check or None, options, the name was absolute)."""
    name, options = split_map(rest)
    candidates = [name, name.replace("\\", "/")]
    words = _SPLIT.split(rest.strip(_WS))
    if words and words[-1]:
        candidates.append(words[-1].strip('"').replace("\\", "/"))
    candidates.append(candidates[1].rsplit("/", 1)[-1])
    absolute = False
    for text in dict.fromkeys(candidates):
        if not text or "\0" in text:
            continue
        if os.path.isabs(text) or re.match(r"^[A-Za-z]:/", text):
            absolute = True
            continue
        path = os.path.normpath(os.path.join(mtl_dir, text))
        if os.path.lexists(path):
            return name, path, options, absolute
    return name, None, options, absolute


def obj_materials(obj: Path, parsed: ParsedObj, stage: TextureStage) -> list[CanonMaterial]:
    """Canonical materials, one per ``usemtl`` name of ``parsed`` (in its index order)."""
    statements: dict[bytes, list[tuple[str, str, str]]] = {}
    for label, path in _library_paths(obj, parsed.mtllibs, stage):
        try:
            data = read_contained(path, stage.root, MAX_MTL_BYTES)
        except Rejected as exc:
            stage.warn(f"material library {label!r} {exc}; ignored: its materials render in Blender's default "
                       "grey")
            continue
        parse_mtl(data, os.path.dirname(path), statements)
    undefined = [n for n in parsed.material_names if n not in statements]
    if undefined and statements:
        shown = ", ".join(repr(os.fsdecode(n)) for n in undefined[:5]) + (" ..." if len(undefined) > 5 else "")
        stage.warn(f"materials {shown} are used but defined in no MTL; they render in Blender's default grey")
    out = []
    for name in parsed.material_names:
        material = CanonMaterial()
        maps: dict[str, tuple[str, str]] = {}
        for key, rest, folder in statements.get(name, []):
            if key in VALUE_KEYS:
                canonical = VALUE_KEYS[key]
                values = _values(canonical, rest)
                if values is not None:
                    material.values[canonical] = values
            elif key in MAP_KEYS:
                maps[MAP_KEYS[key]] = (rest, folder)
        where = f"material {os.fsdecode(name)!r}"
        for key, (rest, folder) in maps.items():
            label, path, options, absolute = _map_file(rest, folder)
            if not label and path is None:
                stage.warn(f"{key} of {where} names no file; ignored")
                continue
            if path is None:
                if absolute:
                    stage.warn(f"absolute texture path {label!r} ignored ({where}); {KEEP}: textures must "
                               "be relative paths inside the model folder")
                else:
                    stage.drop(label, "is missing", where, "put the image in the model folder or fix the MTL")
                continue
            staged = stage.from_file(label, path, where)
            if staged is None:
                continue
            material.maps[key] = staged
            changed = _looks_changed(options)
            if changed:
                stage.warn(f"texture {label!r} ({where}): map options {' '.join(changed)!r} ignored (the MTL "
                           "Blender reads carries none); bake them into the UVs to keep them")
        out.append(material)
    return out
