"""``shapenetcoco export`` read back with the real libraries (webdataset, pyarrow, datasets): every
array equals ``Layers.exr`` and the PNGs read independently; counts, shard sizes, shuffled order;
the same input gives the same bytes; DEST held to OUT's rules (new, empty or ours, one line and
exit 2 otherwise, exit 3 on a full disk with nothing half-written); the dataset card in OUT and
in each export, checked by verify; the card's command makes the same dataset."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import shapenetcoco
from conftest import card_command, cli_error, run_cli
from faults.test_disk_and_out import tmpfs
from shapenetcoco.dataset import card, contract
from shapenetcoco.export.common import parse_shard_size, sample_key
from test_reading import PNGS, expected_view, png

FORMATS = ("webdataset", "parquet", "xnocs")


def tree(root: Path) -> dict[str, str]:
    """sha256 of every file below ``root`` (hidden ones included), by relative path."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exported(procedural_dataset, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("exports")
    for fmt in FORMATS:
        run_cli("export", procedural_dataset, root / fmt, "--format", fmt, "--no-progress", check=0)
    return {fmt: root / fmt for fmt in FORMATS}


def records_by_key(out: Path) -> dict[str, dict]:
    return {inst.key: inst.record for inst in shapenetcoco.open_dataset(out)}


def test_webdataset_read_back(procedural_dataset, exported, tmp_path):
    import webdataset as wds

    records = records_by_key(procedural_dataset)
    record = json.loads((exported["webdataset"] / "export.json").read_text())
    urls = [str(exported["webdataset"] / name) for split in contract.SPLITS for name in record["splits"][split]["files"]]
    seen = []
    for sample in wds.WebDataset(urls, shardshuffle=False).decode("rgb8"):
        synset, model_id, view = sample["__key__"].split("/")
        key = f"{synset}/{model_id}"
        want = expected_view(procedural_dataset, records[key], int(view))
        for name, array in want.items():
            field = f"{name.lower()}.{'png' if name in PNGS else 'npy'}"
            assert sample[field].dtype == array.dtype and np.array_equal(sample[field], array), field
        folder = procedural_dataset / records[key]["split"] / key
        assert sample["camera.json"] == json.loads((folder / f"frame_{int(view):08d}_Camera.json").read_text())
        assert sample["pose.json"] == json.loads((folder / f"frame_{int(view):08d}_CameraPose.json").read_text())
        assert sample["meta.json"]["split"] == records[key]["split"] and sample["meta.json"]["view"] == int(view)
        seen.append((key, int(view)))
    assert seen == [(k, v) for split in contract.SPLITS for k, r in sorted(records.items()) if r["split"] == split
                    for v in range(r["views"])]
    for name, entry in record["files"].items():
        path = exported["webdataset"] / name
        assert entry["bytes"] == path.stat().st_size and entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()

    # Hugging Face datasets reads the shards too, its card's configs naming them by split
    import datasets

    loaded = datasets.load_dataset(str(exported["webdataset"]), cache_dir=str(tmp_path / "hf"))  # no shared cache
    for split in loaded:
        assert len(loaded[split]) == record["splits"][split]["views"]
        row = loaded[split][0]
        key = row["__key__"].rsplit("/", 1)[0]
        want = expected_view(procedural_dataset, records[key], int(row["__key__"].rsplit("/", 1)[1]))
        assert np.array_equal(np.asarray(row["rgb.png"]), want["rgb"])
        assert np.array_equal(np.asarray(row["nocs_01.npy"], dtype=np.float32), want["nocs_01"])

    # shards of two views, shuffled by a seed: the same seed the same order, every view once
    orders = []
    for name in ("a", "b"):
        dest = tmp_path / name
        run_cli("export", procedural_dataset, dest, "--format", "webdataset", "--shard-size", "2", "--shuffle", "3",
                "--maps", "rgb,mask_00", "--no-progress", check=0)
        shuffled = json.loads((dest / "export.json").read_text())
        files = [f for s in contract.SPLITS for f in shuffled["splits"][s]["files"]]
        assert all(shuffled["files"][f]["samples"] <= 2 for f in files) and len(files) >= 4
        samples = list(wds.WebDataset([str(dest / f) for f in files], shardshuffle=False))
        assert all(set(s) - {"__key__", "__url__", "__local_path__"} ==
                   {"rgb.png", "mask_00.npy", "camera.json", "pose.json", "meta.json"} for s in samples)
        orders.append([s["__key__"] for s in samples])
    # --compress: the float maps gzipped, decoded by the library as they are
    run_cli("export", procedural_dataset, tmp_path / "gz", "--format", "webdataset", "--compress", "--no-progress",
            check=0)
    gz = json.loads((tmp_path / "gz" / "export.json").read_text())
    assert sum(f["bytes"] for f in gz["files"].values()) < sum(f["bytes"] for f in record["files"].values()) / 2
    for sample in wds.WebDataset([str(tmp_path / "gz" / f) for f in gz["files"]], shardshuffle=False).decode():
        synset, model_id, view = sample["__key__"].split("/")
        want = expected_view(procedural_dataset, records[f"{synset}/{model_id}"], int(view))
        for layer in contract.EXR_LAYERS:
            assert np.array_equal(sample[f"{layer.name}.npy.gz"], want[layer.name]), layer.name
    assert orders[0] == orders[1] and sorted(orders[0]) == sorted(f"{k}/{v:08d}" for k, v in seen)
    assert orders[0] != [f"{k}/{v:08d}" for k, v in seen]
    assert tree(tmp_path / "a") == tree(tmp_path / "b")


def test_parquet_read_back_with_pyarrow_and_datasets(procedural_dataset, exported, tmp_path):
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq

    records = records_by_key(procedural_dataset)
    dest = exported["parquet"]
    record = json.loads((dest / "export.json").read_text())
    layers = [layer.name for layer in contract.EXR_LAYERS]
    rows = 0
    for split in contract.SPLITS:
        for name in record["splits"][split]["files"]:
            assert name.startswith(f"{split}-") and name.endswith(f"-of-{len(record['splits'][split]['files']):05d}.parquet")
            table = pq.read_table(dest / name)
            rows += table.num_rows
            for r in table.to_pylist():
                want = expected_view(procedural_dataset, records[f"{r['synset']}/{r['model_id']}"], r["view"])
                assert r["split"] == split and r["key"] == f"{r['synset']}/{r['model_id']}/{r['view']:08d}"
                for png_name in PNGS:
                    assert r[png_name]["path"].endswith(PNGS[png_name])
                    assert np.array_equal(png(io.BytesIO(r[png_name]["bytes"])), want[png_name])
                folder = procedural_dataset / split / r["synset"] / r["model_id"]
                camera = json.loads((folder / f"frame_{r['view']:08d}_Camera.json").read_text())
                assert r["K"] == camera["K"] and r["world_to_camera"] == camera["world_to_camera"]
                assert r["nocs_centre"] == camera["nocs"]["centre"] and r["azimuth"] == camera["azimuth"]
                assert json.loads(r["camera_json"]) == camera
            for layer in layers:  # the float maps through pyarrow's arrays (docs/reading.md), no Python lists
                column, shape = table[layer].combine_chunks(), []
                while pa.types.is_fixed_size_list(column.type):
                    shape.append(column.type.list_size)
                    column = column.flatten()
                arrays = column.to_numpy().reshape(table.num_rows, *shape)
                for i, r in enumerate(table.select(["synset", "model_id", "view"]).to_pylist()):
                    want = expected_view(procedural_dataset, records[f"{r['synset']}/{r['model_id']}"], r["view"])
                    assert arrays.dtype == np.float32 and np.array_equal(arrays[i], want[layer]), layer
    assert rows == sum(r["views"] for r in records.values())

    # the card's configs: a split per file pattern (a cache of this test's own: the user's cache
    # knows local files by path and size, and an earlier run's files may share both)
    loaded = datasets.load_dataset(str(dest), cache_dir=str(tmp_path / "hf"))
    assert {s: len(d) for s, d in loaded.items()} == {s: v["views"] for s, v in record["splits"].items() if v["views"]}
    for split in loaded:
        numpy_rows = loaded[split].with_format("numpy")
        for i, row in enumerate(loaded[split]):
            want = expected_view(procedural_dataset, records[f"{row['synset']}/{row['model_id']}"], row["view"])
            assert np.array_equal(np.asarray(row["rgb"]), want["rgb"])          # an Image, decoded
            for layer in layers:
                assert np.array_equal(numpy_rows[i][layer], want[layer]), layer


def test_xnocs_is_the_original_layout_byte_for_byte(procedural_dataset, exported):
    dest = exported["xnocs"]
    files = {str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file()}
    views = [(r, v) for r in records_by_key(procedural_dataset).values() for v in range(r["views"])]
    expected = {f"{r['split']}/{r['synset']}/{r['model_id']}/frame_{v:08d}_{t}" for r, v in views
                for t in ("Color_00.png", "Color_01.png", "NOXRayTL_00.png", "NOXRayTL_01.png", "CameraPose.json")}
    assert files - expected == {"README.md", "contact_sheet.png", "export.json", ".shapenetcoco-export"}
    assert expected <= files
    for rel in expected:
        assert (dest / rel).read_bytes() == (procedural_dataset / rel).read_bytes(), rel
    assert not list(dest.rglob("*Layers.exr")) and not list(dest.rglob("*_Camera.json"))
    # the original loaders' globs find one of each per view
    for pattern in ("*Color_00*", "*Color_01*", "*NOXRayTL_00*", "*NOXRayTL_01*", "*CameraPose*"):
        assert len(list(dest.glob(f"*/*/*/{pattern}"))) == len(views)


def exported_in_process(*args) -> None:
    """``shapenetcoco export ARGS --no-progress`` in this process (no interpreter started per export)."""
    from click.testing import CliRunner

    from shapenetcoco import cli

    result = CliRunner().invoke(cli.main, ["export", *map(str, args), "--no-progress"])
    assert result.exit_code == 0, (result.exit_code, result.output, result.exception)


def test_same_input_same_bytes_and_reexport(procedural_dataset, exported, tmp_path):
    for fmt in FORMATS:  # the fixture's exports ran as processes of their own: same bytes either way
        again = tmp_path / fmt
        exported_in_process(procedural_dataset, again, "--format", fmt)
        assert tree(again) == tree(exported[fmt]), fmt
    # an earlier export's DEST is ours: exported again with other shards, the files it no longer makes go
    dest = tmp_path / "webdataset"
    exported_in_process(procedural_dataset, dest, "--format", "webdataset", "--shard-size", "1")
    assert len(list(dest.glob("*.tar"))) == sum(r["views"] for r in records_by_key(procedural_dataset).values())
    exported_in_process(procedural_dataset, dest, "--format", "webdataset")
    assert tree(dest) == tree(exported["webdataset"])
    # a user's file in our DEST stays
    (dest / "notes.txt").write_text("mine\n")
    exported_in_process(procedural_dataset, dest, "--format", "webdataset")
    assert (dest / "notes.txt").read_text() == "mine\n"


def one_line(result, code: int, needle: str) -> None:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == code and len(lines) == 1 and needle in lines[0], (result.returncode, result.stderr)


def test_dest_rules(procedural_dataset, tmp_path):
    """Each refusal is one line and exit 2 (in process: the CLI's own handling, no interpreter
    started per refusal); a DEST that is an empty folder is taken, in a real process."""

    def refused(*args, needle: str) -> None:
        line = cli_error("export", *args)
        assert needle in line, line

    out = procedural_dataset
    refused(out, out / "inside", "--format", "parquet", needle="lies inside OUT")
    refused(out, out, "--format", "parquet", needle="lies inside OUT")
    refused(out, out.parent, "--format", "parquet", needle="holds OUT")
    (tmp_path / "file").write_text("x")
    refused(out, tmp_path / "file", "--format", "xnocs", needle="is a file, not a folder")
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "data.bin").write_text("x")
    refused(out, tmp_path / "theirs", "--format", "webdataset", needle="not made by shapenetcoco export")
    refused(out, tmp_path / "no" / "dest", "--format", "webdataset", needle="does not exist")
    (tmp_path / "link").symlink_to(tmp_path / "theirs")
    refused(out, tmp_path / "link", "--format", "webdataset", needle="symbolic link")
    refused(tmp_path / "theirs", tmp_path / "d", "--format", "webdataset", needle="not a dataset")
    refused(out, tmp_path / "d", "--format", "xnocs", "--shuffle", "1", needle="--shuffle")
    refused(out, tmp_path / "d", "--format", "parquet", "--shard-size", "5 parsecs", needle="--shard-size")
    refused(out, tmp_path / "d", "--format", "parquet", "--maps", "rgb,normals", needle="normals")
    assert not (tmp_path / "d").exists() and not (tmp_path / "no").exists()
    (tmp_path / "empty").mkdir()
    run_cli("export", out, tmp_path / "empty", "--format", "xnocs", "--no-progress", check=0)


@pytest.mark.parametrize("fmt", ["parquet", "webdataset"])
def test_disk_full_exit_3_then_the_same_command_finishes(procedural_dataset, exported, tmp_path, fmt):
    """parquet fills the disk on the way (its size is known only once written); webdataset's room
    is checked first. Either way: one line, exit 3, nothing half-written; with room the same
    command gives the bytes of an export on a roomy disk."""
    size = sum(p.stat().st_size for p in exported[fmt].iterdir() if p.is_file())
    with tmpfs(tmp_path / "small", f"{max(64, size // 3 // 1024)}k") as disk:
        dest = disk / "dest"
        result = run_cli("export", procedural_dataset, dest, "--format", fmt, "--no-progress")
        one_line(result, 3, "full" if fmt == "parquet" else "free")
        left = [p for p in disk.rglob("*") if p.is_file()]
        assert not [p for p in left if p.suffix in (".parquet", ".tar") or p.name == "export.json"], left
        subprocess.run(["mount", "-o", f"remount,size={4 * size // 1024 + 1024}k", str(disk)], check=True)
        run_cli("export", procedural_dataset, dest, "--format", fmt, "--no-progress", check=0)
        assert tree(dest) == tree(exported[fmt])


def test_the_card_in_out_and_in_each_export(procedural_dataset, exported, tmp_path):
    from shapenetcoco.verify import verify

    out = procedural_dataset
    text = (out / "README.md").read_text()
    records = list(records_by_key(out).values())
    rows, total, size = card.read_counts(text)
    assert rows == card.counts(records) and total == [len(records), sum(r["views"] for r in records)]
    assert size == "n<1K" and text.startswith("---\nlicense: cc0-1.0\n") and "configs:" in text
    assert str(out) not in text and str(Path.home()) not in text
    for needle in ("## Camera", "--seed 5", "## Sources and licences", "## Object coverage", "](contact_sheet.png)",
                   "shapenetcoco.open_dataset", "@inproceedings"):
        assert needle in text, needle
    assert png(out / "contact_sheet.png").shape[1] == 4 * 128 + 3 * 2
    for fmt, dest in exported.items():
        assert card.read_counts((dest / "README.md").read_text())[:2] == (rows, total)
        assert (dest / "contact_sheet.png").read_bytes() == (out / "contact_sheet.png").read_bytes()
    assert '"train-*.parquet"' in (exported["parquet"] / "README.md").read_text()

    import datasets  # the card's configs make OUT itself loadable (its RGB images)

    loaded = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "hf"))
    assert {s: len(d) for s, d in loaded.items()} == {s: sum(r["views"] for r in records if r["split"] == s)
                                                      for s in contract.SPLITS if any(r["split"] == s for r in records)}
    # verify holds the card to the manifest
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "README.md").write_text(text.replace(f"| {total[0]} | {total[1]} |", f"| {total[0] + 1} | {total[1]} |"))
    report = verify(copy, quick=True, progress=False)
    assert any(p.check == "card" and "in all" in p.message for p in report.all_problems())
    (copy / "README.md").unlink()
    report = verify(copy, quick=True, progress=False)
    assert not report.all_problems() and any(n.check == "card" for n in report.all_notes())


def test_the_cards_command_makes_the_same_dataset(procedural_dataset, procedural_again):
    """The card's equivalent command, run (conftest's procedural_again), gives the same config and
    the same files."""
    assert card_command(procedural_dataset)[:3] == ["shapenetcoco", "generate", "OUT"]
    again = procedural_again
    meta = [json.loads((d / "dataset.json").read_text()) for d in (procedural_dataset, again)]
    assert meta[0]["config"] == meta[1]["config"]
    assert (again / "manifest.jsonl").read_bytes() == (procedural_dataset / "manifest.jsonl").read_bytes()
    assert (again / "README.md").read_bytes() == (procedural_dataset / "README.md").read_bytes()
    assert (again / "contact_sheet.png").read_bytes() == (procedural_dataset / "contact_sheet.png").read_bytes()


@pytest.mark.parametrize("variant,given", [("coco", {}), ("coco", {"samples": 4}), ("coco", {"quality": "draft"}),
                                           ("coco", {"quality": "high"}), ("plain", {})])
def test_the_cards_command_gives_the_same_samples(variant, given):
    """The card's command gives ``--samples`` only where it keeps the config: the coco preset's
    panorama-lit views render 12 samples, which ``--samples 14`` would raise to 14."""
    import shlex

    from shapenetcoco import options

    config = options.render_settings(variant, **given).record()
    words = shlex.split(card.command({"config": config, "variant": variant}, []))
    value = {w: words[i + 1] for i, w in enumerate(words[:-1]) if w.startswith("--")}
    again = options.render_settings(value["--variant"], quality=value["--quality"],
                                    samples=int(value["--samples"]) if "--samples" in value else None)
    assert (again.samples, again.environment_samples) == (config["samples"], config["environment_samples"])
    assert ("--samples" in value) == (config["environment_samples"] == 0)


def test_shard_sizes_and_keys():
    assert parse_shard_size("500MB").bytes == 500 * 10 ** 6 and parse_shard_size("2gb").bytes == 2 * 10 ** 9
    assert parse_shard_size("1000").samples == 1000
    for bad in ("0", "1.5", "5KB", "big", "-3"):
        with pytest.raises(Exception, match="--shard-size"):
            parse_shard_size(bad)

    class View:
        index = 7

        class instance:
            synset, model_id = "mugs", "shelf/a.b c_é-1"

    key = sample_key(View)
    assert key == "mugs/shelf%2Fa%2Eb%20c_%C3%A9-1/00000007" and "." not in key
