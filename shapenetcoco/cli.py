"""Command line: ``shapenetcoco generate OUT ...`` and the other commands.

A user's mistake (:class:`errors.UserError`: a bad argument, an unreadable input, an OUT
that is not ours) ends with one line on stderr naming it and exit code 2, before any work
starts. Any other exception is a bug: its traceback goes to stderr with a line asking for
a report, and the exit code is 1 (as for a run where an instance failed); ``commands.py``
decides both for every command.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import click

from . import __version__, options
from .commands import EXIT_BUG, EXIT_USAGE, CommandGroup  # noqa: F401  (EXIT_BUG: the bugs' exit code)
from .dataset import contract, splits
from .errors import ArgError, UserError
from .pipeline import defaults
from .pipeline.defaults import GENERATE
from .pipeline.executors import EXECUTORS
from .pipeline.job import DENOISERS, DEVICES, ENGINES, PEEL_COLOURS
from .pipeline.settings import LIGHTING, QUALITY, QUALITY_HELP
from .sources.items import FRONT_AXES, UP_AXES

EXIT_STOPPED = 3  # the run stopped early (disk full); the same command resumes it


def preset_values(key: str, between: str = " ", sep: str = ", ") -> str:
    """``coco 20, plain 5``: each preset's value of ``key``, for an option's help."""
    return sep.join(f"{v}{between}{defaults.load_preset(v)[key]}" for v in defaults.preset_names())


class Once(click.Option):
    """An option that takes one value. Given twice in one command line, click alone keeps the
    last silently; this one reads every occurrence and refuses a second (an ArgError: one
    line, exit 2), with ``hint`` saying what to give instead. Not for flags."""

    def __init__(self, *decls, hint: str = "give it once", **attrs):
        super().__init__(*decls, **attrs)
        self.hint = hint

    def add_to_parser(self, parser, ctx) -> None:
        # "append": the parser keeps each occurrence (a list), checked in process_value
        parser.add_option(obj=self, opts=self.opts, dest=self.name, action="append", nargs=self.nargs)

    def process_value(self, ctx, value):
        if isinstance(value, list):  # from the command line
            if len(value) > 1:
                given = ", ".join(repr(v) for v in value)
                raise ArgError(self.opts[0], f"given {len(value)} times ({given}); it takes one value: {self.hint}")
            value = value[0]
        return super().process_value(ctx, value)


def fail_usage(command: str, exc: Exception) -> None:
    click.echo(f"shapenetcoco {command}: error: {exc}", err=True)
    sys.exit(EXIT_USAGE)


@click.group(cls=CommandGroup)
@click.version_option(__version__, prog_name="shapenetcoco")
def main() -> None:
    """Regenerate the ShapeNetCOCO / ShapeNetPlain datasets (NOCS and X-NOCS maps)."""


@main.command(short_help="Render a dataset into OUT (resumes an unfinished one).")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--shapenet", "shapenet_dir", multiple=True, metavar="[CATEGORIES=]DIR",
              help="ShapeNetCore v1 or v2 folder (layout detected per root). Repeatable: CATEGORIES=DIR "
                   "takes those categories (comma-separated) from DIR, a plain DIR (at most one) the rest "
                   "of --categories; e.g. --shapenet cars=/data/ShapeNetCore.v2 "
                   "--shapenet airplanes,chairs=/data/ShapeNetCore.v1.")
@click.option("--meshes", "mesh_dir", type=click.Path(path_type=Path),
              help="Any folder tree of OBJ/PLY/GLB/OFF/STL meshes, rendered as --category; each file is "
                   "taken as +Y up with its front facing -Z (ShapeNet v2's frame) unless --up/--front say "
                   "otherwise.")
@click.option("--bop", "bop_dir", type=click.Path(path_type=Path),
              help="A BOP dataset (e.g. ycbv/: its models/, else models_eval/, with models_info.json; or that "
                   "folder itself): obj_NNNNNN.ply models in millimetres, one category named by the dataset's "
                   "folder (or --category), or one per object with --per-object.")
@click.option("--per-object", is_flag=True, help="--bop: each object its own category, <dataset>_obj_NNNNNN.")
@click.option("--category", cls=Once, hint="--meshes and --bop render one category (more: several runs, or "
              "--bop --per-object)",
              help="Category of --meshes or --bop: a name of manifests/categories.json or of "
              "--categories-file (its synset and COCO names), NAME=SYNSET, or any name (its folder: a "
              "lower-case slug of it). Once: a second --category is refused.")
@click.option("--categories-file", cls=Once, type=click.Path(path_type=Path), hint="put every category in one file",
              help="JSON adding categories: {\"categories\": [{\"name\", \"synset\", \"aliases\", "
                   "\"coco_names\"}]} (synset optional: the table's for a name of it, else a slug of the "
                   "name; coco_names: photos avoided with --coco-annotations).")
@click.option("--up", type=click.Choice(UP_AXES), default=None,
              help="--meshes, --bop: the files' up axis [default: y, ShapeNet's convention; z for Blender / CAD "
                   "exports]. Each mesh is rotated into ShapeNet's frame (+Y up, front -Z) when prepared, so "
                   "cameras and NOCS treat it like a ShapeNet model.")
@click.option("--front", type=click.Choice(FRONT_AXES), default=None,
              help="--meshes, --bop: the direction the objects' fronts face in the files [default: -z with --up y "
                   "(ShapeNet v2: cars face -Z), -y with --up z (Blender's front view)]; must be perpendicular "
                   "to --up.")
@click.option("--categories", cls=Once, default=GENERATE["categories"], show_default=True,
              hint="list them comma-separated, e.g. --categories cars,camera",
              help="Comma-separated categories for --shapenet and the embedded default: names of "
                   "manifests/categories.json (cars) or of ShapeNetCore's 55 synsets (camera, washer: "
                   "manifests/shapenetcore_taxonomy.json, and a --shapenet root's taxonomy.json), synset ids, "
                   "or names of --categories-file. Once: list them all in one --categories.")
@click.option("--limit", type=int, help=f"At most N instances per category (embedded default: {GENERATE['limit']}).")
@click.option("--variant", type=click.Choice(defaults.preset_names()), default=GENERATE["variant"], show_default=True,
              help="Preset (manifests/variants/): coco (ShapeNetCOCO) or plain (ShapeNetPlain).")
@click.option("--views", type=int, help=f"Views per instance ({preset_values('views')}).")
@click.option("--width", type=int, help="Image width in pixels, 8..16384 (the intrinsics scale with it unless "
              "given; without --height the height keeps the preset's 4:3).")
@click.option("--height", type=int, help="Image height in pixels, 8..16384 (without --width the width keeps "
              "the preset's 4:3).")
@click.option("--focal", type=float, help="Focal length in pixels (fx = fy).")
@click.option("--cx", type=float, help="Principal point x in pixels (OpenCV, pixel centres at integers).")
@click.option("--cy", type=float, help="Principal point y in pixels.")
@click.option("--samples", type=int, help="Cycles samples of the RGB render (every view, the panorama-lit ones too).")
@click.option("--denoise", type=click.Choice(DENOISERS), help="OpenImageDenoise prefilter.")
@click.option("--quality", type=click.Choice(list(QUALITY)), default=GENERATE["quality"], show_default=True,
              help=QUALITY_HELP)
@click.option("--distance", metavar="LO,HI|D",
              help="Camera distance in bounding-box diagonals: LO,HI (uniform) or one value (fixed) "
                   "[default: the preset's]. Below about 1.4 (computed from the intrinsics) the object may "
                   "leave the frame: a warning names the limit.")
@click.option("--elevation", metavar="LO,HI|A",
              help="Camera elevation in degrees, within [-90, 90]: LO,HI (uniform) or one value "
                   "[default: the preset's].")
@click.option("--azimuth", metavar="LO,HI|A",
              help="Camera azimuth in degrees, within [-360, 360]: LO,HI (uniform) or one value "
                   "[default: the preset's]; 0 looks at the object's front.")
@click.option("--layers", type=int, help="Also write the first K depth-peeling layers (nocs_kK, depth_kK).")
@click.option("--backgrounds", help="Photo folder (e.g. COCO train2017), or panoramas | skimage | white "
              f"[{preset_values('background', ': ', '; ')}].")
@click.option("--lighting", type=click.Choice(LIGHTING), default=GENERATE["lighting"], show_default=True,
              help="auto: the panorama lights the object when backgrounds are panoramas, else the paper's "
                   "camera-relative lights; camera: always the camera-relative lights; environment: the "
                   "panorama (needs --backgrounds panoramas).")
@click.option("--coco-annotations", type=click.Path(path_type=Path),
              help="COCO instances_*.json: skip photos showing the rendered category.")
@click.option("--split", "split_text", cls=Once, default=GENERATE["split"], show_default=True,
              help="train,val,test fractions, assigned by hashing the model id.")
@click.option("--split-file", cls=Once, type=click.Path(path_type=Path), hint="put every list in one file",
              help="Split lists instead of hashing: only the instances it lists are rendered (a warning "
                   "counts the others, and the ids it names that were not found or that --limit cut).")
@click.option("--workers", "workers_text", default=GENERATE["workers"], show_default=True,
              help="Blender processes in parallel: N, or auto (one per core, or per --threads cores; at most "
                   "one per instance left and per 1.5 GB of free memory; one per GPU on GPU devices).")
@click.option("--seed", type=int, default=GENERATE["seed"], show_default=True, help="Seed of every random choice.")
@click.option("--timeout", type=float, default=GENERATE["timeout"], show_default=True,
              help="Seconds for each phase of an instance: preparing its mesh, then rendering (the "
                   "helper or worker is killed and restarted).")
@click.option("--half", is_flag=True, help="Write half floats in Layers.exr (default float32).")
@click.option("--memory-limit", type=int, help="Address-space cap, in MB, of each Blender worker and mesh-preparing helper "
                   "(a mesh over it fails).")
@click.option("--device", type=click.Choice(DEVICES), default=GENERATE["device"], show_default=True,
              help="Cycles device (auto: OptiX, then CUDA, then the CPU).")
@click.option("--gpus", help="GPU indices, e.g. 0,1: worker k renders on GPU gpus[k % n].")
@click.option("--engine", type=click.Choice(ENGINES), default=GENERATE["engine"], show_default=True,
              help="Renderer of the RGB images (the maps always come from Cycles' peeling).")
@click.option("--peel-colour", type=click.Choice(PEEL_COLOURS), default=GENERATE["peel_colour"], show_default=True,
              help="Color_01 / peel_01, the last hit's colour: its albedo, or shaded as the original "
                   "dataset's: Cycles' colour of the last-hit surface under the view's lights and world "
                   "with the surfaces in front of it transparent (one more RGB render per view; cost: "
                   "benchmarks/README.md).")
@click.option("--executor", type=click.Choice(EXECUTORS), default=GENERATE["executor"], show_default=True,
              help="Local process pool, or a Ray cluster (OUT on a filesystem every node sees).")
@click.option("--ray-address", help="Ray cluster to join: auto or HOST:PORT (default: start a local one).")
@click.option("--shard", help="I/N: only the I-th of N stable, disjoint parts of the instances (0 <= I < N).")
@click.option("--threads", type=int, help="Cycles threads per worker (default: cores / workers).")
@click.option("--no-pin", is_flag=True,
              help="Do not pin each local worker to cores of its own (pinned when they fit the run's cores).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def generate(out, shapenet_dir, mesh_dir, bop_dir, per_object, category, categories_file, up, front, categories,
             limit, variant, views, width, height,
             focal, cx, cy, samples, denoise, quality, distance, elevation, azimuth, layers, backgrounds, lighting,
             coco_annotations, split_text, split_file, workers_text, seed, timeout, half, memory_limit,
             device, gpus, engine, peel_colour, executor, ray_address, shard, threads, no_pin, no_progress):
    """Render a dataset into OUT (resumes when OUT holds an unfinished run of the same settings)."""
    from .pipeline.executors import make_executor
    from .pipeline.driver import Generator
    from .sources.select import SourceOptions, describe_background, select

    try:
        workers = options.parse_workers(workers_text)
        options.check_out(out)
        settings = options.render_settings(variant, views=views, width=width, height=height, focal=focal, cx=cx,
                                           cy=cy, samples=samples, denoise=denoise, distance=distance,
                                           elevation=elevation, azimuth=azimuth, layers=layers, seed=seed,
                                           half=half, engine=engine, lighting=lighting, quality=quality,
                                           peel_colour=peel_colour)
        background_kind = backgrounds if backgrounds is not None else settings.background["kind"]
        options.check_lighting(lighting, background_kind)
        run = options.run_options(out, timeout=timeout, memory_limit=memory_limit, threads=threads, no_pin=no_pin,
                                  device=device, gpus=gpus, executor=executor, ray_address=ray_address,
                                  shard=shard, progress=not no_progress)
        with warnings.catch_warnings(record=True) as caught:  # discovery's warnings: one line each
            warnings.simplefilter("always")
            source = SourceOptions(shapenet=shapenet_dir, meshes=mesh_dir, bop=bop_dir, per_object=per_object,
                                   category=category, categories=categories, categories_file=categories_file,
                                   limit=limit, seed=seed, up=up, front=front)
            chosen = select(source, backgrounds=background_kind, coco_annotations=coco_annotations,
                            split_text=split_text, split_file=split_file)
        for caught_warning in caught:
            click.echo(f"warning: {caught_warning.message}", err=True)
        options.check_out_apart(out, input_roots(chosen.source, backgrounds))
        for warning in chosen.warnings:
            click.echo(warning, err=True)
        found_gpus = check_device(device) if device != "cpu" else 0
        items = chosen.items
        if run.shard is not None:
            index, count = run.shard
            items = [i for i in items if splits.shard_of(i.key, count) == index]
        settings = settings.replace(source=chosen.source, split=chosen.split,  # paths as given, not this machine's
                                    background=describe_background(chosen.background, background_kind,
                                                                   coco_annotations))
        gen = Generator(out, settings, items, chosen.split_of, background=chosen.background, progress=run.progress,
                        synsets=tuple(c.synset for c in chosen.categories))
        done = gen.prepare_out()
        run = options.size_run(run, workers, len([i for i in items if i.key not in done]), found_gpus)
        runner = make_executor(run, Path(out) / contract.LOGS_DIR)
    except UserError as exc:
        fail_usage("generate", exc)
    too_near = options.distance_warning(settings, given=distance is not None)
    if too_near:
        click.echo(too_near, err=True)
    summary = gen.run(runner, run)
    click.echo(summary.line(), err=True)
    if summary.interrupted:
        click.echo("interrupted: the instances listed are complete; run the same command again to finish",
                   err=True)
        sys.exit(130)
    if summary.stopped:
        click.echo(f"stopped: {summary.stopped}", err=True)
    if summary.views:
        phases = ", ".join(f"{k} {v / summary.views:.3f}" for k, v in sorted(summary.phases.items())
                           if k in ("rgb", "peel", "peel_last", "shade", "write", "prepare", "setup"))
        click.echo(f"seconds per view: {phases}", err=True)
    for record in summary.failures[:10]:
        click.echo(f"failed: {contract.record_key(record)}: {record['reason']}", err=True)
    if summary.failed:
        click.echo(f"{summary.failed} instance(s) failed: see {out / contract.FAILURES}; "
                   "fix or remove them and run the same command again to retry", err=True)
    sys.exit(EXIT_STOPPED if summary.stopped else 1 if summary.failed else 0)


def input_roots(source: dict, backgrounds: str | None) -> list[tuple[str, Path]]:
    """The folders a run reads: mesh roots and the photo folder."""
    roots = []
    if source.get("kind") in ("meshes", "bop"):
        roots.append((f"--{source['kind']}", Path(source["root"])))
    for entry in source.get("roots", [source] if source.get("kind") == "shapenet" else []):
        roots.append(("--shapenet", Path(entry["root"])))
    if backgrounds and Path(backgrounds).is_dir():
        roots.append(("--backgrounds", Path(backgrounds)))
    return roots


@main.command(short_help="2-way Chamfer distance between two point sets.")
@click.argument("a", type=click.Path(path_type=Path))
@click.argument("b", type=click.Path(path_type=Path))
@click.option("--max-points", type=int, default=None, metavar="N",
              help="Prune each set to at most N seeded random points first [default: none, every point is "
                   "used; the paper's evaluation used 8000].")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the pruning.")
def chamfer(a, b, max_points, seed):
    """2-way Chamfer distance between point sets A and B (.ply, .npy, a view's Layers.exr or
    NOXRayTL PNG, or an instance folder: the union of both layers over its views)."""
    from .geometry import chamfer as ch
    from .dataset import points

    if max_points is not None and max_points < 1:
        fail_usage("chamfer", ArgError("--max-points", f"must be >= 1, got {max_points}"))
    try:
        pa, pb = points.points_from(a), points.points_from(b)
    except points.PointSetError as exc:
        fail_usage("chamfer", exc)
    pa, pb = ch.prune(pa, max_points, seed), ch.prune(pb, max_points, seed + 1)
    d = ch.chamfer(pa, pb)
    click.echo(f"chamfer {d:.8g}  x100 {100 * d:.6g}  ({len(pa)} vs {len(pb)} points)")


@main.command("fetch-photos", short_help="Fetch 12 sharp licensed photographs for --backgrounds.")
@click.argument("dest", type=click.Path(path_type=Path))
@click.option("--deb", type=click.Path(path_type=Path), metavar="FILE",
              help="An already downloaded mate-backgrounds_*.deb [default: apt-get download it].")
def fetch_photos(dest, deb):
    """Fetch the nature photographs of Debian's mate-backgrounds (GPL-2+) into DEST with their
    licences (LICENSES.json, copyright); then use them with --backgrounds DEST. DEST is new (in
    an existing folder), empty, or one fetch-photos wrote; its files are replaced whole."""
    from .sources.backgrounds import fetch_wallpapers

    folder = fetch_wallpapers(dest, deb=deb)
    click.echo(f"photos: {folder} (use: shapenetcoco generate OUT --backgrounds {dest})")


def check_device(device: str) -> int:
    """Ask Cycles (in a short Blender process) which GPU kinds it finds; ArgError if the one asked
    for is absent. Returns how many GPUs ``device`` will render on (0: auto falls back to the CPU)."""
    import json
    import subprocess

    from .pipeline.blender import WORKER_SCRIPT

    probe = WORKER_SCRIPT.with_name("devices.py")
    try:
        out = subprocess.run([sys.executable, str(probe)], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        raise ArgError("--device", "Cycles' device query took over 120 s; use --device cpu") from None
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


# Commands that live in their own modules; each module exposes ``command`` (a click
# command or group) and keeps heavy imports (torch, ...) inside the command bodies.
PLUGIN_COMMANDS = ("shapenetcoco.verify", "shapenetcoco.preview", "shapenetcoco.dataset.merge", "shapenetcoco.export.cli",
                   "shapenetcoco.model.cli")


def _register_plugins() -> None:
    import importlib

    for module in PLUGIN_COMMANDS:
        mod = importlib.import_module(module)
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
