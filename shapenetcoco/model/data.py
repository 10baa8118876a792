"""The reference model's data: the paper's target layout over ``shapenetcoco.torch``'s datasets.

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
scaled to match (pixel centres stay at integers). :class:`ViewDataset` and
:class:`MultiViewDataset` are ``shapenetcoco.torch``'s with this layout as their ``load``;
the instances are the reading API's (``shapenetcoco.dataset.reader``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from .. import torch as adapter
from ..dataset import contract
from ..dataset.reader import DatasetError, Instance, open_dataset
from ..geometry.colour import linear_to_srgb
from ..dataset.exr import read_channels
from ..torch import ViewCountBatchSampler, resize_nearest, scale_intrinsics

#: moved to shapenetcoco.torch; still importable from here
MOVED = (ViewCountBatchSampler,)

NOCS_00 = slice(0, 3)
MASK_00 = 3
NOCS_01 = slice(4, 7)
MASK_01 = 7
PEEL = slice(8, 11)
TARGET_CHANNELS = 11
SOURCES = ("exr", "png")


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
    """The listed instances (``shapenetcoco.open_dataset``) of ``split`` and of one category (as
    :func:`resolve_synset` finds it in ``root``) or all, sorted by key. FileNotFoundError for a
    folder that is not a dataset."""
    synset = resolve_synset(category, root)
    try:
        data = open_dataset(root)
    except DatasetError as exc:
        raise FileNotFoundError(f"{exc} (not a dataset folder?)") from None
    return [inst for inst in data.instances(split) if synset is None or inst.synset == synset]


def _png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def frame(folder: Path, view: int, kind: contract.ViewFile | str) -> Path:
    """The path of one view file (``contract.frame_path``)."""
    return contract.frame_path(folder, view, kind)


def read_camera(folder: Path, view: int) -> dict:
    return json.loads(frame(folder, view, contract.CAMERA).read_text())


def targets(get: Callable[[str], np.ndarray], size: tuple[int, int] | None, source: str = "exr") -> dict:
    """``rgb`` (3, h, w) and ``target`` (11, h, w) float32 from ``get(name)``, which returns a view's
    map by its contract name (a :class:`~shapenetcoco.dataset.reader.View`'s ``__getitem__``)."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    rgb = get("rgb")
    native = (rgb.shape[1], rgb.shape[0])
    target = np.zeros(native[::-1] + (TARGET_CHANNELS,), dtype=np.float32)
    if source == "exr":
        for nocs_name, mask_name, nocs, mask in (("nocs_00", "mask_00", NOCS_00, MASK_00),
                                                 ("nocs_01", "mask_01", NOCS_01, MASK_01)):
            target[..., nocs] = get(nocs_name)
            target[..., mask] = (get(mask_name) > 0.5).astype(np.float32)
        m = target[..., MASK_01:MASK_01 + 1]
        target[..., PEEL] = linear_to_srgb(np.clip(get("peel_01"), 0.0, 1.0)) * m
    else:
        for png, nocs, mask in (("NOXRayTL_00", NOCS_00, MASK_00), ("NOXRayTL_01", NOCS_01, MASK_01)):
            img = get(png)
            fg = (img != contract.WHITE).any(axis=-1)
            target[..., nocs] = img.astype(np.float32) / 255.0 * fg[..., None]
            target[..., mask] = fg
        peel = get("Color_01").astype(np.float32) / 255.0
        target[..., PEEL] = peel * target[..., MASK_01:MASK_01 + 1]
    target[..., NOCS_00] *= target[..., MASK_00:MASK_00 + 1]
    target[..., NOCS_01] *= target[..., MASK_01:MASK_01 + 1]
    rgb = resize_nearest(rgb, size).astype(np.float32) / 255.0
    target = resize_nearest(target, size)
    return {"rgb": np.ascontiguousarray(rgb.transpose(2, 0, 1)),
            "target": np.ascontiguousarray(target.transpose(2, 0, 1)), "native": native}


def load_view(folder: str | Path, view: int, size: tuple[int, int] | None = None,
              source: str = "exr") -> dict:
    """One view of an instance folder as numpy: ``rgb`` (3, h, w) float32, ``target`` (11, h, w)
    float32, ``K`` (3, 3) for the output size, ``world_to_camera`` (4, 4), ``nocs`` (4,) =
    centre (3) and diagonal; ``size`` = (w, h) or None for the stored size."""
    folder = Path(folder)
    cam = read_camera(folder, view)
    pngs = {"rgb": contract.COLOR_00, "Color_01": contract.COLOR_01, "NOXRayTL_00": contract.NOCS_00,
            "NOXRayTL_01": contract.NOCS_01}
    channels: dict = {}

    def get(name: str) -> np.ndarray:
        if name in pngs:
            return _png(frame(folder, view, pngs[name]))
        if not channels:
            channels.update(read_channels(frame(folder, view, contract.LAYERS)))
        layer = next(layer for layer in contract.EXR_LAYERS if layer.name == name)
        return contract.stack(channels, layer) if len(layer.channels) > 1 else contract.channel(channels, layer)

    item = targets(get, size, source)
    return {"rgb": item["rgb"], "target": item["target"],
            "K": scale_intrinsics(cam["K"], item["native"], size).astype(np.float32),
            "world_to_camera": np.asarray(cam["world_to_camera"], dtype=np.float32),
            "nocs": np.asarray(list(cam["nocs"]["centre"]) + [cam["nocs"]["diagonal"]], dtype=np.float32)}


def model_load(source: str = "exr") -> Callable:
    """The ``load`` of ``shapenetcoco.torch``'s datasets that gives the model's layout: ``rgb``,
    ``target`` and the camera arrays of a reader View."""
    def load(view, size):
        item = targets(view.__getitem__, size, source)
        return {"rgb": item["rgb"], "target": item["target"], **adapter.camera_arrays(view, item["native"], size)}
    return load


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


class ViewDataset(adapter.ViewDataset):
    """Every view of every instance of a split, one at a time (``shapenetcoco.torch.ViewDataset``).

    Item: ``rgb`` (3, H, W), ``target`` (11, H, W), ``K`` (3, 3),
    ``world_to_camera`` (4, 4), ``nocs`` (4,) tensors; ``synset``, ``model_id``, ``view``.
    """

    def __init__(self, root, split="train", category=None, size=None, source="exr", cache=True,
                 instances: list[Instance] | None = None):
        if instances is None:
            instances = list_instances(root, split, category)
        super().__init__(root, split, size=size, instances=instances, load=model_load(source), cache=cache)
        self.source = source


class MultiViewDataset(adapter.MultiViewDataset):
    """Sets of views of one instance (``shapenetcoco.torch.MultiViewDataset``).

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
        if instances is None:
            instances = list_instances(root, split, category)
        super().__init__(root, split, size=size, instances=instances, load=model_load(source), cache=cache,
                         views=views, variable=variable, shuffle_views=shuffle_views, seed=seed)
        self.source = source
