"""What every export shares: the views in order, the maps, shard sizes, sample keys, and DEST.

DEST is held to the rules OUT is (``dataset/writer.py``): new (in an existing folder), empty, or
an earlier export's (it holds :data:`MARK`); never inside OUT nor holding it. Every file is
staged in ``DEST/.partial`` while it is written and renamed into place once all of them are
written and counted; ``export.json`` (:data:`RECORD`: what was exported, every file with its
sha256, bytes and samples) is removed first and written last, so a DEST with a record is a
complete export. Files an earlier export listed that this one does not make are removed.
A full disk is one line and exit code 3 (``errors.DiskFull``), nothing half-written kept.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..dataset import card, contract, writer
from ..dataset.jsonfile import JsonFileError, read_json
from ..dataset.reader import Dataset, Instance, View
from ..errors import ArgError, DiskFull, UserError

FORMATS = ("webdataset", "parquet", "xnocs")
MARK = ".shapenetcoco-export"
RECORD = "export.json"
#: The default ``--shard-size``: webdataset and Parquet files of about this many bytes.
DEFAULT_SHARD = "500MB"
UNITS = {"KB": 10 ** 3, "MB": 10 ** 6, "GB": 10 ** 9, "TB": 10 ** 12}


class ExportError(UserError):
    """An export that cannot be made from this OUT into this DEST (the message says why)."""


@dataclass(frozen=True)
class ShardSize:
    """At most ``bytes`` bytes or ``samples`` views per file (one of them is None)."""

    bytes: int | None = None
    samples: int | None = None

    def full(self, size: int, samples: int, adding: int) -> bool:
        """Whether a file of ``size`` bytes and ``samples`` views is closed before ``adding`` more bytes."""
        if samples == 0:
            return False
        if self.samples is not None:
            return samples >= self.samples
        return size + adding > self.bytes

    def record(self) -> dict:
        return {"bytes": self.bytes} if self.bytes is not None else {"samples": self.samples}


def parse_shard_size(text: str) -> ShardSize:
    """``500MB``, ``2GB``, ``64KB`` (bytes, decimal units) or ``1000`` (views per file)."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMGT]B)?\s*", str(text), re.IGNORECASE)
    if not match:
        raise ArgError("--shard-size", f"{text!r} is neither a size (500MB, 2GB) nor a number of views (1000)")
    number, unit = match.groups()
    if unit is None:
        if "." in number or int(number) < 1:
            raise ArgError("--shard-size", f"{text!r}: a number of views is a whole number >= 1")
        return ShardSize(samples=int(number))
    size = int(float(number) * UNITS[unit.upper()])
    if size < 10 ** 4:
        raise ArgError("--shard-size", f"{text!r}: at least 10KB")
    return ShardSize(bytes=size)


def parse_maps(text: str | None, dataset: Dataset) -> tuple[str, ...]:
    """The maps of ``--maps`` (comma-separated names of the data contract), in the dataset's order;
    every map when None."""
    known = dataset.map_names
    if text is None:
        return known
    names = [n.strip() for n in text.split(",") if n.strip()]
    names = ["rgb" if n == "Color_00" else n for n in names]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ArgError("--maps", f"{', '.join(unknown) or repr(text)}: not maps of this dataset; they are "
                       f"{', '.join(known)}")
    return tuple(n for n in known if n in names)


def sample_key(view: View) -> str:
    """``<synset>/<model_id>/<8-digit view>`` in a webdataset-safe spelling: every character of
    the synset and model id outside ``A-Z a-z 0-9 _ -`` percent-encoded (UTF-8), so a key holds
    no dot (webdataset splits a file name at its first dot) and reads back with ``unquote``."""
    inst = view.instance
    return f"{_spell(inst.synset)}/{_spell(inst.model_id)}/{view.index:08d}"


def _spell(text: str) -> str:
    return "".join(c if c.isascii() and (c.isalnum() or c in "_-") else "".join(f"%{b:02X}" for b in c.encode())
                   for c in text)


def views_in_order(dataset: Dataset, split: str, shuffle: int | None) -> list[tuple[Instance, int]]:
    """Every view of ``split``, instance by instance in key order, or shuffled by ``--shuffle SEED``
    (the same seed, the same order)."""
    pairs = [(inst, v) for inst in dataset.instances(split) for v in inst.indices]
    if shuffle is not None and pairs:
        order = np.random.default_rng([shuffle, contract.SPLITS.index(split), 0x5A4D]).permutation(len(pairs))
        pairs = [pairs[i] for i in order]
    return pairs


def npy(array: np.ndarray) -> bytes:
    """``array`` as the bytes of a ``.npy`` file (no pickle)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def about(view: View) -> dict:
    """What a sample is: its instance and view (the ``meta.json`` of a webdataset sample)."""
    inst = view.instance
    return {"key": view.key, "split": inst.split, "category": inst.category, "synset": inst.synset,
            "model_id": inst.model_id, "view": view.index, "n_views": int(inst.record["views"])}


class Hashed:
    """A binary file that counts and hashes what is written to it (sha256, bytes)."""

    def __init__(self, f):
        self.f = f
        self.sha = hashlib.sha256()
        self.size = 0
        self.samples = 0  # views written into it, counted by its writer

    def write(self, data) -> int:
        data = bytes(data)
        self.f.write(data)
        self.sha.update(data)
        self.size += len(data)
        return len(data)

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        self.f.flush()

    @property
    def closed(self) -> bool:
        return self.f.closed

    def writable(self) -> bool:
        return True

    def close(self) -> None:
        """The staging writer closes the file itself (a library's close of its sink is a no-op)."""

    def entry(self, samples: int) -> dict:
        return {"sha256": self.sha.hexdigest(), "bytes": self.size, "samples": samples}


def source_record(dataset: Dataset) -> dict:
    """What was exported: OUT's format, generator, variant, seed, counts and the sha256 of its manifest."""
    manifest = dataset.root / contract.MANIFEST
    return {"format": dataset.format, "generator": dataset.meta.get("generator"),
            "variant": dataset.meta.get("variant"), "seed": dataset.meta.get("seed"),
            "instances": len(dataset), "views": dataset.n_views,
            "manifest_sha256": hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None}


class Destination:
    """DEST of one export: checked before any work, then filled through ``dataset/writer.py``'s
    :class:`~shapenetcoco.dataset.writer.OutputFolder` (see the module)."""

    def __init__(self, dest, out: Path, fmt: str):
        self.fmt = fmt
        self.folder = writer.OutputFolder("DEST", dest, MARK, command="shapenetcoco export", inputs=[("OUT", out)],
                                          mark_text="made by shapenetcoco export: the files its export.json lists "
                                                    "are replaced when it runs again\n")
        self.old_files: list[str] = []
        self.files: dict[str, dict] = {}
        self._count = 0

    @property
    def path(self) -> Path:
        return self.folder.path

    def check(self) -> None:
        """Before any work: OutputError (one line) when DEST cannot be used."""
        writer.check_apart(self.folder.arg, self.path, self.folder.inputs)  # OUT itself is said as such
        state = self.folder.check()
        if state == "ours" and (self.path / RECORD).exists():
            try:
                old = read_json(self.path / RECORD, ExportError, expect=dict, limit="dataset")
            except JsonFileError as exc:
                raise ExportError(f"DEST: {exc}; move it away or name a new folder") from None
            files = old.get("files") if isinstance(old.get("files"), dict) else {}
            self.old_files = [f for f in files if isinstance(f, str) and not any(
                p in ("", ".", "..") for p in f.split("/")) and f.split("/")[0] not in (MARK, writer.PARTIAL)]

    def room(self, needed: int) -> None:
        """DiskFull (exit 3, nothing written) when DEST's disk has less than ``needed`` bytes free."""
        probe = self.path if self.path.exists() else self.path.parent
        free = shutil.disk_usage(probe).free
        if needed > free:
            raise DiskFull(f"DEST: the export takes about {needed / 1e6:.0f} MB and the disk holding {probe} has "
                           f"{free / 1e6:.0f} MB free; nothing was written: free space and run the same command again")

    def __enter__(self) -> "Destination":
        self.folder.__enter__()
        try:
            self.folder.discard(RECORD)  # an export that stops on the way leaves no record claiming it complete
        except BaseException:
            self.folder.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, kind, exc, tb) -> None:
        self.folder.__exit__(kind, exc, tb)

    def staged_name(self) -> str:
        self._count += 1
        return f"file-{self._count:08d}"

    def stage(self, rel: str, data: bytes, samples: int = 0) -> str:
        """Stage ``data`` for ``DEST/<rel>``; returns the staged name (installed by :meth:`install_all`)."""
        name = self.staged_name()
        self.folder.stage(name, data)
        self.files[rel] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), "samples": samples,
                           "staged": name}
        return name

    @contextlib.contextmanager
    def stream(self, rel: str):
        """A :class:`Hashed` file for ``DEST/<rel>``, written as it is made (staged until
        :meth:`install_all`); set its ``samples``."""
        name = self.staged_name()
        with self.folder.stream(name) as f:
            hashed = Hashed(f)
            yield hashed
        self.files[rel] = {**hashed.entry(hashed.samples), "staged": name}

    def staged_file(self, rel: str) -> Path:
        """Where ``DEST/<rel>`` lies until it is installed."""
        return self.folder.staged_path(self.files[rel]["staged"])

    def rename(self, rel: str, new: str) -> None:
        """List the staged ``rel`` as ``new`` (a file name known only once its split is written)."""
        self.files[new] = self.files.pop(rel)

    def install_all(self, record: dict, card_text: str, sheet: bytes | None) -> None:
        """Rename every staged file into place, remove what an earlier export listed and this one
        did not make, then the card, its sheet and last the record."""
        for rel, entry in sorted(self.files.items()):
            self.folder.install_at(entry.pop("staged"), rel)
        extras = {card.CARD: card_text.encode("utf-8")}
        if sheet is not None:
            extras[card.SHEET] = sheet
        for rel in sorted(set(self.old_files) - set(self.files) - set(extras)):
            self.folder.discard(rel)
            _remove_empty_parents(self.path, rel)
        if sheet is None:
            self.folder.discard(card.SHEET)
        for name, data in extras.items():
            self.folder.stage(name, data)
            self.folder.install(name)
        listed = dict(sorted(self.files.items()))
        text = json.dumps(dict(record, files=listed), indent=1, sort_keys=True) + "\n"
        self.folder.stage(RECORD, text.encode("utf-8"))
        self.folder.install(RECORD)


def _remove_empty_parents(root: Path, rel: str) -> None:
    """Remove the folders of ``rel`` below ``root`` that an earlier export made and are now empty."""
    parent = (root / rel).parent
    while parent != root and root in parent.parents:
        try:
            parent.rmdir()
        except OSError:
            return
        parent = parent.parent


def generating(out: Path) -> str | None:
    """Who holds OUT's lock (a generate or merge run writing it), or None."""
    import fcntl
    import os
    import stat

    lock = Path(out) / contract.LOCK
    try:
        if not stat.S_ISREG(os.lstat(lock).st_mode):
            return None
        with open(lock, "r") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return f.read().strip() or "another process"
            fcntl.flock(f, fcntl.LOCK_UN)
    except OSError:
        return None
    return None


def export_record(dataset: Dataset, fmt: str, maps, shuffle, shard: ShardSize | None, splits: dict,
                  compress: bool = False) -> dict:
    return {"export": {"format": fmt, "shapenetcoco": __version__, "maps": list(maps) if maps else None,
                       "shuffle": shuffle, "shard_size": shard.record() if shard else None, "compress": compress},
            "source": source_record(dataset), "splits": splits}


def card_lines(fmt: str, splits: dict, maps) -> list[str]:
    """What an export's card adds after the counts: its files."""
    lines = [f"This folder is the dataset exported with `shapenetcoco export OUT DEST --format {fmt}`; "
             "`export.json` lists every file with its sha256, bytes and views.", ""]
    if fmt != "xnocs":
        lines += ["| split | files | views |", "|---|---|---:|"]
        lines += [f"| {s} | {_files(v['files'])} | {v['views']} |" for s, v in splits.items()]
        lines += ["", f"Maps in each sample: {', '.join(f'`{m}`' for m in maps)}.", ""]
    return lines


def _files(names: list[str]) -> str:
    """``train-{000000..000003}.tar``: a split's files as a brace pattern (webdataset's), or none."""
    if not names:
        return "none"
    if len(names) == 1:
        return f"`{names[0]}`"
    first, last = names[0], names[-1]
    start = next(i for i, (a, b) in enumerate(zip(first, last)) if a != b)
    while start and first[start - 1].isdigit():
        start -= 1
    end = start
    while end < len(first) and first[end].isdigit():
        end += 1
    return f"`{first[:start]}{{{first[start:end]}..{last[start:end]}}}{first[end:]}` ({len(names)} files)"


def check_counts(fmt: str, expected: dict[str, int], found: dict[str, int]) -> None:
    """The views written per split must be the views planned: a difference is a bug (exit 1)."""
    if expected != found:
        raise RuntimeError(f"export {fmt}: wrote {found} views per split but planned {expected}")
