"""``shapenetcoco model train | eval | predict``: the PyTorch reference model.

torch is imported inside the commands only (the base install has none): without
it every command prints one line naming the extra and exits 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..commands import CommandGroup

EXIT_USAGE = 2
INSTALL_HINT = "PyTorch is not installed; install the model extra: pip install -e '.[model]'"


def _fail(command: str, message: str) -> None:
    click.echo(f"shapenetcoco model {command}: error: {message}", err=True)
    sys.exit(EXIT_USAGE)


def _need_torch(command: str) -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        _fail(command, INSTALL_HINT)


def _size(command: str, text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        _fail(command, f"--size: expected WxH like 64x48, got {text!r}")
    return w, h


def _counts(command: str, text: str) -> list[int]:
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        _fail(command, f"--views: expected view counts like 1,2,3,5, got {text!r}")
    return counts


@click.group("model", cls=CommandGroup, short_help="Train, evaluate and run the paper's reference network.")
def command() -> None:
    """PyTorch reference model of the paper (SegNet, permutation-equivariant multi-view)."""


@command.command(short_help="Train on DATA's train split (resumable).")
@click.argument("data", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Run folder: last.pt (checkpoint, resumed by the same command) and log.jsonl.")
@click.option("--category", help="Category name, alias or synset, or a --category name DATA was made with "
                   "(default: every category of DATA).")
@click.option("--mode", type=click.Choice(["single", "multi"]), default="single", show_default=True,
              help="Single-view SegNet, or the multi-view network (shared weights, mean subtraction).")
@click.option("--views", type=int, default=5, show_default=True,
              help="multi: views per set (with --variable: the most, 1..N at random per batch).")
@click.option("--variable", is_flag=True, help="multi: a random number of views from 1 to --views.")
@click.option("--size", help="Network image size WxH (nearest-neighbour resize; default: the data's).")
@click.option("--epochs", type=int, default=10, show_default=True, help="Passes over the training split.")
@click.option("--batch-size", type=int, default=None,
              help="Views (single) or view sets (multi) per batch [paper: 2 single, 1 multi].")
@click.option("--lr", type=float, default=1e-4, show_default=True, help="Adam learning rate.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the weights, the batch order and the view sets.")
@click.option("--width-mult", type=float, default=1.0, show_default=True,
              help="Channel multiplier of SegNet (1: 64-128-256-512-512; 0.25 for a CPU model).")
@click.option("--loss", type=click.Choice(["mask-l2", "l2"]), default="mask-l2", show_default=True,
              help="The paper's 0.7 BCE mask + 0.3 masked L2, or the plain L2 (no mask predicted).")
@click.option("--no-peel", is_flag=True,
              help="Do not predict the peeled colour (its L2 term left out of the loss): the Output column of "
                   "the paper's Table 1 (L2: NOCS+Peel, L2+Mask: NOCS+Mask with --no-peel, NOCS+Mask+Peel).")
@click.option("--source", type=click.Choice(["exr", "png"]), default="exr", show_default=True,
              help="Targets from Layers.exr floats or the 8-bit PNGs.")
@click.option("--limit", type=int, help="At most N training instances.")
@click.option("--first-views", type=int,
              help="Train on only the first N views of each instance (default: all; multi: at least --views).")
@click.option("--init-from", type=click.Path(path_type=Path),
              help="multi: start from the weights of a single-view run (folder or .pt) of the same --width-mult; "
                   "with --pe scaled --alpha-init 0 the paper's Table 2 ordering (docs/experiments/table2.md).")
@click.option("--pe", type=click.Choice(["subtract", "scaled", "none"]), default="subtract", show_default=True,
              help="multi: the set layer: f - mean over views (paper), f - alpha x mean (alpha learned), or none.")
@click.option("--alpha-init", type=float, default=1.0, show_default=True,
              help="multi, --pe scaled: the starting alpha (1: the paper's layer, 0: the single-view network).")
@click.option("--pe-at", type=click.Choice(["all", "encoder", "decoder", "bottleneck"]), default="all",
              show_default=True, help="multi: where the set layers sit (all: after every block, as the paper).")
@click.option("--running-bn", is_flag=True,
              help="multi: BatchNorm's running averages at test time instead of each set's own statistics.")
@click.option("--save-every", type=int, default=1, show_default=True, help="Epochs between checkpoints.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1 ...")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train(data, out, category, mode, views, variable, size, epochs, batch_size, lr, seed, width_mult, loss,
          no_peel, source, limit, first_views, init_from, pe, alpha_init, pe_at, running_bn, save_every, device,
          no_progress):
    """Train on DATA's train split (validation loss on its val split), resumable."""
    _need_torch("train")
    from .data import list_instances, load_view
    from .train import ConfigError, TrainConfig
    from .train import train as run_train

    wh = _size("train", size)
    try:
        found = list_instances(data, "train", category)
    except (FileNotFoundError, ValueError) as exc:
        _fail("train", f"DATA: {exc}" if isinstance(exc, FileNotFoundError) else f"--category: {exc}")
    if not found:
        _fail("train", f"DATA: no training instances of {category or 'any category'} in {data}")
    if wh is None:
        first = load_view(found[0].folder, found[0].indices[0])
        wh = (first["rgb"].shape[2], first["rgb"].shape[1])
    if batch_size is None:
        batch_size = 2 if mode == "single" else 1
    cfg = TrainConfig(data=str(data), out=str(out), category=category, mode=mode, views=views,
                      variable=variable, width_px=wh[0], height_px=wh[1], epochs=epochs, batch_size=batch_size,
                      lr=lr, seed=seed, width=width_mult, loss=loss, peel=not no_peel, source=source, limit=limit, device=device,
                      progress=not no_progress, save_every=save_every, pool_views=first_views,
                      init=None if init_from is None else str(init_from), pe=pe, alpha_init=alpha_init, pe_at=pe_at,
                      set_norm=not running_bn)
    try:
        ckpt = run_train(cfg, echo=click.echo)
    except ConfigError as exc:
        _fail("train", str(exc))
    click.echo(f"checkpoint: {Path(out) / 'last.pt'} (epoch {ckpt['epoch']})")


@command.command("eval", short_help="Chamfer x100 per view count (Table 2) and DLT cameras.")
@click.argument("data", type=click.Path(path_type=Path))
@click.argument("checkpoints", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--views", "counts", default="1,2,3,5", show_default=True, help="View counts (columns).")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="test", show_default=True,
              help="Split of DATA to evaluate.")
@click.option("--threshold", type=float, default=0.7, show_default=True, help="Mask probability threshold.")
@click.option("--max-points", type=int, default=8000, show_default=True, help="Prune each cloud (seeded).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the point pruning and the robust DLT fits.")
@click.option("--limit", type=int, help="At most N instances.")
@click.option("--json", "json_out", type=click.Path(path_type=Path),
              help="Results file [default: eval_<split>.json beside the first checkpoint].")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1 ...")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def evaluate(data, checkpoints, counts, split, threshold, max_points, seed, limit, json_out, device, no_progress):
    """Chamfer x100 of view unions (Table 2) and DLT cameras for CHECKPOINTS (run folders or .pt)."""
    _need_torch("eval")
    from . import evaluate as ev

    ks = _counts("eval", counts)
    for c in checkpoints:
        if not (c.is_file() or (c / "last.pt").is_file()):
            _fail("eval", f"CHECKPOINT: {c} is neither a checkpoint nor a run folder with last.pt")
    if max_points < 1 or not 0 < threshold < 1:
        _fail("eval", "--max-points must be >= 1 and --threshold in (0, 1)")
    try:
        result = ev.evaluate(data, list(checkpoints), ks, split, threshold, max_points, seed, device, limit,
                             progress=not no_progress, echo=click.echo)
    except FileNotFoundError as exc:
        _fail("eval", f"DATA: {exc}")
    click.echo(ev.format_table(result))
    first = checkpoints[0]
    path = json_out or ((first if first.is_dir() else first.parent) / f"eval_{split}.json")
    ev.save(result, path)
    click.echo(f"results: {path}")


@command.command(short_help="Predict the maps and union.ply of one object's photos.")
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--threshold", type=float, default=0.7, show_default=True, help="Mask probability threshold.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1 ...")
def predict(checkpoint, images, out, threshold, device):
    """Predict the maps of the RGB images in IMAGES (one object) into OUT, with union.ply."""
    _need_torch("predict")
    from .predict import predict_folder

    if not (checkpoint.is_file() or (checkpoint / "last.pt").is_file()):
        _fail("predict", f"CHECKPOINT: {checkpoint} is neither a checkpoint nor a run folder with last.pt")
    if not images.is_dir():
        _fail("predict", f"IMAGES: {images} is not a folder")
    try:
        summary = predict_folder(checkpoint, images, out, threshold, device)
    except FileNotFoundError as exc:
        _fail("predict", f"IMAGES: {exc}")
    click.echo(f"{summary['images']} images, {summary['points']} points: {Path(out) / 'union.ply'}")
