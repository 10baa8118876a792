"""Command-line values checked and turned into settings; every error names its option.

``ArgError(option, message)`` is what the CLI prints as one line, with exit code 2,
before any work starts.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from .dataset import contract
from .dataset.jsonfile import JsonFileError, read_json
from .dataset.out import foreign_partial
from .pipeline import defaults
from .pipeline.defaults import GENERATE
from .errors import ArgError
from .pipeline.settings import LIGHTING, QUALITY, RenderSettings, RunSettings


def parse_range(arg: str, text: str | None) -> list[float] | None:
    """``"LO,HI"`` or one number (LO = HI) -> [lo, hi]; None stays None."""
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


def parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise ArgError("--shard", f"expected I/N like 0/4, got {text!r}") from None
    if not (count >= 1 and 0 <= index < count):
        raise ArgError("--shard", f"expected 0 <= I < N, got {text!r}")
    return index, count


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


def check_out(out: Path) -> None:
    """OUT is a folder (or can be created) that generate may write, with nothing in its way:
    new, empty, or a shapenetcoco dataset (never a folder of someone else's files)."""
    out = Path(out)
    try:
        str(out).encode("utf-8")
    except UnicodeEncodeError:
        raise ArgError("OUT", f"{os.fsencode(out)!r} is not valid UTF-8; choose a folder name in UTF-8") from None
    if out.exists() and not out.is_dir():
        raise ArgError("OUT", f"{out} exists and is not a folder")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise ArgError("OUT", f"parent folder {parent} does not exist (create it first)")
    target = out if out.exists() else parent
    if not os.access(target, os.W_OK):
        raise ArgError("OUT", f"{target} is not writable (read-only file system or permissions)")
    for name in contract.FOLDERS:
        if (out / name).exists() and not (out / name).is_dir():
            raise ArgError("OUT", f"{out / name} is a file where generate keeps a folder; move it away")
    for name in contract.FILES:
        if (out / name).is_dir():
            raise ArgError("OUT", f"{out / name} is a folder where generate keeps a file; move it away")
    if out.is_dir():
        check_out_is_ours(out)
        problem = foreign_partial(out)
        if problem:
            raise ArgError("OUT", problem)


def check_out_is_ours(out: Path) -> None:
    """An existing OUT must be empty or a shapenetcoco dataset (dataset.json of ours)."""
    try:
        entries = sorted(os.listdir(out))
    except OSError as exc:
        raise ArgError("OUT", f"{out} cannot be read ({exc.strerror or exc})") from None
    meta = out / contract.DATASET_JSON
    if not entries or set(entries) <= {contract.LOCK, contract.LOGS_DIR, contract.PARTIAL_DIR}:
        return  # new, or a first run killed before it wrote dataset.json
    if not meta.exists():
        shown = ", ".join(e + ("/" if (out / e).is_dir() else "") for e in entries[:6])
        shown += ", ..." if len(entries) > 6 else ""
        if {contract.MANIFEST, contract.SPLITS_DIR, contract.JOBS_DIR} & set(entries):
            raise ArgError("OUT", f"{out} holds a dataset without its dataset.json (found: {shown}): its "
                           "settings cannot be checked, so it is not resumed; restore dataset.json or use a "
                           "new folder")
        raise ArgError("OUT", f"{out} is not empty and not a shapenetcoco dataset (found: {shown}); "
                       "generate writes only into a new or empty folder, or resumes its own datasets")
    try:
        record = read_json(meta, limit="dataset")
    except JsonFileError:
        return  # unreadable: the resume check names it
    if not (isinstance(record, dict) and str(record.get("format", "")).startswith("shapenetcoco-")):
        raise ArgError("OUT", f"{meta} is not a shapenetcoco dataset record; use a new or empty folder")


def check_out_apart(out: Path, roots: list[tuple[str, Path]]) -> None:
    """OUT neither lies inside an input folder nor contains one (``roots``: (option, folder)):
    a run must not read its own output, nor write among its inputs."""
    target = Path(out).resolve()
    for option, root in roots:
        root = Path(root).resolve()
        if target == root or target.is_relative_to(root):
            raise ArgError("OUT", f"{out} lies inside the {option} folder {root}; put OUT elsewhere")
        if root.is_relative_to(target):
            raise ArgError("OUT", f"{out} contains the {option} folder {root}; put OUT elsewhere")


SIZE_RANGE = (8, 16384)  # pixels, each side
MAX_DISTANCE = 1000.0  # camera distance, bounding-box diagonals


def image_size(preset: dict, width: int | None, height: int | None) -> tuple[int, int]:
    """(width, height) of ``--width``/``--height``; a side not given follows the preset's aspect.

    Every error names an option the user gave, with the value given: a given side out of
    range names itself, and a derived side out of range names the side it came from.
    """
    lo, hi = SIZE_RANGE
    base_w, base_h = preset["width"], preset["height"]
    for arg, value in (("--width", width), ("--height", height)):
        if value is not None and not lo <= value <= hi:
            raise ArgError(arg, f"must be between {lo} and {hi} pixels, got {value}")
    if width is not None and height is not None:
        return width, height
    if width is not None:
        given, value, other, derived = "--width", width, "height", round(base_h * (width / base_w))
    else:
        given, value, other, derived = "--height", height, "width", round(base_w * (height / base_h))
    if not lo <= derived <= hi:
        raise ArgError(given, f"{value} gives a {other} of {derived} px at the preset's {base_w}x{base_h} aspect, "
                       f"outside {lo}..{hi}; give --{other} too")
    return (value, derived) if given == "--width" else (derived, value)


def frame_limit(intr) -> float:
    """The closest camera distance (bounding-box diagonals) at which the bounding sphere (radius
    half a diagonal) fits the image around the optical axis: ``0.5 / sin(smallest half field of
    view)`` (``cameras.sphere_fits``); 1.39 for the presets' 640x480, f = 617.1 px."""
    return 0.5 / math.sin(min(intr.half_fov()))


def distance_warning(settings: RenderSettings, given: bool) -> str | None:
    """The one warning line for a distance range that starts below :func:`frame_limit`, or None."""
    limit = frame_limit(settings.intrinsics)
    lo = settings.distance[0]
    if lo >= limit - 1e-9:
        return None
    named = "--distance" if given else f"--distance (preset {settings.variant})"
    return (f"warning: {named}: {lo:g} diagonals is below {limit:.3g}, the closest distance at which the "
            f"object's bounding sphere fits the {settings.width}x{settings.height} image (f = {settings.fx:g} px); "
            "views nearer than that may cut the object off at the image border")


def check_lighting_name(lighting: str) -> None:
    """``--lighting`` is one of :data:`settings.LIGHTING`."""
    if lighting not in LIGHTING:
        raise ArgError("--lighting", f"expected one of {', '.join(LIGHTING)}, got {lighting!r}")


def check_lighting(lighting: str, background: str) -> None:
    """``--lighting`` is known, and ``environment`` has the panorama backgrounds (their light is
    the environment)."""
    check_lighting_name(lighting)
    if lighting == "environment" and background != "panoramas":
        raise ArgError("--lighting", f"environment lights the object with the panorama behind it, so it needs "
                       f"--backgrounds panoramas (this run's backgrounds: {background}); use auto or camera")


def render_settings(variant: str, *, views=None, width=None, height=None, focal=None, cx=None, cy=None,
                    samples=None, denoise=None, distance=None, elevation=None, azimuth=None, layers=None,
                    seed: int = GENERATE["seed"], half: bool = False, engine: str = GENERATE["engine"],
                    lighting: str = GENERATE["lighting"], quality: str = GENERATE["quality"],
                    peel_colour: str = GENERATE["peel_colour"]) -> RenderSettings:
    """The variant's preset with every option given on the command line applied and checked.
    ``quality`` puts a ``QUALITY`` level over the preset; ``samples`` and ``denoise`` go over both.

    A new image size scales the preset's intrinsics unless ``focal``/``cx``/``cy`` are given.
    Source, background and split are filled in later (``sources/select.py``); whether
    ``lighting`` suits the background is :func:`check_lighting`'s.
    """
    if variant not in defaults.preset_names():
        raise ArgError("--variant", f"unknown variant {variant!r} (known: {', '.join(defaults.preset_names())})")
    check_lighting_name(lighting)
    preset = defaults.load_preset(variant)  # a known variant: checked above
    config = dict(preset)
    if quality not in QUALITY:
        raise ArgError("--quality", f"expected one of {', '.join(QUALITY)}, got {quality!r}")
    config.update(QUALITY[quality], quality=quality)
    base_w, base_h = preset["width"], preset["height"]
    if width is not None or height is not None:
        width, height = image_size(preset, width, height)
        scale = width / base_w
        config.update(width=width, height=height, fx=preset["fx"] * scale, fy=preset["fy"] * scale,
                      cx=(preset["cx"] + 0.5) * scale - 0.5, cy=(preset["cy"] + 0.5) * (height / base_h) - 0.5)
    for arg, value in (("--focal", focal), ("--cx", cx), ("--cy", cy)):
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
    for arg, value, lo, hi, key in (("--views", views, 1, 10000, "views"), ("--samples", samples, 1, 65536, "samples"),
                                    ("--layers", layers, 1, 64, "layers")):
        if value is not None:
            if not (lo <= value <= hi):
                raise ArgError(arg, f"must be between {lo} and {hi}, got {value}")
            config[key] = value
    if samples is not None:  # every view, the panorama-lit ones too
        config["environment_samples"] = 0
    if denoise is not None:
        config["denoise"] = denoise
    for arg, text, key in (("--distance", distance, "distance"), ("--elevation", elevation, "elevation"),
                           ("--azimuth", azimuth, "azimuth")):
        value = parse_range(arg, text)
        if value is not None:
            config[key] = value
    shown = {"distance": distance, "elevation": elevation, "azimuth": azimuth}
    shown = {k: repr(v) if v is not None else f"the preset's {config[k][0]:g},{config[k][1]:g}"
             for k, v in shown.items()}
    if config["distance"][0] <= 0.5:
        raise ArgError("--distance", "must be more than 0.5 diagonals (the camera would be inside the object), "
                       f"got {shown['distance']}")
    if config["distance"][1] > MAX_DISTANCE:
        raise ArgError("--distance", f"must be at most {MAX_DISTANCE:g} diagonals (the object would be less than "
                       f"a pixel), got {shown['distance']}")
    if not (-90 <= config["elevation"][0] and config["elevation"][1] <= 90):
        raise ArgError("--elevation", f"must lie within [-90, 90] degrees, got {shown['elevation']}")
    if not (-360 <= config["azimuth"][0] and config["azimuth"][1] <= 360):
        raise ArgError("--azimuth", f"must lie within [-360, 360] degrees, got {shown['azimuth']}")
    try:
        return RenderSettings.from_preset(config, seed=seed, half=bool(half), engine=engine, lighting=lighting,
                                          peel_colour=peel_colour)
    except (TypeError, ValueError) as exc:
        raise ArgError("--variant", f"preset {variant!r} is malformed ({exc})") from None


def run_options(out: Path, *, timeout: float, memory_limit: int | None, threads: int | None, no_pin: bool,
                device: str, gpus: str | None, executor: str, ray_address: str | None, shard: str | None,
                progress: bool) -> RunSettings:
    """The run settings as given; workers and threads are sized later (:func:`size_run`)."""
    if not (timeout > 0 and math.isfinite(timeout)):
        raise ArgError("--timeout", f"must be > 0 seconds, got {timeout}")
    if memory_limit is not None and memory_limit < 256:
        raise ArgError("--memory-limit", f"must be at least 256 MB, got {memory_limit}")
    if threads is not None and not 1 <= threads <= 1024:
        raise ArgError("--threads", f"must be between 1 and 1024, got {threads}")
    if executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ArgError("--executor", "ray is not installed: pip install -e '.[ray]'") from None
    elif ray_address:
        raise ArgError("--ray-address", "only with --executor ray")
    return RunSettings(out=Path(out), workers=0, threads=threads or 0, pin=not no_pin, timeout=float(timeout),
                       memory_limit_mb=memory_limit, device=device, gpus=tuple(parse_gpus(gpus)),
                       executor=executor, ray_address=ray_address, shard=parse_shard(shard), progress=progress)


def size_run(run: RunSettings, workers: int | None, todo: int, found_gpus: int) -> RunSettings:
    """Workers and threads for ``todo`` instances left (``workers`` None: auto; docs/scale.md)."""
    from .pipeline.executors import auto_workers, usable_cores

    gpus = list(run.gpus)
    threads = run.threads or None
    if workers is None and run.executor == "ray":  # auto: one one-thread actor per cluster CPU
        threads = threads or 1
        workers = 0
    elif workers is None:
        if found_gpus > 1 and not gpus:  # auto: one worker on each GPU
            gpus = visible_gpus(found_gpus)
        workers = auto_workers(todo, gpus, gpu_render=found_gpus > 0, threads=threads,
                               memory_limit_mb=run.memory_limit_mb)
    threads = threads or max(1, usable_cores() // (workers or 1))
    return run.replace(workers=workers, threads=threads, gpus=tuple(gpus))


def visible_gpus(count: int) -> list:
    """The first ``count`` GPUs as CUDA_VISIBLE_DEVICES names them (a scheduler's allocation,
    possibly UUIDs), else the indices 0..count-1; worker k gets entry k % count."""
    visible = [g.strip() for g in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if g.strip()]
    return visible[:count] if visible else list(range(count))
