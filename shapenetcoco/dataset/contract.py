"""The data contract: the one description of a dataset on disk.

Every writer (``composite``, ``generate``, ``merge``) and every reader (``verify``,
``preview``, ``chamfer``, the reference model's datasets) takes names from here,
so the format lives in one place (README "Data format"; docs/design.md)::

    OUT/
      dataset.json                    FORMAT, generator, variant, seed, config, intrinsics, versions, counts
      manifest.jsonl                  one ManifestRecord per finished instance
      failures.jsonl                  one line per instance that failed in the last run
      splits/{train,val,test}.txt     instance keys, one per line
      sources/<synset>/<model_id>/    meshes the dataset carries (embedded default)
      jobs/<synset>/<model_id>.json   the job each instance was rendered from
      <split>/<synset>/<model_id>/frame_<8-digit view>_<suffix>   the VIEW_FILES

An instance is named by its key ``"<synset>/<model_id>"`` (:func:`instance_key`).
``Layers.exr`` holds the :data:`EXR_LAYERS` (one scanline part, lossless), and with
``--layers K > 1`` also :func:`peel_layers` ``(K)``. Background pixels hold each
layer's ``background`` value.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Mapping

import numpy as np
from ..errors import UserError

FORMAT = "shapenetcoco-v2"
# v1 wrote our camera record into CameraPose.json, and position/rotation in another frame;
# both broke the original authors' code, so v2 moved them (docs/design.md, "Cameras").
OLD_FORMATS = ("shapenetcoco-v1",)
SPLITS = ("train", "val", "test")

# ---------------------------------------------------------------- OUT layout

DATASET_JSON = "dataset.json"
MANIFEST = "manifest.jsonl"
FAILURES = "failures.jsonl"
LOCK = ".lock"
SPLITS_DIR = "splits"
SOURCES_DIR = "sources"
JOBS_DIR = "jobs"
PARTIAL_DIR = ".partial"  # instances being built; never listed
#: Written into OUT/.partial when a run makes it: the record that lets a later run remove it.
PARTIAL_MARK = ".shapenetcoco-partial"
LOGS_DIR = ".logs"
FOLDERS = (*SPLITS, SPLITS_DIR, SOURCES_DIR, JOBS_DIR, PARTIAL_DIR, LOGS_DIR)
FILES = (DATASET_JSON, MANIFEST, FAILURES, LOCK)


def instance_key(synset: str, model_id: str) -> str:
    """``"<synset>/<model_id>"``: the name of an instance in splits, manifests and seeds."""
    return f"{synset}/{model_id}"


def record_key(record: Mapping) -> str:
    """The instance key of a manifest or failure record."""
    return instance_key(record["synset"], record["model_id"])


def instance_rel(split: str, key: str) -> PurePosixPath:
    """``<split>/<synset>/<model_id>``: an instance folder, relative to OUT."""
    return PurePosixPath(split) / key


def source_rel(key: str) -> PurePosixPath:
    return PurePosixPath(SOURCES_DIR) / key


def job_rel(key: str) -> PurePosixPath:
    return PurePosixPath(JOBS_DIR) / f"{key}.json"


def split_list_rel(split: str) -> PurePosixPath:
    return PurePosixPath(SPLITS_DIR) / f"{split}.txt"


def partial_name(key: str) -> str:
    """The folder under ``.partial/`` where an instance is built."""
    return key.replace("/", "_", 1)


# ---------------------------------------------------------------- per-view files


@dataclass(frozen=True)
class ViewFile:
    """One file of a view: ``frame_<8-digit view>_<suffix>``."""

    suffix: str
    meaning: str


COLOR_00 = ViewFile("Color_00.png", "8-bit sRGB: the object over its background")
COLOR_01 = ViewFile("Color_01.png", "8-bit sRGB: peeled colour (albedo at the last hit), white elsewhere")
NOCS_00 = ViewFile("NOXRayTL_00.png", "8-bit NOCS of the first hit, white (255, 255, 255) elsewhere")
NOCS_01 = ViewFile("NOXRayTL_01.png", "8-bit NOCS of the last hit (X-NOCS), white elsewhere")
LAYERS = ViewFile("Layers.exr", "float maps: EXR_LAYERS")
POSE = ViewFile("CameraPose.json", 'exactly {"position": {x, y, z}, "rotation": {w, x, y, z}}, the authors\' '
                "convention (cameras.to_unity)")
# the original loaders glob *CameraPose*, *Color_00*, *Color_01*, *NOXRayTL_0*: no other name may match
CAMERA = ViewFile("Camera.json", "our full camera and view record: CAMERA_KEYS, the same in every view")

PNG_FILES = (COLOR_00, COLOR_01, NOCS_00, NOCS_01)
VIEW_FILES = (*PNG_FILES, LAYERS, POSE, CAMERA)

#: Camera.json: K (3x3, pixels, pixel centres at integers), width and height (pixels),
#: world_to_camera and camera_to_world (4x4, OpenCV camera: x right, y down, z forward;
#: world = the model file's frame), nocs {"centre": [3], "diagonal": d} (model units),
#: the sampled azimuth and elevation (degrees) and distance (model units; and in
#: diagonals: distance_normalised), background (the spec of the view's background,
#: {"kind": "white"} for white), warnings (a list of strings, empty when none) and a
#: one-line convention.
CAMERA_KEYS = ("K", "width", "height", "world_to_camera", "camera_to_world", "nocs", "azimuth", "elevation",
               "distance", "distance_normalised", "background", "lighting", "warnings", "convention")
CAMERA_CONVENTION = ("OpenCV camera (x right, y down, z forward), K with pixel centres at integers; "
                     "world = the model file's frame; CameraPose.json: see README 'Cameras'")
VIEW_SUFFIXES = tuple(f.suffix for f in VIEW_FILES)
FRAME_RE = re.compile(r"^frame_(\d{8})_(.+)$")
WHITE = 255  # the background of the 8-bit maps and of Color_01


def frame_name(index: int, suffix: str) -> str:
    """``frame_<8-digit index>_<suffix>``, e.g. ``frame_00000003_Layers.exr``."""
    return f"frame_{index:08d}_{suffix}"


def frame_path(folder: str | Path, index: int, file: ViewFile | str) -> Path:
    return Path(folder) / frame_name(index, file.suffix if isinstance(file, ViewFile) else file)


def view_files(index: int) -> list[str]:
    """The file names of view ``index``, in VIEW_FILES order."""
    return [frame_name(index, s) for s in VIEW_SUFFIXES]


def parse_frame(name: str) -> tuple[int, str] | None:
    """``(view index, suffix)`` of a frame file name, or None."""
    m = FRAME_RE.match(name)
    return (int(m.group(1)), m.group(2)) if m else None


def view_indices(folder: str | Path, suffix: str | None = None) -> list[int]:
    """Sorted view indices with a ``frame_*`` file in ``folder`` (of ``suffix`` only, if given)."""
    found = set()
    for p in Path(folder).iterdir():
        parsed = parse_frame(p.name)
        if parsed and (suffix is None or parsed[1] == suffix):
            found.add(parsed[0])
    return sorted(found)


# ---------------------------------------------------------------- Layers.exr


@dataclass(frozen=True)
class ExrLayer:
    """A named layer of ``Layers.exr``: channels ``<name>.<c>``, each (H, W) float32 (or half)."""

    name: str
    channels: tuple[str, ...]
    meaning: str
    background: float = 0.0

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(f"{self.name}.{c}" for c in self.channels)


RGB, Y, Z = ("R", "G", "B"), ("Y",), ("Z",)
EXR_NOCS_00 = ExrLayer("nocs_00", RGB, "NOCS of the first hit, in [0, 1]")
EXR_NOCS_01 = ExrLayer("nocs_01", RGB, "NOCS of the last hit (X-NOCS), in [0, 1]")
EXR_MASK_00 = ExrLayer("mask_00", Y, "1 where the pixel centre's ray hits the object, else 0")
EXR_MASK_01 = ExrLayer("mask_01", Y, "1 where a last hit exists (equal to mask_00)")
EXR_DEPTH_00 = ExrLayer("depth_00", Z, "distance along the optical axis to the first hit, model units")
EXR_DEPTH_01 = ExrLayer("depth_01", Z, "distance along the optical axis to the last hit, model units")
EXR_PEEL_01 = ExrLayer("peel_01", RGB, "linear albedo at the last hit")
EXR_HITS = ExrLayer("hits", Y, "number of ray intersections (an integer >= 1 inside the mask)")
EXR_LAYERS = (EXR_NOCS_00, EXR_NOCS_01, EXR_MASK_00, EXR_MASK_01, EXR_DEPTH_00, EXR_DEPTH_01,
              EXR_PEEL_01, EXR_HITS)
EXR_CHANNELS = tuple(c for layer in EXR_LAYERS for c in layer.channel_names)


def peel_layers(k: int) -> tuple[ExrLayer, ExrLayer]:
    """The optional layer-``k`` maps (``--layers K > 1``): ``nocs_k<k>`` and ``depth_k<k>``."""
    return (ExrLayer(f"nocs_k{k}", RGB, f"NOCS of intersection {k} (0 = first)"),
            ExrLayer(f"depth_k{k}", Z, f"depth of intersection {k}, model units"))


def stack(channels: Mapping[str, np.ndarray], layer: ExrLayer | str) -> np.ndarray:
    """(H, W, n) float array of a layer's channels (n = 3 for RGB layers, 1 otherwise)."""
    names = layer.channel_names if isinstance(layer, ExrLayer) else tuple(f"{layer}.{c}" for c in RGB)
    return np.stack([channels[n] for n in names], axis=-1)


def unstack(layer: ExrLayer, array: np.ndarray) -> dict[str, np.ndarray]:
    """``{channel name: (H, W)}`` of an (H, W) or (H, W, n) array."""
    if array.ndim == 2:
        return {layer.channel_names[0]: array}
    return {name: array[..., i] for i, name in enumerate(layer.channel_names)}


# ---------------------------------------------------------------- manifest records
#
# A manifest line (ManifestRecord) is a JSON object with: "split", "category", "synset" (the
# category's folder: a ShapeNet synset, or a slug of a name outside manifests/categories.json),
# "model_id", "views" (int), "source" (where the mesh came from, its root as given on the command
# line and its path below it: {"kind": "meshes", "root", "path", "up", "front"}; {"kind": "bop",
# "root", "path", "up", "front", "object_id", "units": "mm"}; {"kind": "shapenet", "root", "path",
# "version"}; {"procedural": [category, index, seed]}; a bare absolute path in records made by
# hand or before roots were recorded), "nocs" {"centre": [3], "diagonal": d}, "faces" (int),
# "files" {path relative to OUT: {"sha256", "bytes"}}, "warnings" (list) when there were any, and
# "id_kind" ("synset" or "slug": what "synset" is) for a category outside manifests/categories.json.

MANIFEST_FIELDS = ("split", "category", "synset", "model_id", "views", "source", "nocs", "faces", "files")


def instance_files(split: str, key: str, views: int) -> list[str]:
    """Paths, relative to OUT, of every view file of an instance with ``views`` views."""
    folder = instance_rel(split, key)
    return [str(folder / name) for i in range(views) for name in view_files(i)]


def channel(channels: Mapping[str, np.ndarray], layer: ExrLayer) -> np.ndarray:
    """(H, W) array of a one-channel layer (masks, depths, hits)."""
    (name,) = layer.channel_names
    return channels[name]


class UnsafePath(UserError, ValueError):
    """A path read from a file (a manifest key, a job, a split list) that is not a plain
    relative path inside its root."""


def inside(root: str | Path, rel: str) -> Path:
    """``root / rel`` for a path read from a file, checked as data: a non-empty relative
    POSIX path with no ``..``, no empty or ``.`` parts, no NUL, whose resolved target
    (symlinks followed) stays inside ``root``. Raises :class:`UnsafePath` otherwise;
    nothing is opened."""
    if not isinstance(rel, str) or not rel or "\x00" in rel or "\\" in rel:
        raise UnsafePath(f"{rel!r} is not a plain relative path")
    parts = rel.split("/")
    if any(p in ("..", ".", "") for p in parts):
        raise UnsafePath(f"{rel!r} is not a plain relative path inside {root}")
    root = Path(root)
    path = root.joinpath(*parts)
    try:
        resolved, base = path.resolve(), root.resolve()
    except (OSError, RuntimeError) as exc:  # a symlink loop
        raise UnsafePath(f"{rel!r} cannot be resolved inside {root}: {exc}") from None
    if not resolved.is_relative_to(base):
        raise UnsafePath(f"{rel!r} leads out of {root} (to {resolved})")
    return path


def instance_paths(record: Mapping) -> list[str]:
    """The file keys of a manifest record, each checked as data: a plain relative path that
    belongs to this instance (its folder, its sources, its job). Raises UnsafePath."""
    try:
        synset, model_id, split = str(record["synset"]), str(record["model_id"]), str(record["split"])
        files = record["files"]
    except (KeyError, TypeError) as exc:
        raise UnsafePath(f"manifest record lacks {exc}") from None
    if split not in SPLITS or not isinstance(files, dict):
        raise UnsafePath(f"manifest record of {synset}/{model_id} has split {split!r} or no files")
    for part in (synset, model_id):
        if not part or "/" in part or part in (".", "..") or "\x00" in part or "\\" in part:
            raise UnsafePath(f"{part!r} is not a plain synset or model id")
    key = instance_key(synset, model_id)
    owned = (f"{instance_rel(split, key)}/", f"{source_rel(key)}/")
    for rel in files:
        if not isinstance(rel, str) or not (rel.startswith(owned) or rel == str(job_rel(key))):
            raise UnsafePath(f"{rel!r} is not a file of instance {key}")
        if any(p in ("..", ".", "") for p in rel.split("/")) or "\x00" in rel or "\\" in rel:
            raise UnsafePath(f"{rel!r} is not a plain relative path")
    return list(files)


# ---------------------------------------------------------------- object coordinates


def load_view(folder: str | Path, index: int) -> dict:
    """One view's ``Layers.exr`` channels and ``Camera.json`` record:
    ``{"layers": {channel: (H, W) float32}, "camera": dict}``."""
    import json

    from .exr import read_channels

    return {"layers": read_channels(frame_path(folder, index, LAYERS)),
            "camera": json.loads(frame_path(folder, index, CAMERA).read_text())}


def object_coordinates(view: Mapping, hit: str = "first") -> np.ndarray:
    """The model-space coordinate map of a view: ``(H, W, 3)`` float64 in mesh units.

    ``view`` is :func:`load_view`'s dict. NOCS is ``(p - centre) / diagonal + 0.5`` with the
    ``nocs`` centre and diagonal recorded in ``Camera.json``, so ``p = (nocs - 0.5) *
    diagonal + centre`` is the point of the model file (in the frame the cameras use, the
    file's own) that the pixel centre's ray hits first (``hit="first"``, ``nocs_00``) or
    last (``hit="last"``, ``nocs_01``); exact to the float32 storage of the NOCS values.
    NaN where the ray misses the object.
    """
    layer, mask = {"first": (EXR_NOCS_00, EXR_MASK_00), "last": (EXR_NOCS_01, EXR_MASK_01)}[hit]
    nocs = stack(view["layers"], layer).astype(np.float64)
    frame = view["camera"]["nocs"]
    points = (nocs - 0.5) * float(frame["diagonal"]) + np.asarray(frame["centre"], dtype=np.float64)
    points[channel(view["layers"], mask) < 0.5] = np.nan
    return points
