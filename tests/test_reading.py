"""The reading API (``shapenetcoco.open_dataset``) and the PyTorch adapter (``shapenetcoco.torch``)
on a generated dataset: they agree with the manifest and with the files read independently
(OpenEXR and Pillow directly), read a dataset that is still being written and a v1 one, refuse
damaged files with ``check``, and ``ViewDataset`` feeds ``model train``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from PIL import Image

import shapenetcoco
from conftest import instances
from shapenetcoco.dataset import contract
from shapenetcoco.dataset.reader import DatasetError

PNGS = {"rgb": "Color_00.png", "Color_01": "Color_01.png", "NOXRayTL_00": "NOXRayTL_00.png",
        "NOXRayTL_01": "NOXRayTL_01.png"}


def exr_layers(path: Path) -> dict[str, np.ndarray]:
    """Layers.exr read with OpenEXR itself: {layer: (H, W, 3) or (H, W)}."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        channels = {name: np.asarray(c.pixels) for name, c in f.parts[0].channels.items()}
    layers: dict[str, dict[str, np.ndarray]] = {}
    for name, pixels in channels.items():
        layer, channel = name.rsplit(".", 1)
        layers.setdefault(layer, {})[channel] = pixels
    return {layer: np.stack([chans[c] for c in "RGB"], axis=-1) if "R" in chans else next(iter(chans.values()))
            for layer, chans in layers.items()}


def png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im)


def expected_view(out: Path, record: dict, view: int) -> dict[str, np.ndarray]:
    """Every map of one view, read from its files without the package."""
    folder = out / record["split"] / record["synset"] / record["model_id"]
    maps = {name: png(folder / f"frame_{view:08d}_{suffix}") for name, suffix in PNGS.items()}
    return {**maps, **exr_layers(folder / f"frame_{view:08d}_Layers.exr")}


def test_open_dataset_agrees_with_the_manifest_and_the_files(procedural_dataset):
    out = procedural_dataset
    ds = shapenetcoco.open_dataset(out)
    records = sorted(instances(out), key=lambda r: (r["synset"], r["model_id"]))
    assert len(ds) == len(records) and ds.keys() == [f"{r['synset']}/{r['model_id']}" for r in records]
    meta = json.loads((out / "dataset.json").read_text())
    assert ds.n_views == meta["counts"]["views"] and ds.splits == meta["counts"]["per_split"]
    assert ds.size == (meta["intrinsics"]["width"], meta["intrinsics"]["height"])
    for record, inst in zip(records, ds):
        key = f"{record['synset']}/{record['model_id']}"
        assert ds[key] is inst and key in ds
        assert (inst.key, inst.split, inst.category, inst.synset, inst.model_id, inst.n_views) == \
            (key, record["split"], record["category"], record["synset"], record["model_id"], record["views"])
        assert inst.nocs == record["nocs"] and len(list(inst.views())) == record["views"] == len(inst)
        for v in range(record["views"]):
            view = inst.view(v)
            want = expected_view(out, record, v)
            assert list(view) == list(PNGS) + [layer.name for layer in contract.EXR_LAYERS]
            assert set(want) == set(view), (set(want), set(view))
            for name in view:
                assert view[name].dtype == want[name].dtype and np.array_equal(view[name], want[name]), name
            assert np.array_equal(view["Color_00"], view["rgb"])
            camera = json.loads((out / record["split"] / key / f"frame_{v:08d}_Camera.json").read_text())
            pose = json.loads((out / record["split"] / key / f"frame_{v:08d}_CameraPose.json").read_text())
            assert view.camera == camera and view.pose == pose
            assert np.array_equal(view.K, np.asarray(camera["K"])) and view.K.shape == (3, 3)
            assert np.array_equal(view.world_to_camera, np.asarray(camera["world_to_camera"]))
            points = view.object_coordinates()
            assert np.isnan(points[want["mask_00"] < 0.5]).all() and np.isfinite(points[want["mask_00"] > 0.5]).all()
    # selections
    for split in contract.SPLITS:
        assert [i.key for i in ds.instances(split=split)] == [i.key for i in ds if i.split == split]
        assert sum(1 for _ in ds.views(split=split)) == sum(i.n_views for i in ds.instances(split))
    cars = ds.instances(category="cars")
    assert cars and all(i.synset == "02958343" for i in cars) and ds.instances(category="02958343") == cars
    with pytest.raises(ValueError, match="it holds airplanes"):
        ds.instances(category="boats")
    with pytest.raises(KeyError, match="not an instance"):
        ds["02958343/nope"]
    with pytest.raises(IndexError):
        ds[0].view(99)
    assert ds[0].subset([2, 0]).indices == (2, 0)


def test_a_dataset_being_generated_and_damaged_files(procedural_dataset, tmp_path):
    """Only listed instances are read (a torn last line skipped; refresh sees new ones); with
    ``check`` a file that differs from its sha256 is refused; a path out of the dataset is refused."""
    out = tmp_path / "live"
    shutil.copytree(procedural_dataset, out)
    lines = (out / "manifest.jsonl").read_text().splitlines(keepends=True)
    (out / "manifest.jsonl").write_text(lines[0] + lines[1][:40])   # the next line half written
    ds = shapenetcoco.open_dataset(out)
    assert len(ds) == 1
    (out / "manifest.jsonl").write_text("".join(lines))
    assert len(ds.refresh()) == len(lines)

    inst = ds[0]
    path = out / inst.split / inst.key / "frame_00000001_NOXRayTL_00.png"
    data = bytearray(path.read_bytes())
    data[-20] ^= 0xFF
    path.write_bytes(bytes(data))
    assert shapenetcoco.open_dataset(out)[0].view(1)["rgb"].shape[2] == 3      # unchecked: read as is
    with pytest.raises(DatasetError, match="differs from its manifest checksum"):
        shapenetcoco.open_dataset(out, check=True)[0].view(1)["NOXRayTL_00"]
    (out / inst.split / inst.key / "frame_00000002_Layers.exr").unlink()
    with pytest.raises(DatasetError, match="missing"):
        shapenetcoco.open_dataset(out)[0].view(2)["nocs_00"]

    record = json.loads(lines[0])
    record["model_id"] = "../../etc"
    (out / "manifest.jsonl").write_text(json.dumps(record) + "\n")
    with pytest.raises(DatasetError, match="line 1"):
        shapenetcoco.open_dataset(out)
    (out / "dataset.json").write_text(json.dumps({"format": "shapenetcoco-v9"}))
    with pytest.raises(DatasetError, match="shapenetcoco-v9"):
        shapenetcoco.open_dataset(out)
    with pytest.raises(DatasetError, match="not a dataset"):
        shapenetcoco.open_dataset(tmp_path)


def test_a_v1_dataset_is_read(procedural_dataset, tmp_path):
    """v1 kept the whole camera record in CameraPose.json and had no Camera.json."""
    out = tmp_path / "v1"
    shutil.copytree(procedural_dataset, out)
    meta = json.loads((out / "dataset.json").read_text())
    (out / "dataset.json").write_text(json.dumps(dict(meta, format="shapenetcoco-v1")))
    for camera in out.glob("*/*/*/frame_*_Camera.json"):
        pose = camera.with_name(camera.name.replace("Camera.json", "CameraPose.json"))
        pose.write_text(json.dumps({**json.loads(camera.read_text()), "position": {"x": 1, "y": 2, "z": 3},
                                    "rotation": {"w": 1, "x": 0, "y": 0, "z": 0}}))
        camera.unlink()
    v2 = shapenetcoco.open_dataset(procedural_dataset)[0].view(0)
    v1 = shapenetcoco.open_dataset(out)[0].view(0)
    assert v1.camera == v2.camera and np.array_equal(v1.K, v2.K)
    assert v1.pose == {"position": {"x": 1, "y": 2, "z": 3}, "rotation": {"w": 1, "x": 0, "y": 0, "z": 0}}
    assert np.array_equal(v1["nocs_01"], v2["nocs_01"])


def test_more_peeling_layers_are_maps(real_dataset):
    """A dataset made with --layers 3 answers to nocs_k0..k2 and depth_k0..k2 as well."""
    view = shapenetcoco.open_dataset(real_dataset)[0].view(0)
    assert {f"nocs_k{k}" for k in range(3)} | {f"depth_k{k}" for k in range(3)} <= set(view)
    assert view["nocs_k2"].shape[2] == 3 and view["depth_k0"].ndim == 2
    assert np.array_equal(view["nocs_k0"], view["nocs_00"])


def test_torch_datasets_and_collate(procedural_dataset):
    torch = pytest.importorskip("torch", reason="the model's extra (torch) is installed on Python 3.11")
    from torch.utils.data import DataLoader

    from shapenetcoco.torch import MultiViewDataset, ViewDataset, collate_views

    ds = shapenetcoco.open_dataset(procedural_dataset)
    views = ViewDataset(ds, "train", maps=("rgb", "nocs_00", "mask_00", "depth_01"))
    assert len(views) == sum(i.n_views for i in ds.instances("train"))
    item = views[1]
    view = ds[item["key"]].view(item["view"])
    assert torch.equal(item["rgb"], torch.from_numpy(view["rgb"].transpose(2, 0, 1).astype(np.float32) / 255))
    assert torch.equal(item["nocs_00"], torch.from_numpy(view["nocs_00"].transpose(2, 0, 1)))
    assert item["mask_00"].shape == (1, *view["mask_00"].shape) and torch.equal(item["depth_01"][0],
                                                                                 torch.from_numpy(view["depth_01"]))
    assert torch.equal(item["K"], torch.from_numpy(view.K.astype(np.float32)))
    small = ViewDataset(procedural_dataset, "train", maps=("mask_00",), size=(48, 36))[1]
    assert small["mask_00"].shape == (1, 36, 48) and set(small["mask_00"].unique().tolist()) <= {0.0, 1.0}
    assert float(small["K"][0, 0]) == pytest.approx(float(item["K"][0, 0]) / 2)
    with pytest.raises(ValueError, match="not maps of this dataset"):
        ViewDataset(ds, "train", maps=("normals",))

    sets = MultiViewDataset(ds, None, maps=("rgb", "mask_00"), views=3, variable=True, seed=2)
    batch = next(iter(DataLoader(sets, batch_size=len(sets), collate_fn=collate_views)))
    counts = [len(sets[i]["view"]) for i in range(len(sets))]
    most = max(counts)
    assert batch["rgb"].shape == (len(sets), most, 3, 72, 96) and batch["view_mask"].sum(1).tolist() == counts
    for row, n in enumerate(counts):
        assert (batch["view"][row, n:] == -1).all() and (batch["rgb"][row, n:] == 0).all()
    flat = next(iter(DataLoader(views, batch_size=4, collate_fn=collate_views)))
    assert flat["rgb"].shape == (4, 3, 72, 96) and flat["view"].tolist() == [0, 1, 2, 0]


def test_view_dataset_feeds_model_train(procedural_dataset, tmp_path):
    """The model's datasets are shapenetcoco.torch's (its layout as their ``load``), and ``model
    train`` runs on them."""
    torch = pytest.importorskip("torch", reason="the model's extra (torch) is installed on Python 3.11")
    from click.testing import CliRunner

    from shapenetcoco import torch as adapter
    from shapenetcoco.cli import main
    from shapenetcoco.model import data

    model_views = data.ViewDataset(procedural_dataset, "train", size=(48, 36))
    assert isinstance(model_views, adapter.ViewDataset)
    plain = adapter.ViewDataset(procedural_dataset, "train", maps=("rgb", "nocs_00", "mask_00"), size=(48, 36))
    a, b = model_views[0], plain[0]
    assert torch.equal(a["rgb"], b["rgb"]) and torch.equal(a["K"], b["K"])
    assert torch.equal(a["target"][data.MASK_00], (b["mask_00"][0] > 0.5).float())
    assert torch.equal(a["target"][data.NOCS_00], b["nocs_00"] * b["mask_00"])
    result = CliRunner().invoke(main, ["model", "train", str(procedural_dataset), "--out", str(tmp_path / "run"),
                                       "--size", "32x24", "--width-mult", "0.125", "--epochs", "1", "--no-progress"],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "epoch 1/1: train loss" in result.output and (tmp_path / "run" / "last.pt").is_file()
