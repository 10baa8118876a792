"""What a mesh source yields: one ``MeshItem`` per instance to render."""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..dataset.contract import instance_key
from ..errors import ArgError

SAFE_ID = re.compile(r"[^A-Za-z0-9._-]+")
MAX_ID = 120


UP_AXES = ("y", "z")
FRONT_AXES = ("-z", "+z", "-x", "+x", "-y", "+y")
DEFAULT_FRONT = {"y": "-z", "z": "-y"}  # ShapeNet v2's frame; Blender's (front view looks along +Y)


def orientation(up: str | None, front: str | None, meshes: bool) -> tuple[str, str] | None:
    """(up, front) of ``--up``/``--front`` for a ``--meshes`` or ``--bop`` source (defaults: y and
    ShapeNet v2's -z; with ``--up z``: -y); None for the other sources, in ShapeNet's frame."""
    if not meshes:
        for arg, value in (("--up", up), ("--front", front)):
            if value is not None:
                raise ArgError(arg, "only for --meshes and --bop (ShapeNet and the embedded default are in "
                               "ShapeNet's frame already)")
        return None
    up = "y" if up is None else str(up).lower().lstrip("+")
    if up not in UP_AXES:
        raise ArgError("--up", f"expected {' or '.join(UP_AXES)}, got {up!r}")
    front = DEFAULT_FRONT[up] if front is None else str(front).lower()
    if front in ("x", "y", "z"):
        front = "+" + front
    if front not in FRONT_AXES:
        raise ArgError("--front", f"expected one of {', '.join(FRONT_AXES)}, got {front!r}")
    if front[1] == up:
        raise ArgError("--front", f"{front} is along --up {up}; the front must be perpendicular to up "
                       f"(e.g. {DEFAULT_FRONT[up]})")
    return up, front


def utf8_name(path: str) -> bool:
    """True when ``path`` (a str from the file system) spells valid UTF-8 (no byte that Python
    kept as a lone surrogate: records and strict JSON readers need UTF-8)."""
    try:
        path.encode("utf-8")
        return True
    except UnicodeEncodeError:
        return False


def shown_path(path: str) -> str:
    """``path`` with each byte that is not UTF-8 written as ``\\xNN``: printable, valid JSON text."""
    return path.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def safe_id(text: str) -> str:
    """A model id usable as one folder name: ASCII letters, digits, ``.``, ``_``, ``-`` (runs of
    anything else become one ``_``), no leading or trailing dot or ``_``, at most 120 characters.

    A text with nothing usable becomes ``model-<8 hex of its sha256>``, and a longer one keeps
    its first 111 characters and ``-<8 hex>``, so such texts do not all end up one id. Distinct
    texts can still meet (``a b`` and ``a_b``): callers that need distinct ids check for that.
    """
    cleaned = SAFE_ID.sub("_", text).strip("._")
    digest = hashlib.sha256(text.encode("utf-8", "surrogateescape")).hexdigest()[:8]
    if not cleaned:
        return f"model-{digest}"
    if len(cleaned) > MAX_ID:
        return f"{cleaned[:MAX_ID - 9]}-{digest}"
    return cleaned


@dataclass(frozen=True)
class MeshItem:
    """One instance: its category, its id, and where its mesh comes from.

    ``path`` is the mesh file for ShapeNet and mesh folders; for the procedural
    source it is None and ``procedural`` holds (category, index, seed). ShapeNet items
    also carry the ``--shapenet`` root they come from and the layout of their model
    folder (``version``: "v1" or "v2"); both are None for other sources. ``path`` and
    ``asset_root`` are absolute (read wherever the build runs); ``given`` is what is recorded.
    """

    category: str
    synset: str
    model_id: str
    path: Path | None = None
    procedural: tuple[str, int, int] | None = field(default=None)
    asset_root: Path | None = None  # textures must lie inside this folder (None: the mesh's folder)
    root: Path | None = None  # ShapeNet: the --shapenet root of the model
    version: str | None = None  # ShapeNet: "v1" or "v2", the layout of the model's folder
    # (the source root as given on the command line, the mesh path below it, POSIX): what the
    # manifest records instead of this machine's absolute paths; None: the absolute path
    given: tuple[str, str] | None = None
    # --meshes: (up, front) axes of the file ("y"/"z", "-z"/"+x"/...), rotated into ShapeNet's
    # frame when the mesh is prepared (meshes.prepare.to_shapenet_frame); None: used as it is
    orientation: tuple[str, str] | None = None
    # a category outside manifests/categories.json: what ``synset`` is, "synset" (a WordNet offset)
    # or "slug" (of the category's name), recorded as the manifest line's "id_kind"; None: the table's
    id_kind: str | None = None
    # (key, value) pairs the manifest's "source" gets besides those of build.source_record, e.g.
    # (("kind", "bop"), ("object_id", 1), ("units", "mm")) for a BOP model (build.source_record)
    source_extra: tuple[tuple[str, object], ...] = ()
    # the size a dataset declares for the mesh, in the file's units: (diameter, (size_x, size_y,
    # size_z) or None, who declares it), e.g. a BOP models_info.json entry; meshes.prepare.prepare warns,
    # naming both, when the file disagrees (a model in metres listed in millimetres). None: unknown
    declared_size: tuple[float, tuple[float, float, float] | None, str] | None = None

    @property
    def key(self) -> str:
        """"<synset>/<model_id>", the name used in splits and the manifest."""
        return instance_key(self.synset, self.model_id)
