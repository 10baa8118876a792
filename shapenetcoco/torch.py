"""PyTorch datasets over the reading API (``shapenetcoco.dataset.reader``); needs only torch.

::

    from shapenetcoco.torch import ViewDataset, MultiViewDataset, collate_views
    views = ViewDataset("OUT", "train", maps=("rgb", "nocs_00", "mask_00"), size=(160, 120))
    item = views[0]   # {"rgb": (3, 120, 160), "nocs_00": (3, 120, 160), "mask_00": (1, 120, 160),
                      #  "K": (3, 3), "world_to_camera": (4, 4), "nocs": (4,), "key", "view", ...}
    sets = MultiViewDataset("OUT", "train", views=5, variable=True)
    loader = DataLoader(sets, batch_size=4, collate_fn=collate_views)   # pads to the most views

A map is any name a :class:`~shapenetcoco.dataset.reader.View` answers to (the data contract's:
``rgb``, ``Color_01``, ``NOXRayTL_00``, ``NOXRayTL_01`` and the ``Layers.exr`` layers). Each is
a (C, h, w) float32 tensor: an 8-bit PNG divided by 255, a float map as stored, a one-channel
map (masks, depths, hits) with C = 1. ``size`` = (w, h) resizes with nearest neighbour (output
pixel i samples input pixel ``floor((i + 0.5) * n_in / n_out)``, so masks stay binary) and
scales ``K`` to match (pixel centres stay at integers). ``load`` replaces how a view becomes
arrays (the reference model builds its 11-channel target with it).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from .dataset.reader import Dataset as DataFolder
from .dataset.reader import ALIASES, Instance, View, open_dataset

#: The maps an item holds unless ``maps`` says otherwise: the paper's input and targets.
DEFAULT_MAPS = ("rgb", "nocs_00", "mask_00", "nocs_01", "mask_01", "peel_01")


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


def camera_arrays(view: View, native: tuple[int, int], size: tuple[int, int] | None) -> dict[str, np.ndarray]:
    """``K`` (3, 3) for the output size, ``world_to_camera`` (4, 4), ``nocs`` (4,) = centre and
    diagonal, all float32."""
    cam = view.camera
    return {"K": scale_intrinsics(cam["K"], native, size).astype(np.float32),
            "world_to_camera": np.asarray(cam["world_to_camera"], dtype=np.float32),
            "nocs": np.asarray(list(cam["nocs"]["centre"]) + [cam["nocs"]["diagonal"]], dtype=np.float32)}


def view_arrays(view: View, maps: Sequence[str] = DEFAULT_MAPS, size: tuple[int, int] | None = None) -> dict:
    """The arrays of one item: each of ``maps`` as (C, h, w) float32 (see the module), and
    :func:`camera_arrays`."""
    out, native = {}, None
    for name in maps:
        array = view[name]
        native = native or (array.shape[1], array.shape[0])
        array = array.astype(np.float32) / 255.0 if array.dtype == np.uint8 else array.astype(np.float32)
        array = resize_nearest(array, size)
        out[name] = np.ascontiguousarray(array[None] if array.ndim == 2 else array.transpose(2, 0, 1))
    if native is None:
        native = (int(view.camera["width"]), int(view.camera["height"]))
    return {**out, **camera_arrays(view, native, size)}


def _instances(data, split, category, instances) -> tuple[DataFolder | None, list[Instance]]:
    if instances is not None:
        return None, list(instances)
    folder = data if isinstance(data, DataFolder) else open_dataset(data)
    return folder, folder.instances(split, category)


class _Views(Dataset):
    """What both datasets share: the instances, the maps, the size, loading and its cache."""

    def __init__(self, data, split=None, category=None, *, maps: Sequence[str] = DEFAULT_MAPS,
                 size: tuple[int, int] | None = None, instances: Sequence[Instance] | None = None,
                 load: Callable[[View, tuple[int, int] | None], dict] | None = None, cache: bool = False):
        self.data, self.instances = _instances(data, split, category, instances)
        self.root = Path(self.data.root) if self.data is not None else (
            self.instances[0].dataset.root if self.instances else None)
        self.split = split
        self.maps = tuple(maps)
        self.size = tuple(size) if size is not None else None
        self._load = load
        self._cache: dict | None = {} if cache else None
        known = self.instances[0].dataset.map_names if self.instances else None
        if known is not None and load is None:
            unknown = [m for m in self.maps if m not in known and m not in ALIASES]
            if unknown:
                raise ValueError(f"maps {unknown} are not maps of this dataset; they are {', '.join(known)}")

    def arrays(self, inst: Instance, index: int) -> dict:
        """The numpy arrays of view ``index`` of ``inst`` (cached with ``cache``)."""
        key = (inst.key, index)
        if self._cache is not None and key in self._cache:
            return self._cache[key]
        view = inst.view(index)
        item = self._load(view, self.size) if self._load is not None else view_arrays(view, self.maps, self.size)
        if self._cache is not None:
            self._cache[key] = item
        return item

    @staticmethod
    def _about(inst: Instance) -> dict:
        return {"key": inst.key, "synset": inst.synset, "model_id": inst.model_id, "category": inst.category,
                "split": inst.split}


class ViewDataset(_Views):
    """Every view of the chosen instances, one item each.

    ``data``: a dataset folder or an opened :class:`~shapenetcoco.dataset.reader.Dataset`;
    ``split``, ``category``: as :meth:`~shapenetcoco.dataset.reader.Dataset.instances` (or give
    ``instances``). Item: each of ``maps`` (C, h, w), ``K`` (3, 3), ``world_to_camera`` (4, 4),
    ``nocs`` (4,) float32 tensors; ``key``, ``synset``, ``model_id``, ``category``, ``split``,
    ``view`` (int).
    """

    def __init__(self, data, split=None, category=None, **kw):
        super().__init__(data, split, category, **kw)
        self.index = [(n, v) for n, inst in enumerate(self.instances) for v in inst.indices]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        n, v = self.index[i]
        inst = self.instances[n]
        item = {k: torch.from_numpy(a) for k, a in self.arrays(inst, v).items()}
        return {**item, **self._about(inst), "view": v}


class MultiViewDataset(_Views):
    """Sets of views of one instance, one item per instance.

    ``views``: a fixed number N, or with ``variable`` a random number from 1 to N per item (one
    number per batch with :class:`ViewCountBatchSampler`, or any mix with :func:`collate_views`).
    With ``shuffle_views`` the views are a random subset in random order (seeded by ``seed``,
    the epoch of :meth:`set_epoch` and the index), else the first ones in order. Instances with
    fewer than N views are left out. Item: each map (V, C, h, w), ``K`` (V, 3, 3),
    ``world_to_camera`` (V, 4, 4), ``nocs`` (V, 4), ``view`` (V,) long; ``key``, ``synset``,
    ``model_id``, ``category``, ``split``. Index with ``i`` or ``(i, n)`` (n views).
    """

    def __init__(self, data, split=None, category=None, *, views: int = 5, variable: bool = False,
                 shuffle_views: bool = True, seed: int = 0, **kw):
        super().__init__(data, split, category, **kw)
        if views < 1:
            raise ValueError(f"views must be >= 1, got {views}")
        self.views = views
        self.variable = variable
        self.shuffle_views = shuffle_views
        self.seed = seed
        self.epoch = 0
        self.instances = [inst for inst in self.instances if inst.n_views >= views]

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
        indices = list(inst.indices)
        chosen = [int(v) for v in (rng.permutation(indices)[:n] if self.shuffle_views else indices[:n])]
        items = [self.arrays(inst, v) for v in chosen]
        out = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}
        return {**out, **self._about(inst), "view": torch.tensor(chosen)}


def collate_views(batch: list[dict]) -> dict:
    """A batch of :class:`MultiViewDataset` items with any view counts: every per-view tensor
    padded with zeros to the most views V in the batch ((B, V, ...); ``view`` padded with -1),
    ``view_mask`` (B, V) bool True where a view is real, other tensors stacked and the rest
    (keys, names) as lists. Items of :class:`ViewDataset` are stacked as ``default_collate`` would."""
    if not batch:
        return {}
    single = not isinstance(batch[0]["view"], torch.Tensor)
    counts = [1 if single else len(item["view"]) for item in batch]
    most = max(counts)
    out: dict = {}
    for name in batch[0]:
        values = [item[name] for item in batch]
        first = values[0]
        if single and isinstance(first, int):
            out[name] = torch.tensor(values)
        elif not isinstance(first, torch.Tensor):
            out[name] = values
        elif single or first.dim() == 0:
            out[name] = torch.stack(values)
        else:
            padded = first.new_full((len(batch), most, *first.shape[1:]), -1 if name == "view" else 0)
            for row, value in enumerate(values):
                padded[row, :len(value)] = value
            out[name] = padded
    if not single:
        out["view_mask"] = torch.arange(most)[None, :] < torch.tensor(counts)[:, None]
    return out


class ViewCountBatchSampler(Sampler):
    """Batches of ``(index, n)`` keys of a :class:`MultiViewDataset` with one view count ``n`` per
    batch: N, or with ``variable`` uniform in 1..N; shuffled by (seed, epoch) with ``shuffle``."""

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
