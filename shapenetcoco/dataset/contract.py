"""The data contract: the one description of a dataset on disk.

Every writer (``composite``, ``generate``, ``merge``) and every reader (``verify``,
``preview``, ``chamfer``, the reference model's datasets) takes names from here,
so the format lives in one place (README "Data format"; docs/design.md)::

    OUT/
      dataset.json                    FORMAT, generator, variant, seed, config, intrinsics, versions, counts, completion
      manifest.jsonl                  one ManifestRecord per finished instance
      failures.jsonl                  one line per instance that failed in the last run
      README.md, contact_sheet.png    the dataset card (dataset/card.py) and its picture
      splits/{train,val,test}.txt     instance keys, one per line
      sources/<synset>/<model_id>/    meshes the dataset carries (embedded default)
      jobs/<synset>/<model_id>.json   the job each instance was rendered from
      <split>/<synset>/<model_id>/frame_<8-digit view>_<suffix>   the VIEW_FILES

An instance is named by its key ``"<synset>/<model_id>"`` (:func:`instance_key`).
``Layers.exr`` holds the :data:`EXR_LAYERS` (one scanline part, lossless), and with
``--layers K > 1`` also :func:`peel_layers` ``(K)``. Background pixels hold each
layer's ``background`` value.

The entries of OUT (:data:`OUT_ENTRIES`) and the keys of every JSON record
(:data:`DATASET_KEYS`, :data:`MANIFEST_KEYS`, :data:`FAILURE_KEYS`, :data:`CAMERA_JSON_KEYS`,
:data:`POSE_KEYS`) carry their meanings here, as data: ``docs/refs.py`` writes docs/format.md
from them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Mapping

import numpy as np
from ..errors import UserError

FORMAT = "shapenetcoco-v2"
# v1 wrote our camera record into CameraPose.json, and position/rotation in another frame;
# both broke the original authors' code, so v2 moved them (docs/design.md, "Cameras").
OLD_FORMATS = ("shapenetcoco-v1",)
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class JsonKey:
    """One key of a JSON record of the dataset: its ``name``, its ``meaning`` (with units),
    and ``when`` it is written (None: in every record)."""

    name: str
    meaning: str
    when: str | None = None


@dataclass(frozen=True)
class OutEntry:
    """One entry of the OUT folder: its ``path`` relative to OUT (``<...>`` a placeholder, a
    trailing ``/`` a folder) and what it holds."""

    path: str
    meaning: str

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
CARD = "README.md"  # the dataset card (dataset/card.py)
CONTACT_SHEET = "contact_sheet.png"  # the picture the card shows
FOLDERS = (*SPLITS, SPLITS_DIR, SOURCES_DIR, JOBS_DIR, PARTIAL_DIR, LOGS_DIR)
FILES = (DATASET_JSON, MANIFEST, FAILURES, LOCK, CARD, CONTACT_SHEET)
INSTANCE_DIR = "<split>/<synset>/<model_id>/"  # instance_rel(split, key), as a pattern

#: What OUT holds, in the order docs/format.md shows it.
OUT_ENTRIES = (
    OutEntry(DATASET_JSON, "one JSON object (DATASET_KEYS): the format, the generator, the settings that "
             "shaped the data, the versions and the counts; written when a run starts, its counts when it ends"),
    OutEntry(MANIFEST, "one JSON object per line (MANIFEST_KEYS), one line per finished instance, sorted by "
             "instance key when a run ends; an instance is listed only once all its files are in place"),
    OutEntry(FAILURES, "one JSON object per line (FAILURE_KEYS), one per instance that failed in the last "
             "run; empty when none did"),
    OutEntry(CARD, "the dataset card, a Hugging Face dataset card: YAML front matter (licence, size category, "
             "task categories, configs), the counts by split and category, the image size and camera, how the "
             "data was made (an equivalent command, the seed, the versions), the sources and their licences, the "
             "object-coverage histogram, the contact sheet and how to load the data; rewritten with the index "
             "when a run or merge ends, no times or paths of the machine in it; verify checks its counts"),
    OutEntry(CONTACT_SHEET, "the card's picture: view 0 of up to 8 instances (round robin over the categories), "
             "RGB | NOCS 00 | X-NOCS 01 | peeled colour, one row each"),
    OutEntry(f"{SPLITS_DIR}/{{{','.join(SPLITS)}}}.txt", 'the instance keys "<synset>/<model_id>" of each split, '
             "sorted, one per line; the splits are disjoint"),
    OutEntry(f"{SOURCES_DIR}/<synset>/<model_id>/", "the meshes the dataset carries (the embedded default: the "
             "mesh as rendered, model.obj, model.mtl, texture.png); listed in the instance's files"),
    OutEntry(f"{JOBS_DIR}/<synset>/<model_id>.json", "the job the instance was rendered from, every random "
             "choice included (shapenetcoco/pipeline/job.py); listed in the instance's files"),
    OutEntry(INSTANCE_DIR, "one instance: the VIEW_FILES of each view v, frame_<8-digit v>_<suffix>; every "
             "split holds a <synset> folder for every requested category, empty ones included"),
    OutEntry(LOCK, 'held (flock) by the one run writing OUT; holds "pid P on HOST"'),
    OutEntry(f"{PARTIAL_DIR}/", f"instances being built, marked by {PARTIAL_MARK}; removed when a run ends, "
             "never listed"),
    OutEntry(f"{LOGS_DIR}/", "worker logs, timings.jsonl (per instance) and runs.jsonl (per run): how runs "
             "went, not part of the data"),
)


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
#: How the PNG_FILES encode their values (composite.py): 8-bit RGB, rounded.
PNG_ENCODING = ("8-bit RGB; NOXRayTL_*: round(255 * clip(nocs, 0, 1)); Color_*: round(255 * srgb(clip(linear, 0, "
                "1))), Color_00 the premultiplied linear render over the linear background")
VIEW_FILES = (*PNG_FILES, LAYERS, POSE, CAMERA)

CAMERA_CONVENTION = ("OpenCV camera (x right, y down, z forward), K with pixel centres at integers; "
                     "world = the model file's frame; CameraPose.json: see README 'Cameras'")

#: Camera.json, the same keys in every view (composite.camera_record). World = the model
#: file's frame (a --meshes file after --up/--front); lengths in model-file units.
CAMERA_JSON_KEYS = (
    JsonKey("K", "3x3 pinhole intrinsics, pixels; OpenCV: pixel centres at integers"),
    JsonKey("width", "image width, pixels"),
    JsonKey("height", "image height, pixels"),
    JsonKey("world_to_camera", "4x4 rigid transform from the world to the OpenCV camera (x right, y down, "
            "z forward): x_cam = R x_world + t; t in model-file units"),
    JsonKey("camera_to_world", "4x4 inverse of world_to_camera; its last column is the camera centre, "
            "model-file units"),
    JsonKey("nocs", '{"centre": [x, y, z], "diagonal": d}, model-file units: the instance\'s NOCS transform, '
            "nocs = (p - centre) / diagonal + 0.5 (as in its manifest line)"),
    JsonKey("azimuth", "sampled camera azimuth, degrees: 0 looks at the front (-Z) from the front, increasing "
            "counter-clockwise seen from above (+Y)"),
    JsonKey("elevation", "sampled camera elevation above the horizontal plane, degrees"),
    JsonKey("distance", "distance from the camera centre to the bounding-box centre, model-file units"),
    JsonKey("distance_normalised", "the same distance in bounding-box diagonals (distance / diagonal)"),
    JsonKey("background", 'the spec of the view\'s background: {"kind": "white"} for white; a photo '
            '{"kind": "photos" or "skimage", "path", "scale", "u", "v", "flip", ...}; a panorama view '
            '{"kind": "panoramas", "path", "yaw_deg", "pitch_deg", "roll_deg" (degrees), "exposure" (linear '
            'multiplier), "camera": [fx, fy, cx, cy] (pixels)}; path relative to the source folder'),
    JsonKey("lighting", '{"mode": "camera", "lights": n}: n area lights placed in the camera\'s frame; or '
            '{"mode": "environment", "panorama": path, "world_to_panorama": 3x3, "strength": s}: the panorama '
            "lights the object, looked up in direction world_to_panorama @ d for a world direction d, its "
            "linear radiance times s"),
    JsonKey("warnings", "the view's warnings (a list of strings, e.g. skipped photos), empty when none"),
    JsonKey("convention", f'one line, "{CAMERA_CONVENTION}"'),
)
CAMERA_KEYS = tuple(key.name for key in CAMERA_JSON_KEYS)

#: CameraPose.json: exactly these keys, the original X-NOCS readers' convention (cameras.to_unity),
#: with c the camera centre, S = diag(-1, 1, 1), C = diag(1, -1, 1).
POSE_KEYS = (
    JsonKey("position", '{"x", "y", "z"}: S (c - centre) / diagonal, the camera centre in NOCS units around '
            "the bounding-box centre (1 = one diagonal), Unity's left-handed frame"),
    JsonKey("rotation", '{"w", "x", "y", "z"}: unit quaternion of S R_c2w C, the camera-to-world rotation in '
            "Unity's frames (camera y up)"),
)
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
    units: str = field(default="", compare=False)  # what the values measure (docs/format.md)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(f"{self.name}.{c}" for c in self.channels)


RGB, Y, Z = ("R", "G", "B"), ("Y",), ("Z",)
NOCS_UNITS = "NOCS: (p - centre) / diagonal + 0.5, in [0, 1] inside the bounding box"
DEPTH_UNITS = "model-file units"
EXR_NOCS_00 = ExrLayer("nocs_00", RGB, "NOCS of the first hit, in [0, 1]", units=NOCS_UNITS)
EXR_NOCS_01 = ExrLayer("nocs_01", RGB, "NOCS of the last hit (X-NOCS), in [0, 1]", units=NOCS_UNITS)
EXR_MASK_00 = ExrLayer("mask_00", Y, "1 where the pixel centre's ray hits the object, else 0", units="0 or 1")
EXR_MASK_01 = ExrLayer("mask_01", Y, "1 where a last hit exists (equal to mask_00)", units="0 or 1")
EXR_DEPTH_00 = ExrLayer("depth_00", Z, "distance along the optical axis to the first hit, model units",
                        units=DEPTH_UNITS)
EXR_DEPTH_01 = ExrLayer("depth_01", Z, "distance along the optical axis to the last hit, model units",
                        units=DEPTH_UNITS)
EXR_PEEL_01 = ExrLayer("peel_01", RGB, "linear albedo at the last hit", units="linear RGB (not sRGB), [0, 1]")
EXR_HITS = ExrLayer("hits", Y, "number of ray intersections (an integer >= 1 inside the mask)", units="count")
EXR_LAYERS = (EXR_NOCS_00, EXR_NOCS_01, EXR_MASK_00, EXR_MASK_01, EXR_DEPTH_00, EXR_DEPTH_01,
              EXR_PEEL_01, EXR_HITS)
EXR_CHANNELS = tuple(c for layer in EXR_LAYERS for c in layer.channel_names)
#: How Layers.exr is stored (exr.write_channels) and what its pixels are.
EXR_STORAGE = ("one scanline part, ZIP compression (lossless), float32 channels (--half: half floats); each "
               "pixel is the ray through the pixel centre (one sample)")


def peel_layers(k: int) -> tuple[ExrLayer, ExrLayer]:
    """The optional layer-``k`` maps (``--layers K > 1``): ``nocs_k<k>`` and ``depth_k<k>``."""
    return (ExrLayer(f"nocs_k{k}", RGB, f"NOCS of intersection {k} (0 = first)", units=NOCS_UNITS),
            ExrLayer(f"depth_k{k}", Z, f"depth of intersection {k}, model units", units=DEPTH_UNITS))


def stack(channels: Mapping[str, np.ndarray], layer: ExrLayer | str) -> np.ndarray:
    """(H, W, n) float array of a layer's channels (n = 3 for RGB layers, 1 otherwise)."""
    names = layer.channel_names if isinstance(layer, ExrLayer) else tuple(f"{layer}.{c}" for c in RGB)
    return np.stack([channels[n] for n in names], axis=-1)


def unstack(layer: ExrLayer, array: np.ndarray) -> dict[str, np.ndarray]:
    """``{channel name: (H, W)}`` of an (H, W) or (H, W, n) array."""
    if array.ndim == 2:
        return {layer.channel_names[0]: array}
    return {name: array[..., i] for i, name in enumerate(layer.channel_names)}


# ---------------------------------------------------------------- JSON records
#
# The records beside the instances (build.build_instance, Generator.fail,
# driver.dataset_record, out.write_index). A key with a ``when`` is written only then.

#: How every JSON file of the dataset is written (json.dumps with sort_keys).
JSON_STYLE = ("keys sorted, ASCII (non-ASCII characters escaped); dataset.json, Camera.json, CameraPose.json and "
              "the jobs indented by one space, the .jsonl files one object per line")
OWN_CATEGORY = "the category is not in manifests/categories.json"
SOURCE_MEANING = ('where the mesh came from, its root as given on the command line and its path below it '
                  '(POSIX): {"kind": "meshes", "root", "path", "up", "front"} (the file\'s axes); {"kind": '
                  '"bop", "root", "path", "up", "front", "object_id", "units": "mm"}; {"kind": "shapenet", '
                  '"root", "path", "version": "v1" or "v2"}; {"procedural": [category, index, seed]}; a bare '
                  "absolute path in records made by hand or before roots were recorded")

#: A manifest.jsonl line (a ManifestRecord), one per finished instance.
MANIFEST_KEYS = (
    JsonKey("split", f"the instance's split: {', '.join(SPLITS)}"),
    JsonKey("category", "the category's name (manifests/categories.json, --categories-file or --category)"),
    JsonKey("synset", "the category's folder: a ShapeNet synset (WordNet offset), or a slug of a name "
            "outside manifests/categories.json"),
    JsonKey("model_id", "the instance's id within its category folder (the ShapeNet model id; for --meshes "
            "the file's path below the folder without suffix, / as _; obj_NNNNNN for BOP)"),
    JsonKey("views", "the number of views (int): view indices 0 .. views - 1"),
    JsonKey("source", SOURCE_MEANING),
    JsonKey("nocs", '{"centre": [x, y, z], "diagonal": d}, model-file units: centre and diagonal of the tight '
            "bounding box of the mesh's face vertices, in the model file's axes (a --meshes or --bop file "
            "after --up/--front); nocs = (p - centre) / diagonal + 0.5"),
    JsonKey("faces", "the number of triangles of the mesh as rendered (int)"),
    JsonKey("files", '{path relative to OUT: {"sha256": hex digest, "bytes": size in bytes}} of every view '
            "file, the job file and the carried sources"),
    JsonKey("warnings", "the mesh's warnings (a list of strings: dropped textures, a size its dataset "
            "contradicts, ...), source roots as given", when="the mesh had warnings"),
    JsonKey("id_kind", 'what "synset" is: "synset" (a WordNet offset, NAME=SYNSET) or "slug" (of the name)',
            when=OWN_CATEGORY),
)
MANIFEST_FIELDS = tuple(key.name for key in MANIFEST_KEYS if key.when is None)

#: A failures.jsonl line, one per instance that failed in the last run.
FAILURE_KEYS = (
    JsonKey("synset", "as in the manifest"),
    JsonKey("model_id", "as in the manifest"),
    JsonKey("category", "as in the manifest"),
    JsonKey("source", "as in the manifest"),
    JsonKey("reason", "one line: why the instance failed (the mesh error, a Blender worker crash or timeout, "
            "or the exception's type and text), source roots as given"),
    JsonKey("id_kind", "as in the manifest", when=OWN_CATEGORY),
)

#: dataset.json.
DATASET_KEYS = (
    JsonKey("format", f'the format of the dataset, "{FORMAT}"; a run resumes only its own format'),
    JsonKey("generator", '{"name": "shapenetcoco", "version"}: the package that wrote the dataset'),
    JsonKey("variant", 'the preset the settings start from (manifests/variants/<variant>.json): "coco" or '
            '"plain"'),
    JsonKey("seed", "the seed of every random choice (int): the same inputs and seed give the same files"),
    JsonKey("intrinsics", '{"width", "height", "fx", "fy", "cx", "cy", "K"}: the pinhole camera of every view, '
            "pixels (OpenCV: pixel centres at integers; K 3x3)"),
    JsonKey("config", "every field of RenderSettings (shapenetcoco/pipeline/settings.py): angles in degrees, "
            "the camera in pixels, distance in bounding-box diagonals, the mesh source, split and background "
            "source as given on the command line; a run resumes only the same config"),
    JsonKey("versions", "the versions of shapenetcoco, python, platform, bpy, numpy, trimesh, OpenEXR and "
            "pillow that wrote it (null: not installed); merge --mixed-versions of shards made by other versions "
            'adds "shards": [{"generator", "versions", "instances"}], one per shard in the order given'),
    JsonKey("counts", '{"instances", "views", "per_split": {split: instances}, "per_category": {category: '
            "instances}} of the manifest; {} until the first run ends"),
    JsonKey("completion", '{"planned", "made", "failed", "state", "reason"}: the instances the last run '
            'planned, how many of them are listed and how many failed; state "running" from its start until '
            'it ends (a killed run leaves it), then "finished" (all planned made) or "incomplete" with its '
            'reason (merge: the sum of its shards\'); verify names an unfinished dataset; {} only before '
            'the first run begins'),
    JsonKey("categories", '{category: {"synset", "id_kind"}}: the folder and what it is, of each such '
            "category listed", when="a listed category is not in manifests/categories.json"),
)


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
