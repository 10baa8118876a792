"""The speed work: the object's box rendered instead of the whole image, the one-render peel,
and the --quality levels.

- A cropped render gives the same pixels as the whole image (noisy RGB bit for bit; the
  peel maps equal), the raw EXRs stay full size, zero outside the box.
- The one-render peel (``peel_mode: "portal"``: rays sent back from a sphere around the
  scene) gives the maps of the two-render peel: the same hit counts and first layers, the
  last hit to float rounding, also for 12 hits per ray with --layers 3.
- ``--quality`` levels apply over the preset and are checked; the job's new keys are
  checked naming the field.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import planes_mesh
from shapenetcoco.meshes import prepare
from shapenetcoco import options
from shapenetcoco.pipeline import plan
from shapenetcoco.dataset.exr import read_channels
from shapenetcoco.pipeline import composite
from shapenetcoco.pipeline.job import RAW_BOX_SUFFIX, RAW_PEEL, RAW_RGB, JobError, check_job, raw_name
from shapenetcoco.errors import ArgError
from shapenetcoco.pipeline.blender import WorkerProcess
from shapenetcoco.pipeline.settings import QUALITY
from shapenetcoco.sources.items import MeshItem

W, H = 128, 96


def job_for(tmp_path: Path, item: MeshItem, source, variant="plain", views=3, layers=1, sampling=None, **render):
    config = options.render_settings(variant, views=views, width=W, height=H, layers=layers, seed=2,
                                     **(sampling or {}))
    mesh = prepare.prepare(item, tmp_path / "prep", source)
    background = None
    if variant == "coco":  # the panorama lights the object
        from shapenetcoco.sources.backgrounds import open_source

        background = open_source("panoramas")
    job, _, _ = plan.build_job(item, mesh, config, str(tmp_path / "raw"), background)
    job["render"].update(render)
    return job


def run(tmp_path: Path, worker: WorkerProcess, job: dict, name: str, **render) -> tuple[Path, dict]:
    job = json.loads(json.dumps(job))
    job["render"].update(render)
    job["raw_dir"] = str(tmp_path / name)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(job))
    return tmp_path / name, worker.run(path, 600)


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    w = WorkerProcess(tmp_path_factory.mktemp("log") / "worker.log")
    w.start()  # here, not in the first test: a fixture of BLENDER_FIXTURES starts Blender (conftest)
    yield w
    w.close()


def last_hit_agrees(a: dict, b: dict, mask: np.ndarray) -> float:
    """Share of object pixels whose last-hit NOCS, depth and albedo agree to 1e-3."""
    diff = np.zeros(mask.shape)
    for name in ("nocs_last.R", "nocs_last.G", "nocs_last.B", "depth_last.X"):
        diff = np.maximum(diff, np.abs(a[name] - b[name]))
    return float((diff[mask] < 1e-3).mean())


def test_cropped_renders_equal_the_whole_image(tmp_path, worker):
    item = MeshItem("cars", "02958343", "crop-car", procedural=("cars", 0, 0))
    job = job_for(tmp_path, item, tmp_path / "src", variant="coco", denoise="none", samples=4)
    whole, _ = run(tmp_path, worker, job, "whole", crop=False, peel_mode="two_pass")
    box, timings = run(tmp_path, worker, job, "box", crop=True, crop_margin=2)
    assert timings["per_view"]["peel"] and all(t > 0 for t in timings["per_view"]["peel_last"])
    for view in job["views"]:
        i = view["index"]
        a, b = read_channels(whole / raw_name(RAW_RGB, i)), composite.read_raw_rgb(box, i)
        assert a["A"].shape == b["A"].shape == (H, W)
        assert (box / (raw_name(RAW_RGB, i) + RAW_BOX_SUFFIX)).exists()  # the box alone was written
        for c in "RGBA":  # Cycles' samples do not depend on the border: the same pixels
            assert np.array_equal(a[c], b[c]), (i, c)
        a, b = read_channels(whole / raw_name(RAW_PEEL, i)), composite.read_raw(box / raw_name(RAW_PEEL, i))
        mask = np.rint(a["hits.X"]) >= 1
        assert mask.sum() > 100
        assert np.array_equal(np.rint(a["hits.X"]), np.rint(b["hits.X"])), i  # nothing lost outside the box
        for name in ("nocs_0.R", "nocs_0.G", "nocs_0.B", "depth_0.X"):
            assert np.abs(a[name] - b[name])[mask].max() < 1e-4, (i, name)
            assert not b[name][~mask].any()
        assert last_hit_agrees(a, b, mask) > 0.999, i
        assert np.abs(a["albedo_last.G"] - b["albedo_last.G"])[mask].mean() < 1e-3


def test_one_render_peel_equals_two_renders_for_many_hits(tmp_path, worker):
    item = MeshItem("chairs", "03001627", "planes", path=planes_mesh(tmp_path / "planes.obj"))
    # the planes are stacked along z, the front: rays from azimuths near 0 cross all 12
    job = job_for(tmp_path, item, None, layers=3, rgb=False, sampling={"elevation": "0,10", "azimuth": "-20,20"})
    two, _ = run(tmp_path, worker, job, "two", peel_mode="two_pass", crop=False)
    one, timings = run(tmp_path, worker, job, "one", peel_mode="portal", crop=True)
    assert len(timings["per_view"]["peel"]) == len(job["views"])
    for view in job["views"]:
        i = view["index"]
        a, b = composite.read_raw(two / raw_name(RAW_PEEL, i)), composite.read_raw(one / raw_name(RAW_PEEL, i))
        hits = np.rint(a["hits.X"])
        mask = hits >= 1
        assert hits.max() == 12
        assert np.array_equal(hits, np.rint(b["hits.X"]))
        for k in range(3):
            for c in ("nocs_%d.R" % k, "nocs_%d.B" % k, "depth_%d.X" % k):
                assert np.abs(a[c] - b[c])[mask].max() < 1e-4, (i, c)
        assert last_hit_agrees(a, b, mask) > 0.999, i
        z = b["depth_last.X"][hits == 12]
        assert z.size and (z > b["depth_0.X"][hits == 12]).all()  # the last of 12, behind the first


def test_quality_levels():
    base = options.render_settings("coco")
    assert base.quality == "default"
    for level, keys in QUALITY.items():
        config = options.render_settings("coco", quality=level)
        assert config.quality == level
        for key, value in keys.items():
            assert getattr(config, key) == value
    assert options.render_settings("coco", quality="draft", samples=5).samples == 5  # options go over levels
    with pytest.raises(ArgError, match="--quality"):
        options.render_settings("coco", quality="best")


def test_quality_option_states_psnr():
    from click.testing import CliRunner

    from shapenetcoco.cli import main

    text = CliRunner().invoke(main, ["generate", "--help"], terminal_width=200).output
    assert "--quality" in text
    for level in QUALITY:
        assert level in text
    assert text.count("dB") >= len(QUALITY)


@pytest.mark.parametrize("key,value,message", [
    ("crop", 1, "render.crop: expected true or false"),
    ("crop_margin", -1, "render.crop_margin"),
    ("adaptive_threshold", 2, "render.adaptive_threshold"),
    ("denoise_quality", "best", "render.denoise_quality"),
    ("denoise_passes", "depth", "render.denoise_passes"),
    ("peel_mode", "one", "render.peel_mode"),
    ("peel", "yes", "render.peel: expected true or false"),
])
def test_new_job_keys_are_checked(tmp_path, key, value, message):
    item = MeshItem("cars", "02958343", "keys-car", procedural=("cars", 0, 0))
    config = options.render_settings("plain", views=1, width=W, height=H)
    mesh = prepare.prepare(item, tmp_path / "prep", tmp_path / "src")
    job, _, _ = plan.build_job(item, mesh, config, str(tmp_path / "raw"), None)
    check_job(job)
    job["render"][key] = value
    with pytest.raises(JobError, match=message):
        check_job(job)
