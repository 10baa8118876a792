"""A new user's rough edges: every bad option answers one line naming the option given and
its value, help text for every option and whole short help for every command, the
``--meshes`` axes (``--up``/``--front``), the in-frame distance warning, an always-present
failures.jsonl, and records that name no folder of this machine.

Most tests here stop before any render (arguments are refused first) and run without
Blender; the two that render are marked ``blender``. The generate command is named through
``cli.generate.name`` so that conftest's module scan leaves the fast tests in the fast run.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from conftest import ROOT, cli_error, run_cli
from shapenetcoco.sources import catalog
from shapenetcoco.geometry import cameras
from shapenetcoco import cli, options
from shapenetcoco.meshes import prepare
from shapenetcoco.pipeline import defaults
from shapenetcoco.sources.items import FRONT_AXES, UP_AXES, orientation
from shapenetcoco.dataset.exr import read_channels

GEN = cli.generate.name


@pytest.fixture
def mesh_folder(tmp_path) -> Path:
    folder = tmp_path / "meshes"
    folder.mkdir()
    (folder / "thing.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return folder


# ------------------------------------------------------------------ bad options, one line each


@pytest.mark.parametrize("args, line", [
    (["--height", "5"], "--height: must be between 8 and 16384 pixels, got 5"),
    (["--width", "9"], "--width: 9 gives a height of 7 px at the preset's 640x480 aspect, outside 8..16384; "
                       "give --height too"),
    (["--width", "20000"], "--width: must be between 8 and 16384 pixels, got 20000"),
    (["--height", "16384"], "--height: 16384 gives a width of 21845 px at the preset's 640x480 aspect, "
                            "outside 8..16384; give --width too"),
    (["--width", "9", "--height", "3"], "--height: must be between 8 and 16384 pixels, got 3"),
    (["--views", "0"], "--views: must be between 1 and 10000, got 0"),
    (["--samples", "0"], "--samples: must be between 1 and 65536, got 0"),
    (["--layers", "65"], "--layers: must be between 1 and 64, got 65"),
    (["--focal", "0.5"], "--focal: must be at least 1 pixel, got 0.5"),
    (["--cx", "700"], "--cx: principal point 700.0 is outside the image"),
    (["--cy", "-3"], "--cy: principal point -3.0 is outside the image"),
    (["--distance", "far"], "--distance: expected 'LO,HI' or one number, got 'far'"),
    (["--distance", "3,2"], "--distance: expected 'LO,HI' with LO <= HI, got '3,2'"),
    (["--distance", "1,2,3"], "--distance: expected 'LO,HI' with LO <= HI, got '1,2,3'"),
    (["--distance", "0.4"], "--distance: must be more than 0.5 diagonals (the camera would be inside the "
                            "object), got '0.4'"),
    (["--elevation", "-100,0"], "--elevation: must lie within [-90, 90] degrees, got '-100,0'"),
    (["--azimuth", "0,400"], "--azimuth: must lie within [-360, 360] degrees, got '0,400'"),
    (["--azimuth", "nan"], "--azimuth: expected finite numbers, got 'nan'"),
    (["--workers", "0"], "--workers: must be between 1 and 256, got 0"),
    (["--workers", "many"], "--workers: must be a number or auto, got 'many'"),
    (["--timeout", "0"], "--timeout: must be > 0 seconds, got 0.0"),
    (["--memory-limit", "100"], "--memory-limit: must be at least 256 MB, got 100"),
    (["--threads", "0"], "--threads: must be between 1 and 1024, got 0"),
    (["--gpus", "a"], "--gpus: expected indices like 0,1, got 'a'"),
    (["--shard", "4/4"], "--shard: expected 0 <= I < N, got '4/4'"),
    (["--ray-address", "auto"], "--ray-address: only with --executor ray"),
    (["--limit", "0"], "--limit: must be >= 1, got 0"),
    (["--up", "z"], "--up: only for --meshes and --bop (ShapeNet and the embedded default are in ShapeNet's "
                    "frame already)"),
    (["--front", "+x"], "--front: only for --meshes and --bop (ShapeNet and the embedded default are in "
                        "ShapeNet's frame already)"),
    (["--meshes", "MESHES", "--category", "chairs", "--up", "z", "--front", "-z"],
     "--front: -z is along --up z; the front must be perpendicular to up (e.g. -y)"),
    (["--meshes", "MESHES", "--category", "chairs", "--front", "+y"],
     "--front: +y is along --up y; the front must be perpendicular to up (e.g. -z)"),
    (["--meshes", "MESHES"], "--category: required with --meshes (e.g. --category chairs)"),
    (["--lighting", "environment", "--variant", "plain"],
     "--lighting: environment lights the object with the panorama behind it, so it needs --backgrounds "
     "panoramas (this run's backgrounds: white); use auto or camera"),
    (["--lighting", "environment", "--backgrounds", "skimage"],
     "--lighting: environment lights the object with the panorama behind it, so it needs --backgrounds "
     "panoramas (this run's backgrounds: skimage); use auto or camera"),
])
def test_each_bad_option_names_itself_and_its_value(tmp_path, mesh_folder, args, line):
    args = [str(mesh_folder) if a == "MESHES" else a for a in args]
    assert cli_error(GEN, tmp_path / "out", *args) == f"shapenetcoco {GEN}: error: {line}"
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, line", [
    (["--variant", "foo"], "Invalid value for '--variant': 'foo' is not one of 'coco', 'plain'."),
    (["--up", "x"], "Invalid value for '--up': 'x' is not one of 'y', 'z'."),
    (["--front", "z"], "Invalid value for '--front': 'z' is not one of '-z', '+z', '-x', '+x', '-y', '+y'."),
    (["--lighting", "sun"], "Invalid value for '--lighting': 'sun' is not one of 'auto', 'camera', 'environment'."),
])
def test_choices_are_refused_in_one_line(tmp_path, args, line):
    """Enumerations are click choices (``--variant`` of the presets in manifests/variants/); the
    console entry point answers in one line too."""
    result = run_cli(GEN, tmp_path / "out", *args)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and lines[0].endswith(f"{GEN}: error: {line} (see --help)")


def test_variant_is_a_choice_of_the_presets():
    variant = next(p for p in cli.generate.params if p.name == "variant")
    assert isinstance(variant.type, click.Choice)
    assert list(variant.type.choices) == defaults.preset_names() == ["coco", "plain"]


def test_front_and_elevation_values_starting_with_a_minus_are_values(tmp_path, mesh_folder):
    """``--front -z`` and ``--elevation -15,0`` parse as values, not as options."""
    line = cli_error(GEN, tmp_path / "out", "--meshes", mesh_folder, "--category", "chairs", "--front", "-z",
                     "--elevation", "-15,0", "--views", "0")
    assert line.endswith("--views: must be between 1 and 10000, got 0")


def test_image_size_keeps_the_aspect_and_the_given_sides():
    preset = defaults.load_preset("coco")
    assert options.image_size(preset, 64, None) == (64, 48)
    assert options.image_size(preset, None, 48) == (64, 48)
    assert options.image_size(preset, 10, None) == (10, 8)  # the smallest width at 4:3
    assert options.image_size(preset, 9, 9) == (9, 9)
    settings = options.render_settings("coco", width=64)
    assert (settings.width, settings.height) == (64, 48) and math.isclose(settings.fx, 617.1 / 10)


def test_lighting_is_recorded_in_the_config():
    assert options.render_settings("coco").record()["lighting"] == "auto"
    assert options.render_settings("coco", lighting="camera").lighting == "camera"
    options.check_lighting("environment", "panoramas")  # the coco default
    for lighting in ("auto", "camera"):
        options.check_lighting(lighting, "white")
    with pytest.raises(options.ArgError, match="^--lighting: expected one of auto, camera, environment"):
        options.render_settings("coco", lighting="sun")
    help_text = next(p for p in cli.generate.params if p.name == "lighting").help
    assert help_text.startswith("auto: the panorama lights the object when backgrounds are panoramas, else the "
                                "paper's camera-relative lights")


# ------------------------------------------------------------------ distance below the in-frame limit


def test_frame_limit_is_where_the_bounding_sphere_stops_fitting():
    for settings in (options.render_settings("coco"), options.render_settings("plain", width=96, height=72),
                     options.render_settings("coco", focal=300, cx=100, cy=300)):
        intr = settings.intrinsics
        limit = options.frame_limit(intr)
        assert cameras.sphere_fits(intr, limit * (1 + 1e-9), 0.5)
        assert not cameras.sphere_fits(intr, limit * (1 - 1e-6), 0.5)
    assert round(options.frame_limit(options.render_settings("coco").intrinsics), 3) == 1.392  # preset: 1.4


def test_distance_warning_names_the_limit():
    assert options.distance_warning(options.render_settings("coco"), given=False) is None
    assert options.distance_warning(options.render_settings("plain"), given=False) is None
    near = options.render_settings("coco", distance="1.2,2")
    assert options.distance_warning(near, given=True) == (
        "warning: --distance: 1.2 diagonals is below 1.39, the closest distance at which the object's bounding "
        "sphere fits the 640x480 image (f = 617.1 px); views nearer than that may cut the object off at the "
        "image border")
    long_lens = options.render_settings("coco", focal=1200)  # the preset's 1.4 is too near at f = 1200 px
    assert options.distance_warning(long_lens, given=False).startswith(
        "warning: --distance (preset coco): 1.4 diagonals is below 2.58, ")


def test_ranges_take_one_value_or_lo_hi():
    s = options.render_settings("coco", distance="2", elevation="-10,30", azimuth="45")
    assert (s.distance, s.elevation, s.azimuth) == ((2.0, 2.0), (-10.0, 30.0), (45.0, 45.0))
    for name in ("distance", "elevation", "azimuth"):
        help_text = next(p for p in cli.generate.params if p.name == name).help
        assert "LO,HI (uniform) or one value" in help_text, name


# ------------------------------------------------------------------ help text


def walk(command: click.Command, path: tuple[str, ...] = ()):
    yield path, command
    if isinstance(command, click.Group):
        for name in command.list_commands(click.Context(command)):
            yield from walk(command.get_command(click.Context(command), name), (*path, name))


def test_every_option_has_help_and_every_short_help_is_whole():
    problems = []
    for path, command in walk(cli.main):
        name = " ".join(("shapenetcoco", *path))
        for param in command.params:
            if isinstance(param, click.Option) and not param.hidden and not (param.help or "").strip():
                problems.append(f"{name} {param.opts[0]}: no help text")
        if isinstance(command, click.Group):
            names = command.list_commands(click.Context(command))
            width = 80 - 6 - max(map(len, names))  # what click's help gives each command's line
            for sub in names:
                short = command.get_command(click.Context(command), sub).get_short_help_str(width)
                if not short or short.endswith("...") or len(short) > width:
                    problems.append(f"{name} {sub}: short help {short!r} is cut or too long for one line")
            text = command.get_help(click.Context(command, info_name=name))
            if "..." in text.split("Commands:")[-1]:
                problems.append(f"{name} --help: a command line is cut:\n{text}")
    assert not problems, "\n".join(problems)


def test_help_lines_are_whole_in_the_real_help():
    result = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "--help"], cwd=ROOT, capture_output=True,
                            text=True, env=dict(os.environ, COLUMNS="80"))
    commands = result.stdout.split("Commands:")[1]
    assert "..." not in commands and re.search(r"chamfer +2-way Chamfer distance between two point sets\.\n", commands)


def test_defaults_are_shown():
    """Every option with a default shows it (click's [default: ...], or the help text says it)."""
    problems = []
    for path, command in walk(cli.main):
        for param in command.params:
            if not isinstance(param, click.Option) or param.is_flag or param.hidden or param.name == "help":
                continue
            text, default = param.help or "", param.get_default(click.Context(command), call=False)
            if default not in (None, (), getattr(click.core, "UNSET", None)) and not param.show_default and "default" not in text.lower():
                problems.append(f"{' '.join(path)} {param.opts[0]}: default {default!r} not shown")
    assert not problems, "\n".join(problems)
    chamfer = CliRunner().invoke(cli.main, ["chamfer", "--help"]).output
    assert "[default: none, every point is" in chamfer and "8000" in chamfer


# ------------------------------------------------------------------ preview -o, verify OUT


def test_preview_says_o_is_required(tmp_path):
    inst = tmp_path / "inst"
    inst.mkdir()
    (inst / "frame_00000000_Color_00.png").write_bytes(b"")
    assert cli_error("preview", inst) == ("shapenetcoco preview: error: -o: required: nothing to write; give -o "
                                          "FILE.png (or --ply FILE.ply / --html FILE.html for the point cloud)")
    dataset = tmp_path / "ds"
    dataset.mkdir()
    (dataset / "dataset.json").write_text("{}")
    assert cli_error("preview", dataset) == ("shapenetcoco preview: error: -o: required: nothing to write; give "
                                             "-o FILE.png (a dataset folder gives a grid image only)")
    output = next(p for p in __import__("shapenetcoco.preview").preview.command.params if p.name == "output")
    assert "Required, unless --ply or --html is given" in output.help


def test_verify_names_what_out_is(tmp_path):
    assert cli_error("verify", "/nonexistent") == "shapenetcoco verify: error: OUT: /nonexistent does not exist"
    assert cli_error("verify", tmp_path / "no" / "such") == \
        f"shapenetcoco verify: error: OUT: {tmp_path / 'no' / 'such'} does not exist"
    (tmp_path / "file").write_text("x")
    assert cli_error("verify", tmp_path / "file").endswith("is a file, not a dataset folder")
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    assert cli_error("verify", tmp_path / "link").endswith("does not exist (a broken link)")
    (tmp_path / "empty").mkdir()
    assert cli_error("verify", tmp_path / "empty").endswith("is not a dataset (no dataset.json or manifest.jsonl)")


# ------------------------------------------------------------------ --up / --front


@pytest.mark.parametrize("up", UP_AXES)
@pytest.mark.parametrize("front", FRONT_AXES)
def test_frame_rotation_takes_up_to_y_and_front_to_minus_z(up, front):
    if front[1] == up:
        with pytest.raises(ValueError):
            prepare.frame_rotation(up, front)
        return
    R = prepare.frame_rotation(up, front)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    axis = {"x": 0, "y": 1, "z": 2}
    u, f = np.zeros(3), np.zeros(3)
    u[axis[up]] = 1.0
    f[axis[front[1]]] = -1.0 if front[0] == "-" else 1.0
    assert np.array_equal(R @ u, [0, 1, 0]) and np.array_equal(R @ f, [0, 0, -1])
    points = np.random.default_rng(0).normal(size=(20, 3))
    assert np.array_equal(prepare.to_shapenet_frame(points, up, front), points @ R.T)


def test_orientation_defaults():
    assert orientation(None, None, meshes=True) == ("y", "-z")  # ShapeNet v2
    assert orientation("z", None, meshes=True) == ("z", "-y")  # Blender's front view
    assert orientation("z", "+x", meshes=True) == ("z", "+x")
    assert orientation(None, None, meshes=False) is None
    assert prepare.frame_rotation("y", "-z").tolist() == np.eye(3).tolist()


# ------------------------------------------------------------------ failures.jsonl


class FailingExecutor:
    """Reports every instance as failed (a bad mesh), without Blender."""

    def run(self, spec, items, on_result, stop, warn=None):
        for item in items:
            on_result(item, None, prepare.MeshError(f"mesh {item.model_id} has no faces"))


def test_failures_jsonl_is_always_written(tmp_path):
    from shapenetcoco.dataset.out import write_index
    from shapenetcoco.pipeline.driver import Generator, dataset_record
    from shapenetcoco.dataset.merge import read_shard
    from shapenetcoco.pipeline.settings import RunSettings
    from shapenetcoco.sources.select import SourceOptions, find_items

    out = tmp_path / "out"
    items, cats, source = find_items(SourceOptions(categories="cars", limit=1, seed=0))
    settings = options.render_settings("plain").replace(source=source)
    run = RunSettings(out=out, progress=False)

    def once(todo):
        gen = Generator(out, settings, todo, {i.key: "train" for i in items}, progress=False)
        gen.prepare_out()
        return gen.run(FailingExecutor(), run)

    assert once(items).failed == 1
    lines = (out / "failures.jsonl").read_text().splitlines()
    assert [json.loads(line)["reason"] for line in lines] == [f"mesh {items[0].model_id} has no faces"]
    with pytest.raises(ValueError, match="has failed instances"):
        read_shard(out)
    assert once([]).failed == 0  # nothing failed this time: the file is there, empty
    assert (out / "failures.jsonl").read_text() == ""
    read_shard(out)  # an empty failures.jsonl merges
    merged = tmp_path / "merged"
    merged.mkdir()
    write_index(merged, [], dataset_record(settings))  # what merge leaves: the same files as a run
    assert (merged / "failures.jsonl").read_text() == ""


# ------------------------------------------------------------------ records name inputs as given


class FakePhotos:
    """A photo folder as PhotoFolder.describe() names itself: by this machine's absolute paths."""

    def describe(self) -> dict:
        return {"kind": "photos", "root": "/abs/of/this/machine/photos", "n_images": 3,
                "coco_annotations": "/abs/of/this/machine/ann/instances.json", "exclude_names": ["car"]}


def test_photo_folder_and_annotations_are_recorded_as_given():
    from shapenetcoco.sources.select import describe_background

    assert describe_background(FakePhotos(), "photos/", "ann/instances.json") == {
        "kind": "photos", "root": "photos", "n_images": 3, "coco_annotations": "ann/instances.json",
        "exclude_names": ["car"]}
    per_category = describe_background({"cars": FakePhotos()}, "photos", "ann/instances.json")
    assert per_category["per_category"]["cars"]["root"] == "photos"
    # what a build in another process reopens: the source's own (absolute) description
    assert describe_background(FakePhotos())["root"] == "/abs/of/this/machine/photos"


def test_split_file_and_mesh_paths_are_recorded_as_given(tmp_path, monkeypatch):
    from shapenetcoco.pipeline.build import source_record
    from shapenetcoco.sources.select import SourceOptions, assign_splits, find_items

    monkeypatch.chdir(tmp_path)
    (tmp_path / "meshes" / "a").mkdir(parents=True)
    (tmp_path / "meshes" / "a" / "model.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "lists.txt").write_text("train a\n")
    items, _, source = find_items(SourceOptions(meshes="./meshes", category="chairs", up="z", front="+x"))
    assert source == {"kind": "meshes", "root": "meshes", "category": "chairs", "up": "z", "front": "+x"}
    (item,) = items
    assert item.path == tmp_path / "meshes" / "a" / "model.obj" and item.asset_root == tmp_path / "meshes"
    assert source_record(item) == {"kind": "meshes", "root": "meshes", "path": "a/model.obj", "up": "z",
                                   "front": "+x"}
    _, split_of, desc, _ = assign_splits(items, "0.8,0.1,0.1", "lists.txt")
    assert split_of == {"03001627/a": "train"} and desc["file"] == "lists.txt"


# ------------------------------------------------------------------ real renders: --up z, portable records


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    path.write_text("\n".join(lines) + "\n")


def chair_like() -> tuple[np.ndarray, np.ndarray]:
    """An asymmetric object in ShapeNet's frame (+Y up, front -Z): a seat, a back behind it
    (+Z), a post at the front-left: any wrong rotation changes its NOCS maps."""
    import trimesh

    parts = [trimesh.creation.box((0.8, 0.1, 0.8)),
             trimesh.creation.box((0.8, 0.9, 0.1)).apply_translation((0, 0.45, 0.35)),
             trimesh.creation.box((0.1, 0.5, 0.1)).apply_translation((-0.35, -0.3, -0.35))]
    mesh = trimesh.util.concatenate(parts)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)


def cli_in(cwd: Path, *args):
    """The CLI run from ``cwd``, so that relative paths are relative to it (as a user types them)."""
    return subprocess.run([sys.executable, "-m", "shapenetcoco.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


TINY = ["--category", "chairs", "--variant", "plain", "--backgrounds", "photos", "--views", "2", "--width", "32",
        "--height", "24", "--samples", "1", "--seed", "1", "--workers", "1", "--no-progress"]


@pytest.fixture(scope="module")
def oriented(tmp_path_factory) -> Path:
    """From one folder, with relative paths: the chair as +Y up (out_y), the same chair stored
    +Z up read with --up z (out_z), and read without it (out_flat)."""
    root = tmp_path_factory.mktemp("oriented")
    vertices, faces = chair_like()
    write_obj(root / "meshes_y" / "thing.obj", vertices, faces)
    z_up = np.stack([-vertices[:, 0], vertices[:, 2], vertices[:, 1]], axis=1)  # +Z up, front -Y
    assert np.array_equal(prepare.to_shapenet_frame(z_up, "z", "-y"), vertices)
    write_obj(root / "meshes_z" / "thing.obj", z_up, faces)
    (root / "photos").mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)).save(root / "photos" / f"p{i}.png")
    for out, args in (("out_y", ["--meshes", "meshes_y"]), ("out_z", ["--meshes", "meshes_z", "--up", "z"]),
                      ("out_flat", ["--meshes", "./meshes_z/"])):
        done = cli_in(root, GEN, out, *args, *TINY, "--distance", "1.2,1.3")
        assert done.returncode == 0, done.stderr
        near = [line for line in done.stderr.splitlines() if "--distance" in line]
        assert near == ["warning: --distance: 1.2 diagonals is below 1.39, the closest distance at which the "
                        "object's bounding sphere fits the 32x24 image (f = 30.855 px); views nearer than that "
                        "may cut the object off at the image border"], done.stderr
    return root


@pytest.mark.blender
def test_recorded_warnings_and_failures_name_the_root_as_given(tmp_path):
    """A dropped texture's warning and a broken mesh's reason are recorded with the --meshes
    root as given (relative here), not this machine's absolute path; stderr says the same."""
    vertices, faces = chair_like()
    write_obj(tmp_path / "meshes" / "good" / "model.obj", vertices, faces)
    obj = tmp_path / "meshes" / "good" / "model.obj"
    obj.write_text("mtllib model.mtl\nusemtl m\n" + obj.read_text())
    (tmp_path / "elsewhere.png").write_bytes(b"not read")
    (tmp_path / "meshes" / "good" / "link.png").symlink_to(tmp_path / "elsewhere.png")
    (tmp_path / "meshes" / "good" / "model.mtl").write_text("newmtl m\nKd 0.5 0.5 0.5\nmap_Kd link.png\n")
    (tmp_path / "meshes" / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    (tmp_path / "photos").mkdir()
    Image.fromarray(np.full((64, 64, 3), 90, np.uint8)).save(tmp_path / "photos" / "p.png")
    done = cli_in(tmp_path, GEN, "out", "--meshes", "meshes", *TINY, "--distance", "1.5")
    assert done.returncode == 1, done.stderr  # one instance failed
    machine = {str(tmp_path / "meshes"), os.path.realpath(tmp_path / "meshes")}
    record = json.loads((tmp_path / "out" / "manifest.jsonl").read_text())
    warning, = record["warnings"]
    assert warning.startswith("texture 'link.png' lies outside the model folder meshes (it resolves to "), warning
    failure = json.loads((tmp_path / "out" / "failures.jsonl").read_text())
    assert failure["reason"].startswith("mesh meshes/bad.obj has faces that name missing vertices"), failure
    for text in (warning, failure["reason"]):
        assert not any(m + "/" in text or text.endswith(m) or m + " " in text for m in machine), text
    assert warning in done.stderr and failure["reason"] in done.stderr


def nocs_maps(out: Path) -> list[np.ndarray]:
    record = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    folder = out / record["split"] / record["synset"] / record["model_id"]
    maps = []
    for view in range(record["views"]):
        ch = read_channels(folder / f"frame_{view:08d}_Layers.exr")
        maps.append(np.stack([ch[f"nocs_{k}.{c}"] for k in ("00", "01") for c in "RGB"]))
        maps += [np.asarray(Image.open(folder / f"frame_{view:08d}_NOXRayTL_{k}.png")) for k in ("00", "01")]
    return maps


@pytest.mark.blender
def test_up_z_renders_a_z_up_mesh_upright(oriented):
    upright, flat = nocs_maps(oriented / "out_y"), nocs_maps(oriented / "out_z")
    assert all(np.array_equal(a, b) for a, b in zip(upright, flat))
    lying = nocs_maps(oriented / "out_flat")  # the Z-up file read as Y-up lies on its back
    assert not all(np.array_equal(a, b) for a, b in zip(upright, lying))
    meta = json.loads((oriented / "out_z" / "dataset.json").read_text())
    assert meta["config"]["source"] == {"kind": "meshes", "root": "meshes_z", "category": "chairs", "up": "z",
                                        "front": "-y"}
    record = json.loads((oriented / "out_z" / "manifest.jsonl").read_text())
    assert record["source"] == {"kind": "meshes", "root": "meshes_z", "path": "thing.obj", "up": "z", "front": "-y"}
    flat_source = json.loads((oriented / "out_flat" / "manifest.jsonl").read_text())["source"]
    assert flat_source == {"kind": "meshes", "root": "meshes_z", "path": "thing.obj", "up": "y", "front": "-z"}
    # verify checks the views' union against the Z-up file rotated as generate rotated it
    report = oriented / "report.json"
    done = cli_in(oriented, "verify", "out_z", "--json", report, "--no-progress")
    assert done.returncode == 0, done.stdout + done.stderr
    stats = json.loads(report.read_text())["instances"]["03001627/thing"]
    assert stats["chamfer_to_mesh_x100"] is not None and stats["chamfer_to_mesh_x100"] < 0.01
    assert "not checked" not in done.stdout


def strings(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for k, v in value.items():
            yield k
            yield from strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from strings(v)


@pytest.mark.blender
def test_records_name_no_folder_of_this_machine(oriented):
    out = oriented / "out_z"
    records = [json.loads((out / "dataset.json").read_text())]
    records += [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    # the stored jobs and every view's JSON sidecars too
    others = sorted({*out.glob("jobs/*/*.json"), *out.glob("*/*/*/*.json")})
    assert any(p.parts[-3] == "jobs" for p in others) and any(p.name.endswith("Camera.json") for p in others)
    machine = {str(oriented), os.path.realpath(oriented), str(ROOT), sys.prefix, str(Path.home())}
    for text in (s for record in [*records, *(json.loads(p.read_text()) for p in others)] for s in strings(record)):
        assert not os.path.isabs(text) and not any(m in text for m in machine), text
    job = json.loads(next(out.glob("jobs/*/*.json")).read_text())
    assert job["mesh"]["path"] == "meshes_z/thing.obj"       # as the manifest's source names it
    background = records[0]["config"]["background"]
    assert background["kind"] == "photos" and background["root"] == "photos"
    assert (out / "failures.jsonl").read_text() == ""  # written, empty: nothing failed
    # everything that reads the records back: resume, verify (above), preview, chamfer
    again = cli_in(oriented, GEN, "out_z", "--meshes", "meshes_z", "--up", "z", *TINY, "--distance", "1.2,1.3")
    assert again.returncode == 0 and "made 0, skipped 1" in again.stderr, again.stderr
    assert cli_in(oriented, "preview", "out_z", "-o", "grid.png").returncode == 0
    record = records[1]
    rel = Path(record["split"]) / record["synset"] / record["model_id"]
    done = cli_in(oriented, "chamfer", Path("out_y") / rel, Path("out_z") / rel)
    assert done.returncode == 0 and done.stdout.startswith("chamfer 0 "), done.stdout + done.stderr
