"""Command line: ``shapenetcoco generate OUT ...``.

Bad arguments end with one line on stderr naming the argument and exit code 2,
before any work starts; a run where an instance failed exits 1.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import click

from . import __version__, catalog, splits
from .sources import meshfolder, shapenet
from .sources.items import MeshItem

EXIT_USAGE = 2
EXIT_STOPPED = 3  # the run stopped early (disk full); the same command resumes it


class ArgError(Exception):
    def __init__(self, arg: str, message: str):
        super().__init__(f"{arg}: {message}")


def fail_usage(command: str, exc: Exception) -> None:
    click.echo(f"shapenetcoco {command}: error: {exc}", err=True)
    sys.exit(EXIT_USAGE)


def parse_range(arg: str, text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise ArgError(arg, f"expected 'LO,HI' or one number, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ArgError(arg, f"expected finite numbers, got {text!r}")
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or values[0] > values[1]:
        raise ArgError(arg, f"expected 'LO,HI' with LO <= HI, got {text!r}")
    return values


@click.group()
@click.version_option(__version__, prog_name="shapenetcoco")
def main() -> None:
    """Regenerate the ShapeNetCOCO / ShapeNetPlain datasets (NOCS and X-NOCS maps)."""


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--shapenet", "shapenet_dir", type=click.Path(path_type=Path),
              help="ShapeNetCore v1 or v2 folder (layout detected).")
@click.option("--meshes", "mesh_dir", type=click.Path(path_type=Path),
              help="Any folder tree of OBJ/PLY/GLB/OFF/STL meshes, rendered as --category.")
@click.option("--category", help="Category of --meshes (name or synset).")
@click.option("--categories", default="cars,chairs,airplanes", show_default=True,
              help="Comma-separated categories (names or synsets) for --shapenet and the embedded default.")
@click.option("--limit", type=int, help="At most N instances per category (embedded default: 4).")
@click.option("--variant", default="coco", show_default=True, help="Preset: coco or plain.")
@click.option("--views", type=int, help="Views per instance (coco 20, plain 5).")
@click.option("--width", type=int, help="Image width in pixels (intrinsics scale with it unless given).")
@click.option("--height", type=int, help="Image height in pixels.")
@click.option("--focal", type=float, help="Focal length in pixels (fx = fy).")
@click.option("--cx", type=float, help="Principal point x in pixels (OpenCV, pixel centres at integers).")
@click.option("--cy", type=float, help="Principal point y in pixels.")
@click.option("--samples", type=int, help="Cycles samples of the RGB render.")
@click.option("--denoise", type=click.Choice(["fast", "accurate", "none"]), help="OpenImageDenoise prefilter.")
@click.option("--distance", help="Camera distance LO,HI in bounding-box diagonals.")
@click.option("--elevation", help="Camera elevation LO,HI in degrees.")
@click.option("--azimuth", help="Camera azimuth LO,HI in degrees.")
@click.option("--layers", type=int, help="Also write the first K depth-peeling layers (nocs_kK, depth_kK).")
@click.option("--backgrounds", help="Photo folder (e.g. COCO train2017), or panoramas | skimage | white.")
@click.option("--coco-annotations", type=click.Path(path_type=Path),
              help="COCO instances_*.json: skip photos showing the rendered category.")
@click.option("--split", "split_text", default="0.8,0.1,0.1", show_default=True,
              help="train,val,test fractions, assigned by hashing the model id.")
@click.option("--split-file", type=click.Path(path_type=Path), help="Split lists instead of hashing.")
@click.option("--workers", "workers_text", default="auto", show_default=True,
              help="Blender processes in parallel: N, or auto (one per core, or per --threads cores; at most "
                   "one per instance left and per 1.5 GB of free memory; one per GPU on GPU devices).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every random choice.")
@click.option("--timeout", type=float, default=900.0, show_default=True, help="Seconds per instance.")
@click.option("--half", is_flag=True, help="Write half floats in Layers.exr (default float32).")
@click.option("--memory-limit", type=int, help="Address-space cap per Blender worker, in MB (a mesh over it fails).")
@click.option("--device", type=click.Choice(["cpu", "cuda", "optix", "auto"]), default="cpu", show_default=True,
              help="Cycles device (auto: OptiX, then CUDA, then the CPU).")
@click.option("--gpus", help="GPU indices, e.g. 0,1: worker k renders on GPU gpus[k % n].")
@click.option("--engine", type=click.Choice(["cycles", "eevee"]), default="cycles", show_default=True,
              help="Renderer of the RGB images (the maps always come from Cycles' peeling).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="Local process pool, or a Ray cluster (OUT on a filesystem every node sees).")
@click.option("--ray-address", help="Ray cluster to join: auto or HOST:PORT (default: start a local one).")
@click.option("--shard", help="I/N: only the I-th of N stable, disjoint parts of the instances (0 <= I < N).")
@click.option("--threads", type=int, help="Cycles threads per worker (default: cores / workers).")
@click.option("--no-pin", is_flag=True,
              help="Do not pin each local worker to cores of its own (pinned when they fit the run's cores).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def generate(out, shapenet_dir, mesh_dir, category, categories, limit, variant, views, width, height,
             focal, cx, cy, samples, denoise, distance, elevation, azimuth, layers, backgrounds,
             coco_annotations, split_text, split_file, workers_text, seed, timeout, half, memory_limit,
             device, gpus, engine, executor, ray_address, shard, threads, no_pin, no_progress):
    """Render a dataset into OUT (resumes when OUT holds an unfinished run of the same settings)."""
    from .executors import auto_workers, usable_cores
    from .generate import DatasetBusy, DatasetMismatch, Generator

    try:
        workers = parse_workers(workers_text)
        config, items, split_of, background = resolve(
            out, shapenet_dir, mesh_dir, category, categories, limit, variant, views, width, height,
            focal, cx, cy, samples, denoise, distance, elevation, azimuth, layers, backgrounds,
            coco_annotations, split_text, split_file, seed, timeout, half)
        if memory_limit is not None:
            if memory_limit < 256:
                raise ArgError("--memory-limit", f"must be at least 256 MB, got {memory_limit}")
            config["memory_limit_mb"] = memory_limit
        if threads is not None:
            if not 1 <= threads <= 1024:
                raise ArgError("--threads", f"must be between 1 and 1024, got {threads}")
            config["threads"] = threads
        gpu_list = parse_gpus(gpus)
        found_gpus = check_device(device) if device != "cpu" else 0
        config.update(device=device, engine=engine, executor=executor)
        if shard is not None:
            index, count = parse_shard(shard)
            items = [i for i in items if splits.shard_of(i.key, count) == index]
            config["shard"] = [index, count]
        check_executor(executor, ray_address)
        gen = Generator(out, config, items, split_of, background, progress=not no_progress)
        done = gen.prepare_out()
        # runtime settings (not part of dataset.json), sized by the instances left to build
        if workers is None and executor == "ray":  # auto: one one-thread actor per cluster CPU
            config.setdefault("threads", 1)
        elif workers is None:
            if found_gpus > 1 and not gpu_list:  # auto: one worker on each GPU
                gpu_list = visible_gpus(found_gpus)
            workers = auto_workers(len([i for i in items if i.key not in done]), gpu_list,
                                   gpu_render=found_gpus > 0, threads=config.get("threads"),
                                   memory_limit_mb=config.get("memory_limit_mb"))
        config["workers"] = workers
        config["pin"] = not no_pin
        config.setdefault("threads", max(1, usable_cores() // (workers or 1)))
        runner = make_executor(executor, ray_address, workers, config, gpu_list)
        config["pin_cores"] = getattr(runner, "pin_cores", None)  # None: each Ray actor decides
    except (ArgError, ValueError, DatasetMismatch, DatasetBusy, OSError) as exc:
        fail_usage("generate", exc)
    summary = gen.run(workers=workers or 1, executor=runner)
    click.echo(summary.line(), err=True)
    if summary.stopped:
        click.echo(f"stopped: {summary.stopped}", err=True)
    if summary.views:
        phases = ", ".join(f"{k} {v / summary.views:.3f}" for k, v in sorted(summary.phases.items())
                           if k in ("rgb", "peel", "peel_last", "write", "prepare", "setup"))
        click.echo(f"seconds per view: {phases}", err=True)
    for record in summary.failures[:10]:
        click.echo(f"failed: {record['synset']}/{record['model_id']}: {record['reason']}", err=True)
    if summary.failed:
        click.echo(f"{summary.failed} instance(s) failed: see {out / 'failures.jsonl'}; "
                   "fix or remove them and run the same command again to retry", err=True)
    sys.exit(EXIT_STOPPED if summary.stopped else 1 if summary.failed else 0)


def resolve(out, shapenet_dir, mesh_dir, category, categories, limit, variant, views, width, height,
            focal, cx, cy, samples, denoise, distance, elevation, azimuth, layers, backgrounds,
            coco_annotations, split_text, split_file, seed, timeout, half):
    """Check every argument and build (config, items, split_of, background source)."""
    from .sources import backgrounds as bgmod

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ArgError("OUT", f"{out} exists and is not a folder")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise ArgError("OUT", f"parent folder {parent} does not exist (create it first)")
    target = out if out.exists() else parent
    if not os.access(target, os.W_OK):
        raise ArgError("OUT", f"{target} is not writable (read-only file system or permissions)")
    for name in ("train", "val", "test", "splits", "sources", "jobs", ".partial", ".logs"):
        if (out / name).exists() and not (out / name).is_dir():
            raise ArgError("OUT", f"{out / name} is a file where generate keeps a folder; move it away")
    for name in ("dataset.json", "manifest.jsonl", "failures.jsonl", ".lock"):
        if (out / name).is_dir():
            raise ArgError("OUT", f"{out / name} is a folder where generate keeps a file; move it away")
    if variant not in catalog.preset_names():
        raise ArgError("--variant", f"unknown variant {variant!r} (known: {', '.join(catalog.preset_names())})")
    try:
        preset = catalog.load_preset(variant)
    except ValueError as exc:
        raise ArgError("--variant", str(exc)) from None
    config = dict(preset)
    base_w, base_h = preset["width"], preset["height"]
    if width is not None or height is not None:
        width = width if width is not None else round(base_w * (height / base_h))
        height = height if height is not None else round(base_h * (width / base_w))
        if not (8 <= width <= 16384):
            raise ArgError("--width", f"must be between 8 and 16384 pixels, got {width}")
        if not (8 <= height <= 16384):
            raise ArgError("--height", f"must be between 8 and 16384 pixels, got {height}")
        scale = width / base_w
        config.update(width=width, height=height, fx=preset["fx"] * scale, fy=preset["fy"] * scale,
                      cx=(preset["cx"] + 0.5) * scale - 0.5, cy=(preset["cy"] + 0.5) * (height / base_h) - 0.5)
    for arg, value in (("--focal", focal), ("--cx", cx), ("--cy", cy), ("--timeout", timeout)):
        if value is not None and not math.isfinite(value):
            raise ArgError(arg, f"must be a finite number, got {value}")
    if focal is not None:
        if not focal >= 1:
            raise ArgError("--focal", f"must be at least 1 pixel, got {focal}")
        config.update(fx=focal, fy=focal)
    if cx is not None:
        config["cx"] = cx
    if cy is not None:
        config["cy"] = cy
    if not (-0.5 <= config["cx"] <= config["width"] - 0.5):
        raise ArgError("--cx", f"principal point {config['cx']} is outside the image")
    if not (-0.5 <= config["cy"] <= config["height"] - 0.5):
        raise ArgError("--cy", f"principal point {config['cy']} is outside the image")
    if views is not None:
        if not (1 <= views <= 10000):
            raise ArgError("--views", f"must be between 1 and 10000, got {views}")
        config["views"] = views
    if samples is not None:
        if not (1 <= samples <= 65536):
            raise ArgError("--samples", f"must be between 1 and 65536, got {samples}")
        config["samples"] = samples
    if denoise is not None:
        config["denoise"] = denoise
    if layers is not None:
        if not (1 <= layers <= 64):
            raise ArgError("--layers", f"must be between 1 and 64, got {layers}")
        config["layers"] = layers
    for arg, text, key in (("--distance", distance, "distance"), ("--elevation", elevation, "elevation"),
                           ("--azimuth", azimuth, "azimuth")):
        value = parse_range(arg, text)
        if value is not None:
            config[key] = value
    if config["distance"][0] <= 0.5:
        raise ArgError("--distance", "must be more than 0.5 diagonals (the camera would be inside the object)")
    if not (-90 <= config["elevation"][0] and config["elevation"][1] <= 90):
        raise ArgError("--elevation", "must lie within [-90, 90] degrees")
    if not (-360 <= config["azimuth"][0] and config["azimuth"][1] <= 360):
        raise ArgError("--azimuth", "must lie within [-360, 360] degrees")
    if not timeout > 0:
        raise ArgError("--timeout", f"must be > 0 seconds, got {timeout}")
    if limit is not None and limit < 1:
        raise ArgError("--limit", f"must be >= 1, got {limit}")

    try:
        fractions = splits.parse_fractions(split_text)
    except splits.SplitError as exc:
        raise ArgError("--split", str(exc).split(": ", 1)[-1]) from None

    # sources
    if shapenet_dir is not None and mesh_dir is not None:
        raise ArgError("--shapenet", "give either --shapenet or --meshes, not both")
    items: list[MeshItem] = []
    source_desc: dict
    if mesh_dir is not None:
        if not Path(mesh_dir).is_dir():
            raise ArgError("--meshes", f"{mesh_dir} is not a folder")
        if not category:
            raise ArgError("--category", "required with --meshes (e.g. --category chairs)")
        try:
            cat = catalog.resolve_category(category)
        except ValueError as exc:
            raise ArgError("--category", str(exc)) from None
        items = meshfolder.list_models(Path(mesh_dir), cat, limit)
        if not items:
            raise ArgError("--meshes", f"no mesh files ({', '.join(sorted(meshfolder.MESH_SUFFIXES))}) in {mesh_dir}")
        cats = [cat]
        source_desc = {"kind": "meshes", "root": str(Path(mesh_dir).resolve()), "category": cat.name}
    else:
        try:
            cats = [catalog.resolve_category(c) for c in categories.split(",") if c.strip()]
        except ValueError as exc:
            raise ArgError("--categories", str(exc)) from None
        cats = list({c.synset: c for c in cats}.values())  # "cars,car" is one category
        if not cats:
            raise ArgError("--categories", "no category given")
        if shapenet_dir is not None:
            if not Path(shapenet_dir).is_dir():
                raise ArgError("--shapenet", f"{shapenet_dir} is not a folder")
            try:
                version = shapenet.detect_version(Path(shapenet_dir), [c.synset for c in cats])
            except ValueError as exc:
                raise ArgError("--shapenet", str(exc)) from None
            for cat in cats:
                items += shapenet.list_models(Path(shapenet_dir), cat, limit)
            source_desc = {"kind": "shapenet", "root": str(Path(shapenet_dir).resolve()), "version": version}
        else:
            known = catalog.procedural_names()
            for cat in cats:
                if cat.name not in known:
                    raise ArgError("--categories", f"the embedded default has only {', '.join(known)}; "
                                   f"use --shapenet or --meshes for {cat.name}")
            from .sources import procedural
            n = limit if limit is not None else 4
            for cat in cats:
                for index in range(n):
                    items.append(MeshItem(cat.name, cat.synset, procedural.model_id(cat.name, index, seed),
                                          procedural=(cat.name, index, seed)))
            source_desc = {"kind": "procedural"}

    # backgrounds
    kind = backgrounds if backgrounds is not None else config["background"]
    if coco_annotations is not None and not Path(coco_annotations).is_file():
        raise ArgError("--coco-annotations", f"{coco_annotations} is not a file")
    if kind not in ("panoramas", "skimage", "white") and not Path(kind).is_dir():
        raise ArgError("--backgrounds", f"{kind} is not a folder (or panoramas, skimage, white)")
    if coco_annotations is not None and kind in ("panoramas", "skimage", "white"):
        raise ArgError("--coco-annotations", "needs --backgrounds with a COCO images folder")
    background: object = None
    try:
        if coco_annotations is not None:  # each category avoids the photos that show it
            background = {c.name: bgmod.open_source(kind, coco_annotations=coco_annotations,
                                                    exclude_names=c.coco_names) for c in cats}
        elif kind != "white":
            background = bgmod.open_source(kind)
    except bgmod.BackgroundError as exc:
        raise ArgError("--backgrounds", str(exc)) from None

    # splits
    keys = [i.key for i in items]
    if split_file is not None:
        if not Path(split_file).is_file():
            raise ArgError("--split-file", f"{split_file} is not a file")
        try:
            mapping = splits.read_split_file(Path(split_file))
        except (splits.SplitError, UnicodeDecodeError) as exc:
            raise ArgError("--split-file", str(exc)) from None
        split_of = splits.assign_from_file(keys, mapping)
        items = [i for i in items if i.key in split_of]
        if not items:
            raise ArgError("--split-file", "names none of the instances found")
        known = set(keys) | {k.split("/", 1)[1] for k in keys}
        unknown = sorted(k for k in mapping if k not in known)
        if unknown:
            click.echo(f"warning: --split-file names {len(unknown)} id(s) not among the instances found "
                       f"(first: {unknown[0]}); they are ignored", err=True)
        import hashlib

        split_desc = {"file": str(Path(split_file).resolve()),
                      "sha256": hashlib.sha256(Path(split_file).read_bytes()).hexdigest()}
    else:
        split_of = splits.assign_by_hash(keys, fractions)
        split_desc = {"fractions": list(fractions), "method": "sha256 of <synset>/<model_id>"}

    config.update(seed=seed, timeout=timeout, half=bool(half), out=str(out.resolve()),
                  categories=[c.name for c in cats], limit=limit, source=source_desc,
                  background=describe_background(background),
                  split=split_desc)
    return config, items, split_of, background


@main.command()
@click.argument("a", type=click.Path(path_type=Path))
@click.argument("b", type=click.Path(path_type=Path))
@click.option("--max-points", type=int, default=None,
              help="Prune each set to at most N random points first (the paper's evaluation: 8000).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the pruning.")
def chamfer(a, b, max_points, seed):
    """2-way Chamfer distance between point sets A and B (.ply, .npy, a view's Layers.exr or
    NOXRayTL PNG, or an instance folder: the union of both layers over its views)."""
    from . import chamfer as ch

    if max_points is not None and max_points < 1:
        fail_usage("chamfer", ArgError("--max-points", f"must be >= 1, got {max_points}"))
    try:
        pa, pb = ch.points_from(a), ch.points_from(b)
    except ch.PointsError as exc:
        fail_usage("chamfer", exc)
    pa, pb = ch.prune(pa, max_points, seed), ch.prune(pb, max_points, seed + 1)
    d = ch.chamfer(pa, pb)
    click.echo(f"chamfer {d:.8g}  x100 {100 * d:.6g}  ({len(pa)} vs {len(pb)} points)")


def parse_gpus(text: str | None) -> list[int]:
    if not text:
        return []
    try:
        gpus = [int(x) for x in text.split(",")]
    except ValueError:
        raise ArgError("--gpus", f"expected indices like 0,1, got {text!r}") from None
    if any(g < 0 for g in gpus):
        raise ArgError("--gpus", "indices must be >= 0")
    return gpus


def parse_shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise ArgError("--shard", f"expected I/N like 0/4, got {text!r}") from None
    if not (count >= 1 and 0 <= index < count):
        raise ArgError("--shard", f"expected 0 <= I < N, got {text!r}")
    return index, count


def check_device(device: str) -> int:
    """Ask Cycles (in a short Blender process) which GPU kinds it finds; ArgError if the one asked
    for is absent. Returns how many GPUs ``device`` will render on (0: auto falls back to the CPU)."""
    import json
    import subprocess

    from .render import WORKER_SCRIPT

    probe = WORKER_SCRIPT.with_name("devices.py")
    out = subprocess.run([sys.executable, str(probe)], capture_output=True, text=True, timeout=120)
    try:
        found = json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        raise ArgError("--device", f"could not query Cycles' devices: {out.stderr.strip()[-200:]}") from None
    if device in ("cuda", "optix") and not found.get(device.upper()):
        kinds = ", ".join(k.lower() for k, v in found.items() if v) or "none"
        raise ArgError("--device", f"no {device.upper()} device found by Cycles (GPU kinds here: {kinds}); "
                       "use --device cpu or auto")
    kind = device.upper() if device != "auto" else next((k for k in ("OPTIX", "CUDA") if found.get(k)), None)
    return len(found.get(kind, [])) if kind else 0


def visible_gpus(count: int) -> list:
    """The first ``count`` GPUs as CUDA_VISIBLE_DEVICES names them (a scheduler's allocation,
    possibly UUIDs), else the indices 0..count-1; worker k gets entry k % count."""
    visible = [g.strip() for g in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if g.strip()]
    return visible[:count] if visible else list(range(count))


def parse_workers(text: str) -> int | None:
    """``--workers``: a count from 1 to 256, or None for auto."""
    if text.strip().lower() == "auto":
        return None
    try:
        workers = int(text)
    except ValueError:
        raise ArgError("--workers", f"must be a number or auto, got {text!r}") from None
    if not 1 <= workers <= 256:
        raise ArgError("--workers", f"must be between 1 and 256, got {workers}")
    return workers


def check_executor(kind: str, address: str | None) -> None:
    if kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ArgError("--executor", "ray is not installed: pip install -e '.[ray]'") from None
    elif address:
        raise ArgError("--ray-address", "only with --executor ray")


def make_executor(kind: str, address: str | None, workers: int | None, config: dict, gpus: list[int]):
    from .executors import LocalExecutor, RayExecutor

    if kind == "ray":
        return RayExecutor(address, workers, int(config.get("threads", 1)), config.get("memory_limit_mb"),
                           gpus_per_task=1.0 if config["device"] != "cpu" else 0.0,
                           device_auto=config["device"] == "auto")
    return LocalExecutor(workers, int(config.get("threads", 0)), config.get("memory_limit_mb"),
                         Path(config["out"]) / ".logs", gpus, pin=bool(config.get("pin", True)))


def describe_background(background) -> dict:
    if background is None:
        return {"kind": "white"}
    if isinstance(background, dict):
        return {"per_category": {name: b.describe() for name, b in sorted(background.items())}}
    return background.describe()


# Commands that live in their own modules; each module exposes ``command`` (a click
# command or group) and keeps heavy imports (torch, ...) inside the command bodies.
PLUGIN_COMMANDS = ("shapenetcoco.verify", "shapenetcoco.preview", "shapenetcoco.merge", "shapenetcoco.model.cli")


def _register_plugins() -> None:
    import importlib

    for module in PLUGIN_COMMANDS:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and module.startswith(exc.name):
                continue  # not written yet
            raise
        main.add_command(mod.command)


_register_plugins()


def run() -> None:
    """Console entry point: click's own usage errors also end in one line and exit 2."""
    try:
        code = main.main(standalone_mode=False)
    except click.UsageError as exc:
        name = exc.ctx.command_path if exc.ctx else "shapenetcoco"
        click.echo(f"{name}: error: {exc.format_message()} (see --help)", err=True)
        sys.exit(EXIT_USAGE)
    except click.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    run()
