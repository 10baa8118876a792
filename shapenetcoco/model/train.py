"""Training: Adam (lr 1e-4), the combined mask + L2 loss, checkpoints and resume.

A run folder holds ``last.pt`` (model, optimizer, config, epochs done and the
loss history; written to a temporary file and renamed after every epoch, or
every ``save_every`` epochs and after the last) and
``log.jsonl`` (one line per epoch: mean training loss and its parts,
validation loss where the data has a val split, seconds). Running the same
command again resumes after the last finished epoch (a larger ``epochs``
trains further); a different config is refused. The data order and the views
drawn depend only on (seed, epoch), so a resumed run equals an uninterrupted
one.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..errors import UserError
from . import losses, nets
from .data import MultiViewDataset, ViewCountBatchSampler, ViewDataset, list_instances

CHECKPOINT = "last.pt"
LOG = "log.jsonl"
# settings that may change when a run is resumed
RESUMABLE = ("epochs", "device", "progress", "out", "data", "cache", "save_every")


class ConfigError(UserError, ValueError):
    """A bad setting, or a resume with different settings."""


@dataclass
class TrainConfig:
    data: str
    out: str
    category: str | None = None
    mode: str = "single"          # single | multi
    views: int = 5                # multi: views per set (fixed), or the most (variable)
    variable: bool = False        # multi: a random number of views 1..views per batch
    width_px: int = 64            # image size the network sees (nearest-neighbour resize)
    height_px: int = 48
    epochs: int = 10
    batch_size: int = 2           # instances per batch (multi) or views per batch (single)
    lr: float = 1e-4
    seed: int = 0
    width: float = 1.0            # channel multiplier of SegNet (0.25: a small CPU model)
    loss: str = "mask-l2"         # mask-l2 | l2
    peel: bool = True             # predict the peeled colour (its L2 term in the loss); False: Table 1's NOCS+Mask
    source: str = "exr"           # exr | png
    limit: int | None = None      # at most N training instances (quick runs, over-fitting)
    device: str = "auto"
    progress: bool = True
    cache: bool = True
    save_every: int = 1           # epochs between checkpoints (and always after the last)
    # multi-view network options (nets.MultiViewSegNet) and data ablations
    pe: str = "subtract"          # subtract (paper) | scaled (f - alpha * mean, alpha learned) | none
    pe_at: str = "all"            # all (paper) | encoder | decoder | bottleneck
    alpha_init: float = 1.0       # pe=scaled: the starting alpha (1: the paper's layer, 0: no exchange)
    set_norm: bool = True         # multi: each set's own BN statistics (False: BatchNorm's running averages)
    pool_views: int | None = None  # train on only the first N views of each instance (None: all)
    init: str | None = None       # start a multi-view run from a single-view checkpoint's weights

    def check(self) -> None:
        if self.mode not in ("single", "multi"):
            raise ConfigError(f"--mode: must be single or multi, got {self.mode!r}")
        if self.loss not in losses.LOSSES:
            raise ConfigError(f"--loss: must be one of {', '.join(losses.LOSSES)}, got {self.loss!r}")
        if self.source not in ("exr", "png"):
            raise ConfigError(f"--source: must be exr or png, got {self.source!r}")
        if self.limit is not None and self.limit < 1:
            raise ConfigError("--limit: must be >= 1")
        if self.save_every < 1:
            raise ConfigError("--save-every: must be >= 1")
        for name in ("views", "width_px", "height_px", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_px', '').replace('_', '-')}: must be >= 1")
        if self.width_px < 32 or self.height_px < 24:
            raise ConfigError("--size: at least 32x24 (five 2x2 pools)")
        if not (self.lr > 0) or not (self.width > 0):
            raise ConfigError("--lr and --width-mult must be > 0")
        if self.pe not in nets.PE_KINDS:
            raise ConfigError(f"--pe: must be one of {', '.join(nets.PE_KINDS)}, got {self.pe!r}")
        if self.pe_at not in nets.PE_PLACES:
            raise ConfigError(f"--pe-at: must be one of {', '.join(nets.PE_PLACES)}, got {self.pe_at!r}")
        if self.pool_views is not None and self.pool_views < 1:
            raise ConfigError("--first-views: must be >= 1")
        if self.mode == "multi" and self.pool_views is not None and self.pool_views < self.views:
            raise ConfigError("--first-views: at least --views")
        if self.init is not None and self.mode != "multi":
            raise ConfigError("--init-from: only for a multi-view run (--mode multi, from a single-view run)")
        if self.mode != "multi":
            given = [option for name, option in MULTI_ONLY.items() if getattr(self, name) != DEFAULTS[name]]
            if given:
                raise ConfigError(f"{given[0]}: only for a multi-view run (--mode multi)")

    @property
    def size(self) -> tuple[int, int]:
        return (self.width_px, self.height_px)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def make_loader(cfg: TrainConfig, split: str, shuffle: bool, instances=None):
    """A DataLoader over a split for the config's mode (None if the split is empty)."""
    common = dict(category=cfg.category, size=cfg.size, source=cfg.source, cache=cfg.cache,
                  instances=instances)
    if cfg.mode == "single":
        ds = ViewDataset(cfg.data, split, **common)
        if len(ds) == 0:
            return None
        gen = torch.Generator()
        gen.manual_seed(cfg.seed)
        return DataLoader(ds, batch_size=cfg.batch_size, shuffle=shuffle, generator=gen, num_workers=0)
    ds = MultiViewDataset(cfg.data, split, views=cfg.views, variable=cfg.variable and shuffle,
                          shuffle_views=shuffle, seed=cfg.seed, **common)
    if len(ds) == 0:
        return None
    sampler = ViewCountBatchSampler(ds, cfg.batch_size, shuffle=shuffle, seed=cfg.seed)
    return DataLoader(ds, batch_sampler=sampler, num_workers=0)


def set_epoch(loader, cfg: TrainConfig, epoch: int) -> None:
    if cfg.mode == "multi":
        loader.dataset.set_epoch(epoch)
    else:
        loader.generator.manual_seed(cfg.seed * 100003 + epoch)


def save_atomic(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, device="cpu") -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    return torch.load(path, map_location=device, weights_only=False)


#: TrainConfig's defaults: what a checkpoint made before a field existed was trained with
DEFAULTS = {f.name: f.default for f in fields(TrainConfig)}
#: the multi-view network's options (nets.MultiViewSegNet), by the train option that sets them
MULTI_ONLY = {"pe": "--pe", "alpha_init": "--alpha-init", "pe_at": "--pe-at", "set_norm": "--running-bn"}
NET_OPTIONS = tuple(MULTI_ONLY)


def build_model(cfg: dict) -> torch.nn.Module:
    """The network of a config (dict; options missing from older checkpoints take their defaults)."""
    return nets.build(cfg["mode"], cfg["width"], **{k: cfg.get(k, DEFAULTS[k]) for k in NET_OPTIONS})


def model_from_checkpoint(ckpt: dict, device="cpu") -> torch.nn.Module:
    cfg = ckpt["config"]
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval()


def _config_diff(old: dict, new: dict) -> list[str]:
    return [k for k in new if k not in RESUMABLE and old.get(k, DEFAULTS.get(k)) != new[k]]


def init_from_single(model: torch.nn.Module, path: str | Path) -> None:
    """Copy a single-view checkpoint's SegNet weights (and BN statistics) into a multi-view network."""
    try:
        ckpt = load_checkpoint(path)
    except FileNotFoundError:
        raise ConfigError(f"--init-from: {path}: no checkpoint there (give a run folder holding {CHECKPOINT}, "
                          "or a .pt file)") from None
    except Exception as exc:  # torch.load of a file that is no checkpoint: pickle, zip or tensor errors
        raise ConfigError(f"--init-from: {path} cannot be read as a checkpoint ({type(exc).__name__})") from None
    if not (isinstance(ckpt, dict) and isinstance(ckpt.get("config"), dict) and "model" in ckpt
            and {"mode", "width"} <= set(ckpt["config"])):
        raise ConfigError(f"--init-from: {path} is not a checkpoint of shapenetcoco model train")
    if ckpt["config"]["mode"] != "single" or ckpt["config"]["width"] != model.width:
        raise ConfigError(f"--init-from: {path} is not a single-view run of --width-mult {model.width}")
    model.net.load_state_dict(ckpt["model"])


def training_instances(cfg: TrainConfig):
    """The training split (at most ``limit`` instances), each with only its first
    ``pool_views`` views where that is set."""
    instances = list_instances(cfg.data, "train", cfg.category)[:cfg.limit]
    if cfg.pool_views is not None:
        instances = [inst.subset(inst.indices[:cfg.pool_views]) for inst in instances]
    return instances


def run_epoch(model, loader, loss_fn, opt=None, device="cpu", progress=None) -> dict:
    """One pass; trains when ``opt`` is given. Returns mean loss and parts per sample."""
    model.train(opt is not None)
    sums: dict[str, float] = {}
    count = 0
    with torch.set_grad_enabled(opt is not None):
        for batch in loader:
            rgb, target = batch["rgb"].to(device), batch["target"].to(device)
            pred = model(rgb)
            loss, parts = loss_fn(pred, target)
            if opt is not None:
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            n = rgb.shape[0]
            count += n
            for k, v in {"loss": float(loss.detach()), **parts}.items():
                sums[k] = sums.get(k, 0.0) + v * n
            if progress is not None:
                progress.update(1)
                progress.set_postfix(loss=f"{sums['loss'] / count:.4f}")
    return {k: v / max(count, 1) for k, v in sums.items()}


def train(cfg: TrainConfig, echo=print) -> dict:
    """Train (or resume) the run in ``cfg.out``; returns the final checkpoint dict."""
    cfg.check()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    device = pick_device(cfg.device)
    if not list_instances(cfg.data, "train", cfg.category):
        raise ConfigError(f"DATA: no training instances of {cfg.category or 'any category'} in {cfg.data}")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = build_model(asdict(cfg))
    if cfg.init is not None and not (out / CHECKPOINT).exists():  # a resumed run has its own weights
        init_from_single(model, cfg.init)
    model = model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history: list[dict] = []
    start = 0
    ckpt_path = out / CHECKPOINT
    if ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, device)
        diff = _config_diff(ckpt["config"], asdict(cfg))
        if diff:
            raise ConfigError(f"{ckpt_path} was trained with other settings ({', '.join(diff)}); "
                              "use another --out or the same settings")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        history = ckpt["history"]
        start = ckpt["epoch"]
        echo(f"resuming {ckpt_path} after epoch {start}")
    # the log holds exactly the finished epochs
    (out / LOG).write_text("".join(json.dumps(h) + "\n" for h in history))
    if start >= cfg.epochs:
        echo(f"already trained for {start} epochs (asked {cfg.epochs})")
        return {"config": asdict(cfg), "epoch": start, "model": model.state_dict(), "history": history}
    train_instances = training_instances(cfg)
    loader = make_loader(cfg, "train", shuffle=True, instances=train_instances)
    val = make_loader(cfg, "val", shuffle=False)
    loss_fn = losses.get(cfg.loss, peel=cfg.peel)
    echo(f"training {cfg.mode}-view SegNet (width x{cfg.width}, {nets.count_parameters(model):,} parameters) "
         f"on {len(loader.dataset)} {'views' if cfg.mode == 'single' else 'instances'} at "
         f"{cfg.width_px}x{cfg.height_px}, {device}")
    ckpt = None
    for epoch in range(start, cfg.epochs):
        torch.manual_seed(cfg.seed * 100003 + epoch)
        set_epoch(loader, cfg, epoch)
        t0 = time.time()
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=len(loader), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                       leave=False, dynamic_ncols=True)
        stats = run_epoch(model, loader, loss_fn, opt, device, bar)
        if bar is not None:
            bar.close()
        record = {"epoch": epoch + 1, "train": stats, "seconds": round(time.time() - t0, 2)}
        if val is not None:
            record["val"] = run_epoch(model, val, loss_fn, None, device)
        history.append(record)
        ckpt = {"config": asdict(cfg), "epoch": epoch + 1, "model": model.state_dict(),
                "optimizer": opt.state_dict(), "history": history,
                "versions": {"torch": torch.__version__}}
        if (epoch + 1) % cfg.save_every == 0 or epoch + 1 == cfg.epochs:
            save_atomic(ckpt, ckpt_path)
        with open(out / LOG, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        line = f"epoch {epoch + 1}/{cfg.epochs}: train loss {stats['loss']:.4f}"
        if "val" in record:
            line += f", val loss {record['val']['loss']:.4f}"
        echo(line + f" ({record['seconds']:.1f} s)")
    return ckpt


def config_fields() -> list[str]:
    return [f.name for f in fields(TrainConfig)]
