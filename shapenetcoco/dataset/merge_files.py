"""The files of a merge, held to generate's rules for OUT (docs/failures.md):

- **room first**: :func:`bytes_needed` is what the files to copy take on OUT's disk (whole
  blocks) plus the index; a merge that does not fit stops before it writes anything;
- **staged, checked, renamed**: each instance is put together in ``OUT/.partial/<name>/``,
  copied (its sha256 and size checked against the shard's manifest line while it is copied,
  fsynced) or, for ``--move`` on the shard's own filesystem, hard-linked (no data is written;
  size and identity checked), then renamed into place (job, sources, view files) and only then
  listed in OUT's manifest, as generate installs an instance;
- **the shards are only read**: ``--move`` deletes a shard's files (:func:`delete_moved`)
  only after the whole merge is written, so a merge that fails leaves every shard whole;
- **a full disk** (as ``writer.disk_full`` decides) is :class:`MergeStopped`, an
  :class:`errors.DiskFull` (exit 3), with what is staged of the instance at hand removed: OUT
  keeps what is listed and the same command finishes it.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path

from ..errors import DiskFull, UserError
from . import contract
from . import manifest as mf

#: A link that fails with one of these is made as a copy instead (another filesystem, one
#: without hard links, a file of another user under fs.protected_hardlinks).
NO_LINK_ERRNOS = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EACCES}
#: Room kept free besides the files and the index, as generate's MIN_FREE_BYTES.
MARGIN_BYTES = 1024 * 1024
CHUNK = 1 << 20


class MergeError(UserError, ValueError):
    """A merge refused (one line, exit 2): what is wrong, where, and what to do."""


class MergeStopped(DiskFull):
    """The disk holding OUT is too full for the merge: one line, exit 3; the shards are whole
    and the same command finishes the merge once there is room."""


class Damaged(MergeError):
    """A shard's file differs from its manifest line (checked while it is copied)."""


@dataclass
class Instance:
    """One instance to merge: its key, its shard, its manifest line and its files as
    (path in the shard, path relative to OUT); ``link``: hard links instead of copies."""

    key: str
    shard: Path
    record: dict
    files: list[tuple[Path, str]]
    link: bool = False

    def size(self, rel: str) -> int:
        return int(self.record["files"][rel]["bytes"])


# ---------------------------------------------------------------- room


def existing(path: Path) -> Path:
    """``path`` or its nearest existing parent (the folder whose disk OUT will be on)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still put on the disk holding ``path``."""
    info = os.statvfs(existing(path))
    return info.f_bavail * info.f_frsize


def block_bytes(path: Path) -> int:
    return os.statvfs(existing(path)).f_frsize or 4096


def same_filesystem(shard: Path, out: Path) -> bool:
    return os.stat(shard).st_dev == os.stat(existing(out)).st_dev


def rounded(size: int, block: int) -> int:
    return -(-size // block) * block


def bytes_needed(todo: list[Instance], out: Path, dataset_bytes: int) -> int:
    """What the merge writes on OUT's disk: the files it copies, in whole blocks, and for every
    instance its folders and manifest line (twice: appended, then in the sorted rewrite), the
    split lists and dataset.json (twice: a file is replaced through a temporary copy)."""
    block = block_bytes(out)
    data = sum(rounded(inst.size(rel), block) for inst in todo if not inst.link for _, rel in inst.files)
    lines = sum(len(json.dumps(inst.record, sort_keys=True)) + 1 for inst in todo)
    keys = sum(len(inst.key) + 1 for inst in todo)
    folders = 4 * block * len(todo)  # the instance and sources folders, staged and in place
    return data + 2 * lines + keys + 2 * rounded(dataset_bytes, block) + folders + MARGIN_BYTES


# ---------------------------------------------------------------- one instance


def staged_rel(record: dict, rel: str) -> str:
    """Where a file of an instance is staged inside its ``.partial`` folder: ``instance/...``
    (the view files), ``source/...`` (the carried mesh) or ``job.json``."""
    key = contract.record_key(record)
    if rel == str(contract.job_rel(key)):
        return "job.json"
    for prefix, into in ((f"{contract.instance_rel(record['split'], key)}/", "instance/"),
                         (f"{contract.source_rel(key)}/", "source/")):
        if rel.startswith(prefix):
            return into + rel[len(prefix):]
    raise ValueError(f"{rel!r} is not a file of instance {key}")  # contract.instance_paths checked it


def copy_checked(src: Path, dst: Path, listed: dict) -> None:
    """Copy ``src`` to the new file ``dst`` (fsynced, times and mode kept), hashing what is
    copied; :class:`Damaged` when its sha256 or size is not what the manifest line says."""
    digest, size = hashlib.sha256(), 0
    try:  # a link or FIFO put there since the plan was checked: refused, never waited on
        fd = os.open(src, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as exc:
        raise Damaged(f"{src} cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise Damaged(f"{src} is no longer a regular file")
    with open(fd, "rb") as reader, open(dst, "xb") as writer:
        while block := reader.read(CHUNK):
            digest.update(block)
            writer.write(block)
            size += len(block)
        writer.flush()
        os.fsync(writer.fileno())
    shutil.copystat(src, dst)
    if size != listed.get("bytes") or digest.hexdigest() != listed.get("sha256"):
        raise Damaged(f"{src} does not match its manifest line ({size} bytes, sha256 {digest.hexdigest()[:12]}..., "
                      f"listed as {listed.get('bytes')} bytes, sha256 {str(listed.get('sha256'))[:12]}...)")


def link_checked(src: Path, dst: Path, listed: dict) -> bool:
    """Hard-link ``src`` as ``dst``; False when this filesystem or file cannot be linked (copy
    it instead). The link is the shard's own file: its size is checked, its bytes are the
    shard's bytes (``verify`` checks their sha256)."""
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError as exc:
        if exc.errno in NO_LINK_ERRNOS:
            return False
        raise
    if os.stat(dst).st_size != listed.get("bytes") or not os.path.samefile(src, dst):
        raise Damaged(f"{src} has {os.stat(dst).st_size} bytes, its manifest line says {listed.get('bytes')}")
    return True


def stage(out: Path, inst: Instance) -> Path:
    """The instance's files put together in ``OUT/.partial/<name>/``; returns that folder."""
    folder = out / contract.PARTIAL_DIR / contract.partial_name(inst.key)
    if folder.exists():
        shutil.rmtree(folder)
    for src, rel in inst.files:
        dst = folder / staged_rel(inst.record, rel)
        dst.parent.mkdir(parents=True, exist_ok=True)
        listed = inst.record["files"][rel]
        if not (inst.link and link_checked(src, dst, listed)):
            copy_checked(src, dst, listed)
    (folder / "instance").mkdir(exist_ok=True)
    return folder


def install(out: Path, inst: Instance, folder: Path) -> None:
    """Rename a staged instance into place (its job first: the record that makes its sources
    folder ours if the merge dies here, as generate installs) and list it in the manifest."""
    key, record = inst.key, inst.record
    final = out / contract.instance_rel(record["split"], key)
    sources, job = out / contract.source_rel(key), out / contract.job_rel(key)
    for path in (job, sources, final):
        if path.exists() or path.is_symlink():
            raise MergeError(f"{path} exists and holds files shapenetcoco did not write; move it away and run "
                             "the same command again")
    if (folder / "job.json").exists():
        job.parent.mkdir(parents=True, exist_ok=True)
        os.replace(folder / "job.json", job)
    if (folder / "source").exists():
        sources.parent.mkdir(parents=True, exist_ok=True)
        os.replace(folder / "source", sources)
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(folder / "instance", final)
    mf.sync_dir(final.parent)
    mf.append_line(out / contract.MANIFEST, record)
    shutil.rmtree(folder)


def merge_instance(out: Path, inst: Instance) -> None:
    """Stage, check and install one instance; what is staged of it is removed on any failure."""
    folder = out / contract.PARTIAL_DIR / contract.partial_name(inst.key)
    try:
        install(out, inst, stage(out, inst))
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)  # room for the next try; the shard is untouched
        raise


# ---------------------------------------------------------------- --move


def delete_moved(instances: list[Instance]) -> list[str]:
    """After a finished merge: remove every merged file from its shard, then the instance and
    sources folders it leaves empty. Returns what could not be removed (path: reason)."""
    left = []
    for inst in instances:
        for src, _ in inst.files:
            try:
                src.unlink(missing_ok=True)
            except OSError as exc:
                left.append(f"{src}: {exc.strerror or exc}")
        key = inst.key
        for folder in (inst.shard / contract.instance_rel(inst.record["split"], key),
                       inst.shard / contract.source_rel(key)):
            prune_empty(folder)
    return left


def prune_empty(folder: Path) -> None:
    """Remove ``folder`` and the folders in it if they hold nothing else (bottom up)."""
    if not folder.is_dir() or folder.is_symlink():
        return
    for path in sorted(folder.rglob("*"), key=lambda p: len(p.parts), reverse=True):
        if path.is_dir() and not path.is_symlink():
            try:
                path.rmdir()
            except OSError:
                pass
    try:
        folder.rmdir()
    except OSError:
        pass
