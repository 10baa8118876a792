"""The reading API: a dataset, its instances and their views, as numpy arrays.

::

    import shapenetcoco
    ds = shapenetcoco.open_dataset("OUT")        # the instances manifest.jsonl lists
    len(ds); inst = ds[0]; ds["02958343/<model_id>"]
    ds.instances(split="train", category="cars")
    inst.key, inst.split, inst.category, inst.synset, inst.model_id, inst.n_views
    v = inst.view(0)                             # a View: a mapping of named arrays, read lazily
    v["rgb"]                                     # (H, W, 3) uint8, Color_00.png
    v["nocs_00"], v["nocs_01"], v["peel_01"]     # (H, W, 3) float32, Layers.exr
    v["mask_00"], v["depth_00"], v["hits"]       # (H, W) float32
    v.K, v.world_to_camera, v.camera             # (3, 3), (4, 4) float64, the Camera.json record
    for v in ds.views(split="val"): ...

Names are the data contract's (``contract.py``, docs/format.md): ``rgb`` is ``Color_00.png``,
``Color_01``, ``NOXRayTL_00`` and ``NOXRayTL_01`` the other PNGs ((H, W, 3) uint8, as stored),
and every layer of ``Layers.exr`` by its name (``nocs_00`` ... ``hits``, and ``nocs_k<k>`` /
``depth_k<k>`` of a dataset made with ``--layers K > 1``), float32 as stored (a ``--half``
dataset's half floats widened exactly). A view reads ``Layers.exr`` once, on the first layer
asked for, and each PNG when it is asked for.

Only what ``manifest.jsonl`` lists is read, so a dataset that is still being generated can be
read: an instance is listed once all its files are in place, a torn last line is skipped, and
:meth:`Dataset.refresh` reads the manifest again. The formats this version reads are
:data:`READABLE_FORMATS`: v2 (``Camera.json`` beside the authors' ``CameraPose.json``) and
v1, whose ``CameraPose.json`` held the whole camera record. Paths read from the manifest are
data: one that leads out of the dataset is refused (:class:`DatasetError`), never opened.
This module needs numpy, Pillow and OpenEXR only (no torch).
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from ..errors import UserError
from . import contract
from . import manifest as mf
from .jsonfile import JsonFileError, read_json

#: Formats this version reads: the current one and the earlier ones.
READABLE_FORMATS = (contract.FORMAT, *contract.OLD_FORMATS)
#: The view's PNG maps by name: (H, W, 3) uint8 as stored; ``rgb`` is Color_00.png.
PNG_MAPS = {"rgb": contract.COLOR_00, "Color_01": contract.COLOR_01, "NOXRayTL_00": contract.NOCS_00,
            "NOXRayTL_01": contract.NOCS_01}
#: Other names a map answers to (the PNG's own file type for ``rgb``).
ALIASES = {"Color_00": "rgb"}


class DatasetError(UserError, ValueError):
    """A folder that cannot be read as a dataset, or a file of it that cannot be read; the
    message names the file."""


def open_dataset(path, *, check: bool = False) -> "Dataset":
    """The dataset in folder ``path`` (an OUT of ``generate`` or ``merge``): the instances its
    manifest lists. ``check``: every file a view reads is held to its manifest sha256 first (a
    file that differs raises :class:`DatasetError`)."""
    return Dataset(path, check=check)


def _png(source) -> np.ndarray:
    """(H, W, 3) uint8 of a PNG (a path or a file object)."""
    from PIL import Image

    with Image.open(source) as im:
        return np.asarray(im if im.mode == "RGB" else im.convert("RGB"))


class Dataset:
    """A dataset folder: ``dataset.json`` (:attr:`meta`) and the instances ``manifest.jsonl``
    lists, sorted by key. A sequence of :class:`Instance` (``ds[0]``, ``ds["<synset>/<model_id>"]``,
    ``len(ds)``, ``for inst in ds``)."""

    def __init__(self, path, *, check: bool = False):
        self.root = Path(path)
        self.check = check
        if not self.root.is_dir():
            raise DatasetError(f"{self.root} is not a folder" if self.root.exists() else f"{self.root} does not exist")
        meta_path = self.root / contract.DATASET_JSON
        manifest = self.root / contract.MANIFEST
        if not meta_path.is_file() and not manifest.is_file():
            raise DatasetError(f"{self.root} is not a dataset (no {contract.DATASET_JSON} or {contract.MANIFEST})")
        self.meta: dict = {}
        if meta_path.is_file():
            try:
                self.meta = read_json(meta_path, DatasetError, expect=dict, limit="dataset")
            except JsonFileError as exc:
                raise DatasetError(str(exc)) from None
        self.format = self.meta.get("format", contract.FORMAT)
        if self.format not in READABLE_FORMATS:
            raise DatasetError(f"{meta_path} has format {self.format!r}; this version reads "
                               f"{', '.join(READABLE_FORMATS)}")
        self.refresh()

    def refresh(self) -> "Dataset":
        """Read the manifest again (a dataset being generated lists more as it goes); returns self."""
        records: dict[str, dict] = {}
        for n, record in enumerate(mf.read_lines(self.root / contract.MANIFEST), 1):
            try:
                contract.instance_paths(record)
                key = contract.record_key(record)
                views = record["views"]
            except (contract.UnsafePath, KeyError, TypeError) as exc:
                raise DatasetError(f"{self.root / contract.MANIFEST}: line {n}: {exc}") from None
            if not isinstance(views, int) or isinstance(views, bool) or views < 0:
                raise DatasetError(f"{self.root / contract.MANIFEST}: line {n}: views {views!r} is not a count")
            records[key] = record  # a resumed run may list an instance again: the last line wins
        self._instances = [Instance(self, records[k]) for k in sorted(records)]
        self._by_key = {inst.key: inst for inst in self._instances}
        return self

    # ---------------------------------------------------------------- the sequence

    def __len__(self) -> int:
        return len(self._instances)

    def __iter__(self) -> Iterator["Instance"]:
        return iter(self._instances)

    def __getitem__(self, item) -> "Instance":
        if isinstance(item, str):
            try:
                return self._by_key[item]
            except KeyError:
                raise KeyError(f"{item!r} is not an instance of {self.root} (keys are '<synset>/<model_id>')") from None
        return self._instances[item]

    def __contains__(self, key) -> bool:
        return key in self._by_key

    def __repr__(self) -> str:
        return f"<Dataset {self.root}: {len(self)} instances, {self.n_views} views>"

    def keys(self) -> list[str]:
        """Every instance key, sorted."""
        return [inst.key for inst in self._instances]

    # ---------------------------------------------------------------- selections

    def instances(self, split: str | None = None, category=None) -> list["Instance"]:
        """The instances of ``split`` (train, val, test; None: all) and ``category`` (a category
        name as recorded, matched without case, or a synset; a list of them; None: all)."""
        if split is not None and split not in contract.SPLITS:
            raise ValueError(f"split must be one of {', '.join(contract.SPLITS)}, got {split!r}")
        wanted = None
        if category is not None:
            names = [category] if isinstance(category, str) else list(category)
            wanted = {str(c).lower() for c in names}
            known = {inst.category.lower() for inst in self} | {inst.synset.lower() for inst in self}
            unknown = sorted(wanted - known)
            if unknown and len(self):
                cats = ", ".join(f"{c} ({s})" for c, s in sorted(self.categories.items()))
                raise ValueError(f"no category {', '.join(unknown)} in {self.root}; it holds {cats}")
        return [inst for inst in self._instances if (split is None or inst.split == split)
                and (wanted is None or inst.category.lower() in wanted or inst.synset.lower() in wanted)]

    def views(self, split: str | None = None, category=None) -> Iterator["View"]:
        """Every view of :meth:`instances` (``split``, ``category``), instance by instance."""
        for inst in self.instances(split, category):
            yield from inst.views()

    # ---------------------------------------------------------------- facts

    @property
    def n_views(self) -> int:
        return sum(inst.n_views for inst in self._instances)

    @property
    def splits(self) -> dict[str, int]:
        """``{split: instances}`` for every split, empty ones included."""
        return {s: sum(inst.split == s for inst in self) for s in contract.SPLITS}

    @property
    def categories(self) -> dict[str, str]:
        """``{category name: synset}`` of the listed instances."""
        return dict(sorted({inst.category: inst.synset for inst in self}.items()))

    @property
    def config(self) -> dict:
        return self.meta.get("config") if isinstance(self.meta.get("config"), dict) else {}

    @property
    def size(self) -> tuple[int, int] | None:
        """``(width, height)`` of every view, pixels (dataset.json's intrinsics), or None."""
        intrinsics = self.meta.get("intrinsics") or {}
        if "width" in intrinsics and "height" in intrinsics:
            return int(intrinsics["width"]), int(intrinsics["height"])
        return None

    @property
    def layers(self) -> tuple[contract.ExrLayer, ...]:
        """The layers of every view's ``Layers.exr``: the contract's, and ``nocs_k<k>`` /
        ``depth_k<k>`` for a dataset made with ``--layers K > 1``."""
        extra = int(self.config.get("layers") or 1)
        peeled = tuple(layer for k in range(extra) for layer in contract.peel_layers(k)) if extra > 1 else ()
        return (*contract.EXR_LAYERS, *peeled)

    @property
    def map_names(self) -> tuple[str, ...]:
        """The names every view answers to (its keys): the PNG maps, then the EXR layers."""
        return (*PNG_MAPS, *(layer.name for layer in self.layers))


class Instance:
    """One listed instance: its manifest ``record`` and its views ``view(0)`` ... ``view(n_views - 1)``
    (a sequence of :class:`View`: ``inst[i]``, ``len(inst)``, ``for v in inst``)."""

    def __init__(self, dataset: Dataset, record: dict, indices: Iterable[int] | None = None):
        self.dataset = dataset
        self.record = record
        self.split = str(record["split"])
        self.synset = str(record["synset"])
        self.model_id = str(record["model_id"])
        self.category = str(record.get("category") or self.synset)
        self.key = contract.instance_key(self.synset, self.model_id)
        self.rel = contract.instance_rel(self.split, self.key)
        #: the view indices of this instance (all of them, or the subset :meth:`subset` chose)
        self.indices = tuple(range(int(record["views"]))) if indices is None else tuple(int(i) for i in indices)

    @property
    def folder(self) -> Path:
        """The instance folder, checked to lie inside the dataset (DatasetError otherwise)."""
        try:
            return contract.inside(self.dataset.root, str(self.rel))
        except contract.UnsafePath as exc:
            raise DatasetError(f"{self.key}: {exc}") from None

    @property
    def n_views(self) -> int:
        return len(self.indices)

    @property
    def nocs(self) -> dict:
        """``{"centre": [x, y, z], "diagonal": d}``: the instance's NOCS transform, model-file units."""
        return self.record.get("nocs") or {}

    def subset(self, indices: Iterable[int]) -> "Instance":
        """The same instance with only the views ``indices`` (e.g. the first N)."""
        indices = tuple(int(i) for i in indices)
        views = int(self.record["views"])
        bad = [i for i in indices if not 0 <= i < views]
        if bad:
            raise IndexError(f"{self.key} has views 0..{views - 1}, not {bad}")
        return Instance(self.dataset, self.record, indices)

    def view(self, index: int) -> "View":
        """View ``index`` (its 8-digit number in the file names)."""
        if index not in range(int(self.record["views"])):
            raise IndexError(f"{self.key} has {self.record['views']} views; no view {index}")
        return View(self, int(index))

    def views(self) -> Iterator["View"]:
        return (View(self, i) for i in self.indices)

    def __len__(self) -> int:
        return self.n_views

    def __getitem__(self, i: int) -> "View":
        return View(self, self.indices[i])

    def __iter__(self) -> Iterator["View"]:
        return self.views()

    def __repr__(self) -> str:
        return f"<Instance {self.key} ({self.category}, {self.split}): {self.n_views} views>"


class View(Mapping):
    """One view: a mapping from the contract's map names to arrays, each read when first asked
    for (and kept). ``K``, ``world_to_camera``, ``camera_to_world``, ``camera`` (the Camera.json
    record) and ``pose`` (CameraPose.json) come from the view's JSON files."""

    def __init__(self, instance: Instance, index: int):
        self.instance = instance
        self.index = index
        self._arrays: dict[str, np.ndarray] = {}
        self._exr: dict[str, np.ndarray] | None = None
        self._json: dict[str, dict] = {}

    # ---------------------------------------------------------------- files

    def path(self, name: str | contract.ViewFile) -> Path:
        """The file of this view that holds map ``name`` (or the ViewFile / suffix given)."""
        if isinstance(name, contract.ViewFile):
            suffix = name.suffix
        elif ALIASES.get(name, name) in PNG_MAPS:
            suffix = PNG_MAPS[ALIASES.get(name, name)].suffix
        elif name in self._layer_names():
            suffix = contract.LAYERS.suffix
        elif name in contract.VIEW_SUFFIXES:
            suffix = name
        else:
            raise KeyError(name)
        return contract.frame_path(self.instance.folder, self.index, suffix)

    def read_bytes(self, file: str | contract.ViewFile) -> bytes:
        """The bytes of one of the view's files (checked against the manifest with ``check``)."""
        path = self.path(file)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise DatasetError(f"{path}: cannot be read ({exc.strerror or exc}); it is listed in "
                               f"{contract.MANIFEST}: run shapenetcoco verify") from None
        if self.instance.dataset.check:
            self._check(path, data)
        return data

    def _check(self, path: Path, data: bytes) -> None:
        rel = path.relative_to(self.instance.dataset.root).as_posix()
        listed = self.instance.record.get("files", {}).get(rel)
        if listed is None:
            raise DatasetError(f"{path}: not listed in the manifest's files of {self.instance.key}")
        if len(data) != listed.get("bytes") or hashlib.sha256(data).hexdigest() != listed.get("sha256"):
            raise DatasetError(f"{path}: differs from its manifest checksum (damaged?): run shapenetcoco verify")

    def _layer_names(self) -> tuple[str, ...]:
        return tuple(layer.name for layer in self.instance.dataset.layers)

    def _record(self, file: contract.ViewFile) -> dict:
        if file.suffix not in self._json:
            data = self.read_bytes(file)
            try:
                value = json.loads(data)
            except (ValueError, UnicodeDecodeError) as exc:
                raise DatasetError(f"{self.path(file)}: not JSON ({exc})") from None
            if not isinstance(value, dict):
                raise DatasetError(f"{self.path(file)}: not a JSON object")
            self._json[file.suffix] = value
        return self._json[file.suffix]

    @property
    def camera(self) -> dict:
        """Camera.json: K, width, height, world_to_camera, camera_to_world, nocs, the sampled pose,
        background, lighting, warnings (docs/format.md). v1 kept it in CameraPose.json."""
        if self.instance.dataset.format == contract.FORMAT:
            return self._record(contract.CAMERA)
        return {k: v for k, v in self._record(contract.POSE).items() if k not in ("position", "rotation")}

    @property
    def pose(self) -> dict:
        """CameraPose.json's ``{"position": {x, y, z}, "rotation": {w, x, y, z}}`` (v2: the original
        authors' convention; v1: that format's own)."""
        record = self._record(contract.POSE)
        return {k: record[k] for k in ("position", "rotation") if k in record}

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics, pixels (OpenCV: pixel centres at integers)."""
        return np.asarray(self.camera["K"], dtype=np.float64)

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) float64: world (the model file's frame) to the OpenCV camera."""
        return np.asarray(self.camera["world_to_camera"], dtype=np.float64)

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) float64, the inverse of :attr:`world_to_camera`."""
        return np.asarray(self.camera["camera_to_world"], dtype=np.float64)

    @property
    def key(self) -> str:
        """``<synset>/<model_id>/<8-digit view>``."""
        return f"{self.instance.key}/{self.index:08d}"

    # ---------------------------------------------------------------- the mapping

    def __getitem__(self, name: str) -> np.ndarray:
        name = ALIASES.get(name, name)
        if name in self._arrays:
            return self._arrays[name]
        if name in PNG_MAPS:
            path = self.path(name)
            data = self.read_bytes(PNG_MAPS[name])
            try:
                array = _png(io.BytesIO(data))
            except Exception as exc:  # PIL's many decode errors
                raise DatasetError(f"{path}: not a readable PNG ({exc})") from None
        elif name in self._layer_names():
            layer = next(layer for layer in self.instance.dataset.layers if layer.name == name)
            channels = self._channels()
            try:
                array = contract.stack(channels, layer) if len(layer.channels) > 1 else contract.channel(channels, layer)
            except KeyError as exc:
                raise DatasetError(f"{self.path(contract.LAYERS)}: no channel {exc}") from None
        else:
            raise KeyError(f"{name!r} is not a map of a view; they are {', '.join(self)}")
        self._arrays[name] = array
        return array

    def _channels(self) -> dict[str, np.ndarray]:
        if self._exr is None:
            from .exr import ExrError, read_channels

            path = self.path(contract.LAYERS)
            if self.instance.dataset.check:
                self.read_bytes(contract.LAYERS)
            elif not path.is_file():
                raise DatasetError(f"{path}: missing; it is listed in {contract.MANIFEST}: run shapenetcoco verify")
            try:
                self._exr = read_channels(path)
            except ExrError as exc:
                raise DatasetError(str(exc)) from None
        return self._exr

    def __iter__(self) -> Iterator[str]:
        return iter(self.instance.dataset.map_names)

    def __len__(self) -> int:
        return len(self.instance.dataset.map_names)

    def __contains__(self, name) -> bool:
        return ALIASES.get(name, name) in self.instance.dataset.map_names

    def arrays(self, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """``{name: array}`` of ``names`` (None: every map)."""
        return {name: self[name] for name in (self if names is None else names)}

    def object_coordinates(self, hit: str = "first") -> np.ndarray:
        """(H, W, 3) float64 model-space point of each pixel's first (or ``"last"``) hit, NaN off
        the object (:func:`contract.object_coordinates`)."""
        channels = self._channels()
        return contract.object_coordinates({"layers": channels, "camera": self.camera}, hit)

    def __repr__(self) -> str:
        return f"<View {self.key} of {self.instance.dataset.root}>"
