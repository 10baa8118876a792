"""Datasets over the data contract (docs/format.md), in the paper's target layout.

One view gives the input ``rgb`` (3, H, W) float in [0, 1] (``Color_00.png``) and
the ``target`` (11, H, W) float::

    0:3   NOCS of layer 00 (first hit)      3   mask of layer 00
    4:7   NOCS of layer 01 (last hit)       7   mask of layer 01
    8:11  peeled colour (sRGB in [0, 1], the colour of the last hit)

read from ``Layers.exr`` (default, float NOCS; ``peel_01`` is linear albedo and is
encoded to sRGB so that both sources agree) or from the 8-bit PNGs
(``source="png"``: ``NOXRayTL_0*.png / 255`` with mask = not white,
``Color_01.png / 255``). Images are resized with nearest neighbour (output
pixel i samples input pixel ``floor((i + 0.5) * n_in / n_out)``) and ``K`` is
scaled to match (pixel centres stay at integers).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset, Sampler

from ..dataset import contract
from ..geometry.colour import linear_to_srgb
from ..dataset.exr import read_channels

NOCS_00 = slice(0, 3)
MASK_00 = 3
NOCS_01 = slice(4, 7)
MASK_01 = 7
PEEL = slice(8, 11)
TARGET_CHANNELS = 11
SOURCES = ("exr", "png")


@dataclass
class Instance:
    """One object: its folder and the indices of its views."""
    split: str
    synset: str
    model_id: str
    folder: Path
    views: list[int] = field(default_factory=list)

    @property
    def key(self) -> str:
        return contract.instance_key(self.synset, self.model_id)


def resolve_synset(category: str | None, root: str | Path | None = None) -> str | None:
    """The folder id (synset or slug) of a category, None for every category.

    ``category`` is looked up first among the categories dataset ``root`` records as its own
    (``dataset.json`` ``categories``: any ``--category`` name, matched case-insensitively, or
    its folder id), then in manifests/categories.json (name, alias or synset). ValueError
    naming the dataset's categories otherwise."""
    if category is None:
        return None
    from ..sources.catalog import resolve_category, slug

    own = _own_categories(root)
    keys = {category.strip().lower()}
    try:
        keys.add(slug(category))
    except ValueError:
        pass
    for name, record in own.items():
        if keys & {name.lower(), str(record["synset"]).lower()}:
            return record["synset"]
    try:
        return resolve_category(category).synset
    except ValueError as exc:
        if not own:
            raise
        names = ", ".join(sorted(own))
        raise ValueError(f"{exc}; this dataset's own categories: {names}") from None


def _own_categories(root: str | Path | None) -> dict:
    """``dataset.json`` ``categories`` of ``root``: {name: {"synset", "id_kind"}} of the categories
    outside manifests/categories.json ({} when there are none or no dataset.json)."""
    if root is None or not (Path(root) / contract.DATASET_JSON).is_file():
        return {}
    from ..dataset.jsonfile import read_json

    # a broken dataset.json is a problem of DATA, as a missing split file is (FileNotFoundError)
    meta = read_json(Path(root) / contract.DATASET_JSON, FileNotFoundError)
    cats = meta.get("categories") if isinstance(meta, dict) else None
    if not isinstance(cats, dict):
        return {}
    return {str(k): v for k, v in cats.items() if isinstance(v, dict) and "synset" in v}


def list_instances(root: str | Path, split: str, category: str | None = None) -> list[Instance]:
    """Instances of ``splits/<split>.txt`` whose folder exists, of one category (as
    :func:`resolve_synset` finds it in ``root``) or all; in the split file's order."""
    root = Path(root)
    split_file = root / contract.split_list_rel(split)
    if not split_file.is_file():
        raise FileNotFoundError(f"{split_file} not found (not a dataset folder?)")
    synset = resolve_synset(category, root)
    out = []
    for line in split_file.read_text().splitlines():
        line = line.strip()
        if not line or "/" not in line:
            continue
        syn, mid = line.split("/", 1)
        if synset is not None and syn != synset:
            continue
        folder = root / contract.instance_rel(split, line)
        if not folder.is_dir():
            continue
        views = contract.view_indices(folder, contract.CAMERA.suffix)
        if views:
            out.append(Instance(split, syn, mid, folder, views))
    return out


def resize_index(n_in: int, n_out: int) -> np.ndarray:
    """Nearest-neighbour source index of each of ``n_out`` output pixels."""
    return np.minimum(((np.arange(n_out) + 0.5) * n_in / n_out).astype(np.int64), n_in - 1)


def resize_nearest(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """(H, W, ...) -> (h, w, ...) with nearest neighbour; ``size`` is (w, h)."""
    if size is None or (image.shape[1], image.shape[0]) == tuple(size):
        return image
    w, h = size
    return image[resize_index(image.shape[0], h)][:, resize_index(image.shape[1], w)]


def scale_intrinsics(K: np.ndarray, in_size: tuple[int, int], out_size: tuple[int, int] | None) -> np.ndarray:
    """K of an image resized from (W, H) to (w, h), pixel centres at integers."""
    K = np.array(K, dtype=np.float64)
    if out_size is None:
        return K
    sx, sy = out_size[0] / in_size[0], out_size[1] / in_size[1]
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return S @ K


def _png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def frame(folder: Path, view: int, kind: contract.ViewFile | str) -> Path:
    """The path of one view file (``contract.frame_path``)."""
    return contract.frame_path(folder, view, kind)


def read_camera(folder: Path, view: int) -> dict:
    return json.loads(frame(folder, view, contract.CAMERA).read_text())


def load_view(folder: str | Path, view: int, size: tuple[int, int] | None = None,
              source: str = "exr") -> dict:
    """One view as numpy: ``rgb`` (3, h, w) float32, ``target`` (11, h, w) float32,
    ``K`` (3, 3) for the output size, ``world_to_camera`` (4, 4), ``nocs`` (4,) =
    centre (3) and diagonal; ``size`` = (w, h) or None for the stored size."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    folder = Path(folder)
    cam = read_camera(folder, view)
    rgb = _png(frame(folder, view, contract.COLOR_00))
    native = (rgb.shape[1], rgb.shape[0])
    target = np.zeros(native[::-1] + (TARGET_CHANNELS,), dtype=np.float32)
    if source == "exr":
        ch = read_channels(frame(folder, view, contract.LAYERS))
        for exr_nocs, exr_mask, nocs, mask in ((contract.EXR_NOCS_00, contract.EXR_MASK_00, NOCS_00, MASK_00),
                                               (contract.EXR_NOCS_01, contract.EXR_MASK_01, NOCS_01, MASK_01)):
            target[..., nocs] = contract.stack(ch, exr_nocs)
            target[..., mask] = (contract.channel(ch, exr_mask) > 0.5).astype(np.float32)
        m = target[..., MASK_01:MASK_01 + 1]
        target[..., PEEL] = linear_to_srgb(np.clip(contract.stack(ch, contract.EXR_PEEL_01), 0.0, 1.0)) * m
    else:
        for png, nocs, mask in ((contract.NOCS_00, NOCS_00, MASK_00), (contract.NOCS_01, NOCS_01, MASK_01)):
            img = _png(frame(folder, view, png))
            fg = (img != contract.WHITE).any(axis=-1)
            target[..., nocs] = img.astype(np.float32) / 255.0 * fg[..., None]
            target[..., mask] = fg
        peel = _png(frame(folder, view, contract.COLOR_01)).astype(np.float32) / 255.0
        target[..., PEEL] = peel * target[..., MASK_01:MASK_01 + 1]
    target[..., NOCS_00] *= target[..., MASK_00:MASK_00 + 1]
    target[..., NOCS_01] *= target[..., MASK_01:MASK_01 + 1]
    rgb = resize_nearest(rgb, size).astype(np.float32) / 255.0
    target = resize_nearest(target, size)
    return {
        "rgb": np.ascontiguousarray(rgb.transpose(2, 0, 1)),
        "target": np.ascontiguousarray(target.transpose(2, 0, 1)),
        "K": scale_intrinsics(cam["K"], native, size).astype(np.float32),
        "world_to_camera": np.asarray(cam["world_to_camera"], dtype=np.float32),
        "nocs": np.asarray(list(cam["nocs"]["centre"]) + [cam["nocs"]["diagonal"]], dtype=np.float32),
    }


def load_image(path: str | Path, size: tuple[int, int] | None) -> np.ndarray:
    """Any RGB(A) photo -> (3, h, w) float32 in [0, 1]; alpha composited over white."""
    with Image.open(path) as im:
        if im.mode in ("RGBA", "LA", "P"):
            im = im.convert("RGBA")
            white = Image.new("RGBA", im.size, (255, 255, 255, 255))
            im = Image.alpha_composite(white, im)
        arr = np.asarray(im.convert("RGB"))
    arr = resize_nearest(arr, size).astype(np.float32) / 255.0
    return np.ascontiguousarray(arr.transpose(2, 0, 1))


class _Views(Dataset):
    """Shared loading and an in-memory cache of resized views."""

    def __init__(self, root, split="train", category=None, size=None, source="exr", cache=True,
                 instances: list[Instance] | None = None):
        self.root = Path(root)
        self.split = split
        self.size = tuple(size) if size is not None else None
        self.source = source
        self.instances = instances if instances is not None else list_instances(root, split, category)
        self._cache: dict | None = {} if cache else None

    def view(self, inst: Instance, view: int) -> dict:
        key = (inst.key, view)
        if self._cache is not None and key in self._cache:
            return self._cache[key]
        item = load_view(inst.folder, view, self.size, self.source)
        if self._cache is not None:
            self._cache[key] = item
        return item


class ViewDataset(_Views):
    """Every view of every instance of a split, one at a time.

    Item: ``rgb`` (3, H, W), ``target`` (11, H, W), ``K`` (3, 3),
    ``world_to_camera`` (4, 4), ``nocs`` (4,) tensors; ``synset``, ``model_id``, ``view``.
    """

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.index = [(i, v) for i, inst in enumerate(self.instances) for v in inst.views]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        n, v = self.index[i]
        inst = self.instances[n]
        item = {k: torch.from_numpy(a) for k, a in self.view(inst, v).items()}
        return {**item, "synset": inst.synset, "model_id": inst.model_id, "view": v}


class MultiViewDataset(_Views):
    """Sets of views of one instance.

    ``views``: a fixed number N, or with ``variable`` a random number from 1 to N
    per item (the same for a batch with ``ViewCountBatchSampler``). With
    ``shuffle_views`` the views are a random subset in random order (seeded by
    seed, epoch and index), else the first ones in order. Item: ``rgb``
    (V, 3, H, W), ``target`` (V, 11, H, W), ``K`` (V, 3, 3),
    ``world_to_camera`` (V, 4, 4), ``nocs`` (V, 4), ``view`` (V,) long;
    ``synset``, ``model_id``. Instances with fewer than N views are left out.
    Index with ``i`` or ``(i, n)`` (n views).
    """

    def __init__(self, root, split="train", category=None, size=None, source="exr", views=5,
                 variable=False, shuffle_views=True, seed=0, cache=True, instances=None):
        super().__init__(root, split, category, size, source, cache, instances)
        if views < 1:
            raise ValueError(f"views must be >= 1, got {views}")
        self.views = views
        self.variable = variable
        self.shuffle_views = shuffle_views
        self.seed = seed
        self.epoch = 0
        self.instances = [inst for inst in self.instances if len(inst.views) >= views]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.instances)

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, i, 0x5EED])

    def __getitem__(self, key) -> dict:
        i, n = key if isinstance(key, tuple) else (key, None)
        inst = self.instances[i]
        rng = self._rng(i)
        if n is None:
            n = int(rng.integers(1, self.views + 1)) if self.variable else self.views
        chosen = list(rng.permutation(inst.views)[:n]) if self.shuffle_views else inst.views[:n]
        items = [self.view(inst, int(v)) for v in chosen]
        out = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}
        return {**out, "view": torch.tensor([int(v) for v in chosen]), "synset": inst.synset,
                "model_id": inst.model_id}


class ViewCountBatchSampler(Sampler):
    """Batches of ``(index, n)`` keys with one view count ``n`` per batch: N, or with
    ``variable`` uniform in 1..N; shuffled by (seed, epoch) with ``shuffle``."""

    def __init__(self, dataset: MultiViewDataset, batch_size: int, shuffle=True, seed=0):
        self.dataset = dataset
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = seed

    def __len__(self) -> int:
        return math.ceil(len(self.dataset) / self.batch_size)

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.dataset.epoch, 0xBA7C])
        order = rng.permutation(len(self.dataset)) if self.shuffle else np.arange(len(self.dataset))
        for s in range(0, len(order), self.batch_size):
            n = int(rng.integers(1, self.dataset.views + 1)) if self.dataset.variable else self.dataset.views
            yield [(int(i), n) for i in order[s:s + self.batch_size]]
