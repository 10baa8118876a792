"""Append-only JSON-lines files (manifest.jsonl, failures.jsonl) that survive kills.

Each record is written with a single ``write`` of one complete line followed
by ``fsync``; a reader drops a torn last line (a run killed mid-write), and
``repair`` truncates it so the next append starts on a clean line.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def sync_and_hash(path: Path) -> dict:
    """{"sha256", "bytes"} of a file, after forcing it to disk (it is listed as durable next)."""
    with open(path, "rb+") as f:
        os.fsync(f.fileno())
    return {"sha256": sha256_file(path), "bytes": Path(path).stat().st_size}


def sync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def append_line(path: Path, record: dict) -> None:
    line = (json.dumps(record, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        start = os.lseek(fd, 0, os.SEEK_END)
        try:
            written = os.write(fd, line)
            if written != len(line):
                raise OSError(f"short write to {path} ({written} of {len(line)} bytes)")
            os.fsync(fd)
        except OSError:
            os.ftruncate(fd, start)  # no torn line in the middle of the file
            raise
    finally:
        os.close(fd)


def read_lines(path: Path) -> list[dict]:
    """Complete records of a JSON-lines file; a torn or unparsable last line is skipped."""
    if not Path(path).exists():
        return []
    records = []
    data = Path(path).read_bytes()
    for raw in data.split(b"\n"):
        if not raw.strip():
            continue
        try:
            records.append(json.loads(raw))
        except json.JSONDecodeError:
            continue
    return records


def repair(path: Path) -> None:
    """Cut a torn last line (no trailing newline) left by a killed writer."""
    path = Path(path)
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        with open(path, "r+b") as f:
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` through a temporary file and rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # no stray temporary file in OUT (e.g. a full disk)
        raise
