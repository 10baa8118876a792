"""Find and read instances and datasets for previews; every failure names its file.

An instance folder holds the ``contract.VIEW_FILES`` of each view; a dataset folder holds
``dataset.json`` and / or ``manifest.jsonl``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..dataset import jsonfile
from ..errors import UserError
from ..dataset import contract
from ..dataset.contract import frame_name

# what a preview draws (peel_01 comes from Color_01.png)
EXR_CHANNELS = tuple(c for layer in contract.EXR_LAYERS if layer is not contract.EXR_PEEL_01
                     for c in layer.channel_names)


class PreviewError(UserError):
    """A preview that cannot be made; ``code`` 2 = bad usage / not an instance or dataset, 1 = bad data."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def usage(message: str) -> PreviewError:
    return PreviewError(message, code=2)


def view_indices(folder: Path) -> list[int]:
    """Sorted indices of every view that has at least one ``frame_<8-digit view>_*`` file in ``folder``."""
    return contract.view_indices(folder)


def kind_of(path: Path) -> str:
    """'instance' or 'dataset'; PreviewError(code 2) for anything else."""
    path = Path(path)
    if not path.exists():
        raise usage(f"PATH: {path} does not exist")
    if not path.is_dir():
        raise usage(f"PATH: {path} is a file, not an instance folder or a dataset folder")
    try:
        if view_indices(path):
            return "instance"
    except OSError as exc:
        raise usage(f"PATH: cannot list {path}: {exc}") from None
    if (path / contract.DATASET_JSON).exists() or (path / contract.MANIFEST).exists():
        return "dataset"
    raise usage(f"PATH: {path} is neither an instance folder (frame_<8-digit view>_* files) "
                "nor a dataset folder (dataset.json / manifest.jsonl)")


def read_json(path: Path) -> dict:
    """A JSON object of the dataset (dataset.json, a Camera.json), read by the bounded reader."""
    if not Path(path).exists():
        raise PreviewError(f"{path}: missing file")
    return jsonfile.read_json(path, PreviewError, expect=dict, limit="dataset")


def read_manifest(path: Path) -> list[dict]:
    """Records of manifest.jsonl; a torn last line (killed writer) is skipped, any other bad line is an error."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise PreviewError(f"{path}: cannot read ({exc})") from None
    lines = raw.split(b"\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or not {"split", "synset", "model_id"} <= set(record):
                raise ValueError("expected an object with split, synset, model_id")
        except (ValueError, UnicodeDecodeError) as exc:
            if number == len(lines) and not raw.endswith(b"\n"):
                continue  # torn last line of a killed run
            raise PreviewError(f"{path}: corrupt line {number} ({exc})") from None
        records.append(record)
    return records


def read_png(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 of a PNG; PreviewError naming the file if missing or unreadable."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            img.load()
            return np.asarray(img.convert("RGB"))
    except FileNotFoundError:
        raise PreviewError(f"{path}: missing file") from None
    except Exception as exc:  # PIL raises many kinds for truncated / corrupt files
        raise PreviewError(f"{path}: corrupt image ({type(exc).__name__}: {exc})") from None


def read_exr(path: Path, channels=EXR_CHANNELS) -> dict[str, np.ndarray]:
    from ..dataset.exr import read_channels

    if not Path(path).exists():
        raise PreviewError(f"{path}: missing file")
    try:
        ch = read_channels(path)
    except Exception as exc:
        raise PreviewError(f"{path}: corrupt EXR ({exc})") from None
    missing = [c for c in channels if c not in ch]
    if missing:
        raise PreviewError(f"{path}: lacks channel(s) {', '.join(missing)}")
    shapes = {ch[c].shape for c in channels}
    if len(shapes) != 1:
        raise PreviewError(f"{path}: channels differ in size ({sorted(shapes)})")
    return ch


@dataclass
class Instance:
    """What the header of a contact sheet says about an instance folder."""

    path: Path
    views: list[int]
    synset: str
    model_id: str
    split: str
    category: str
    seed: int | None = None
    variant: str | None = None
    dataset: Path | None = None
    record: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        return contract.instance_key(self.synset, self.model_id)


def category_of(synset: str) -> str:
    from ..sources import catalog

    for cat in catalog.categories().values():
        if cat.synset == synset:
            return cat.name
    return synset


def find_instance(path: Path, dataset: Path | None = None, record: dict | None = None) -> Instance:
    """An instance folder's views and identity; checks that every view has all six files."""
    path = Path(path)
    views = view_indices(path)
    if not views:
        raise PreviewError(f"{path}: no frame_<8-digit view>_* files")
    for v in views:
        for kind in contract.VIEW_SUFFIXES:
            f = path / frame_name(v, kind)
            if not f.is_file():
                raise PreviewError(f"{f}: missing file (view {v} of {path})")
    root = dataset
    if root is None:
        cand = path.parent.parent.parent
        if (cand / contract.DATASET_JSON).is_file() or (cand / contract.MANIFEST).is_file():
            root = cand
    seed = variant = None
    if root is not None and record is None:
        for r in read_manifest(root / contract.MANIFEST):
            if r.get("synset") == path.parent.name and r.get("model_id") == path.name:
                record = r
    if root is not None and (root / contract.DATASET_JSON).is_file():
        meta = read_json(root / contract.DATASET_JSON)
        seed, variant = meta.get("seed"), meta.get("variant")
    record = record or {}
    synset = record.get("synset", path.parent.name)
    return Instance(path=path, views=views, synset=synset, model_id=record.get("model_id", path.name),
                    split=record.get("split", path.parent.parent.name if root is not None else "?"),
                    category=record.get("category") or category_of(synset), seed=seed, variant=variant,
                    dataset=root, record=record)


@dataclass
class View:
    """One view's maps. Arrays: (H, W, 3) uint8 for PNGs, (H, W) float32 for EXR channels."""

    index: int
    camera: dict
    color_00: np.ndarray
    color_01: np.ndarray
    nocs_00_png: np.ndarray
    nocs_01_png: np.ndarray
    exr: dict

    @property
    def mask(self) -> tuple[np.ndarray, np.ndarray]:
        return (contract.channel(self.exr, contract.EXR_MASK_00) > 0.5,
                contract.channel(self.exr, contract.EXR_MASK_01) > 0.5)

    def nocs(self, layer: str) -> np.ndarray:
        """(H, W, 3) float32 NOCS of layer '00' or '01' (0 on the background)."""
        return contract.stack(self.exr, {"00": contract.EXR_NOCS_00, "01": contract.EXR_NOCS_01}[layer])


def load_view(folder: Path, index: int) -> View:
    camera = read_json(contract.frame_path(folder, index, contract.CAMERA))
    pngs = [read_png(contract.frame_path(folder, index, f)) for f in contract.PNG_FILES]
    exr_path = contract.frame_path(folder, index, contract.LAYERS)
    exr = read_exr(exr_path)
    shape = contract.channel(exr, contract.EXR_MASK_00).shape
    for f, img in zip(contract.PNG_FILES, pngs):
        if img.shape[:2] != shape:
            raise PreviewError(f"{contract.frame_path(folder, index, f)}: size {img.shape[1]}x{img.shape[0]} "
                               f"differs from {exr_path.name} ({shape[1]}x{shape[0]})")
    return View(index, camera, *pngs, exr)


def coverage(nocs_png: np.ndarray) -> float:
    """Fraction of pixels the object covers in an 8-bit NOCS map (not pure white)."""
    return float((nocs_png != contract.WHITE).any(axis=-1).mean())


@dataclass
class Dataset:
    path: Path
    meta: dict
    records: list[dict]

    def instance_path(self, record: dict) -> Path:
        return self.path / contract.instance_rel(record["split"], contract.record_key(record))


def load_dataset(path: Path) -> Dataset:
    path = Path(path)
    meta = read_json(path / contract.DATASET_JSON) if (path / contract.DATASET_JSON).exists() else {}
    records = read_manifest(path / contract.MANIFEST)
    if not records:
        raise PreviewError(f"{path / contract.MANIFEST}: no instances listed"
                           + ("" if (path / contract.MANIFEST).exists() else " (missing file)"))
    seen, unique = set(), []
    for r in records:  # a resumed run may list an instance twice; the last line wins
        key = (r["synset"], r["model_id"])
        if key in seen:
            unique = [u for u in unique if (u["synset"], u["model_id"]) != key]
        seen.add(key)
        unique.append(r)
    return Dataset(path, meta, unique)
