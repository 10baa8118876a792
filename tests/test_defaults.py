"""One table of defaults: each entry is the value that every reader of it uses.

- ``pipeline/job.py`` ``DEFAULTS`` (optional job keys): the schema's own documentation says
  it, ``check_job`` and ``with_defaults`` use it, the worker reads no default of its own,
  and ``RenderSettings`` starts from it;
- ``pipeline/defaults.py`` ``GENERATE`` (the command line's defaults): the click option, the
  settings objects and the embedded default's instance count use it.

Pure Python, no Blender.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import pytest

from shapenetcoco import cli, options
from shapenetcoco.pipeline import job
from shapenetcoco.pipeline.defaults import GENERATE, load_preset, preset_names
from shapenetcoco.pipeline.settings import QUALITY, RenderSettings, RunSettings
from shapenetcoco.sources import catalog
from shapenetcoco.sources.select import SourceOptions, find_items

ROOT = Path(__file__).resolve().parent.parent


def minimal_job(tmp_path: Path) -> dict:
    """A job with every required key and no optional one."""
    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\n")
    return {"version": job.JOB_VERSION, "mesh": {"path": str(mesh)}, "nocs": {"centre": [0, 0, 0], "diagonal": 1.0},
            "render": {"width": 8, "height": 6, "samples": 1, "layers": 1, "seed": 0, "clip_start": 0.01,
                       "clip_end": 10.0},
            "views": [{"index": 0, "K": [[8, 0, 3.5], [0, 8, 2.5], [0, 0, 1]],
                       "world_to_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]],
                       "lights": [{"matrix_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]],
                                   "energy": 1.0, "size": 0.5}]}],
            "raw_dir": str(tmp_path / "raw")}


def documented_defaults() -> dict[str, set[str]]:
    """key name -> the defaults job.py's docstring states for it ("optional, default X")."""
    doc = re.sub(r"\s+", " ", job.__doc__)
    found: dict[str, set[str]] = {}
    entries = re.split(r"(?=``\w+`` \()", doc)
    for entry in entries:
        name = re.match(r"``(\w+)`` \(", entry)
        said = re.search(r"optional, default (\{\}|\[\]|\[[^\]]*\]|\"[^\"]*\"|[\w.]+)", entry)
        if name and said:
            found.setdefault(name.group(1), set()).add(said.group(1))
    return found


@pytest.mark.parametrize("key", sorted(job.DEFAULTS))
def test_job_default_is_documented(key):
    stated = documented_defaults().get(key.rsplit(".", 1)[-1], set())
    assert json.dumps(job.DEFAULTS[key]) in stated, (key, job.DEFAULTS[key], stated)


@pytest.mark.parametrize("key", sorted(job.DEFAULTS))
def test_job_default_is_what_a_job_without_it_gets(key, tmp_path):
    plain = minimal_job(tmp_path)
    job.check_job(plain)  # accepted without the key
    filled = job.with_defaults(plain)
    where, _, leaf = key.rpartition(".")
    if key == "world":  # an absent world is an empty one, whose keys then take their defaults
        assert filled["world"] == {k.split(".")[1]: v for k, v in job.DEFAULTS.items() if k.startswith("world.")}
        value = {}
    elif where == "render":
        value = filled["render"][leaf]
    elif where == "world":
        value = filled["world"][leaf]
    elif where == "views[]":
        value = filled["views"][0][leaf] if leaf != "lights" else job.with_defaults(
            {**plain, "views": [{k: v for k, v in plain["views"][0].items() if k != "lights"}]})["views"][0][leaf]
    else:
        assert where == "views[].lights[]", key
        value = filled["views"][0]["lights"][0][leaf]
    assert value == job.DEFAULTS[key]
    assert plain == minimal_job(tmp_path), "with_defaults changed the job it was given"


def test_the_worker_reads_no_default_of_its_own():
    """Every optional key the worker reads comes from the filled job: no ``.get(key, fallback)``
    of a table key in blender_scripts/, and the worker fills each job before it renders it."""
    leaves = {k.rsplit(".", 1)[-1] for k in job.DEFAULTS}
    fallbacks = []
    for path in sorted((ROOT / "blender_scripts").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
                    and len(node.args) == 2 and isinstance(node.args[0], ast.Constant)
                    and node.args[0].value in leaves):
                fallbacks.append(f"{path.name}:{node.lineno}: .get({node.args[0].value!r}, ...)")
    assert not fallbacks, fallbacks
    assert "run_job(with_defaults(job))" in (ROOT / "blender_scripts" / "worker.py").read_text()


def test_render_settings_start_from_the_job_defaults():
    fields = {f.name: f.default for f in dataclasses.fields(RenderSettings)}
    shared = [k for k in job.DEFAULTS if k.startswith("render.") and k[len("render."):] in fields
              and fields[k[len("render."):]] is not dataclasses.MISSING]  # the rest come from the presets
    assert len(shared) >= 7, shared
    for key in shared:
        assert fields[key[len("render."):]] == job.DEFAULTS[key], key


def generate_option(name: str):
    return next(p for p in cli.generate.params if p.name == name)


CLICK_NAMES = {"split": "split_text", "workers": "workers_text"}


@pytest.mark.parametrize("key", sorted(set(GENERATE) - {"limit"}))
def test_generate_option_default_is_the_table_entry(key):
    option = generate_option(CLICK_NAMES.get(key, key))
    assert option.default == GENERATE[key], (key, option.default)
    assert option.show_default, f"--{key} should show its default in --help and docs/cli.md"


def test_settings_objects_use_the_table():
    run = {f.name: f.default for f in dataclasses.fields(RunSettings)}
    for key in ("timeout", "device", "executor"):
        assert run[key] == GENERATE[key], key
    settings = options.render_settings(GENERATE["variant"])
    for key in ("seed", "lighting", "quality", "engine"):
        assert getattr(settings, key) == GENERATE[key], key


def test_embedded_default_instance_count():
    assert GENERATE["limit"] == catalog.PROCEDURAL_INSTANCES
    items, cats, _ = find_items(SourceOptions(categories="cars,chairs", seed=0))
    assert len(items) == GENERATE["limit"] * len(cats) == GENERATE["limit"] * 2
    assert f"embedded default: {GENERATE['limit']}" in generate_option("limit").help


def test_presets_and_quality_levels_name_settings():
    fields = {f.name for f in dataclasses.fields(RenderSettings)}
    assert GENERATE["variant"] in preset_names()
    for variant in preset_names():
        assert set(load_preset(variant)) <= fields, variant
    for level, keys in QUALITY.items():
        assert set(keys) <= fields, level
