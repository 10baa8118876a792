"""An instance's files read once: each file's bytes are read in one pass, hashed from memory and
handed to the decoders (EXR and PNG decode from the same bytes), so no file is read twice;
files that are only hashed (meshes, jobs, the views of an instance that is not in the sample)
are streamed through the hash in 1 MB blocks.

:class:`Hasher` counts what it hashed (files, bytes, seconds spent reading and hashing) so
that the summary can say how fast the hashes ran (bytes hashed per second: disk speed when
the files are not in the page cache, hashlib's sha256 speed when they are).

Only regular files are opened (``O_NONBLOCK``, ``O_NOFOLLOW``, checked with ``fstat``), so a
FIFO or a device put in place of a file can neither block verify nor make it read for ever.
"""

from __future__ import annotations

import hashlib
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path

BLOCK = 1 << 20  # streaming hash block


class NotRegular(OSError):
    """The path is not a regular file (a FIFO, device, folder or symbolic link): not read."""


def _open(path: Path) -> int:
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if exc.errno in (getattr(os, "ELOOP", -1), getattr(os, "EMLINK", -1)):  # O_NOFOLLOW on a link
            raise NotRegular(f"{path.name} is a symbolic link") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise NotRegular(f"{path.name} is not a regular file")
    return fd


def read_bytes(path: Path) -> bytes:
    """The whole of regular file ``path`` (NotRegular for anything else)."""
    fd = _open(path)
    try:
        chunks = [os.read(fd, os.fstat(fd).st_size + 1)]  # one read, unless the file grows meanwhile
        while chunks[-1]:
            chunks.append(os.read(fd, BLOCK))
        return chunks[0] if len(chunks) <= 2 else b"".join(chunks)
    finally:
        os.close(fd)


@dataclass
class Hasher:
    """sha256 of files and bytes, with the count of what was hashed and the time it took."""

    files: int = 0
    bytes: int = 0
    seconds: float = 0.0
    _buffer: memoryview | None = field(default=None, repr=False, compare=False)  # one block, reused

    def file(self, path: Path) -> str:
        """The sha256 of regular file ``path``, streamed (NotRegular for anything else)."""
        start = time.perf_counter()
        h = hashlib.sha256()
        fd = _open(path)
        n = 0
        try:
            if self._buffer is None:
                self._buffer = memoryview(bytearray(BLOCK))
            while k := os.readv(fd, [self._buffer]):
                h.update(self._buffer[:k])
                n += k
        finally:
            os.close(fd)
        self._count(n, start)
        return h.hexdigest()

    def read(self, path: Path) -> tuple[bytes, str]:
        """The bytes of regular file ``path`` and their sha256 (read once)."""
        start = time.perf_counter()
        data = read_bytes(path)
        digest = hashlib.sha256(data).hexdigest()
        self._count(len(data), start)
        return data, digest

    def _count(self, n: int, start: float) -> None:
        self.files += 1
        self.bytes += n
        self.seconds += time.perf_counter() - start

    def as_dict(self) -> dict:
        return {"files": self.files, "bytes": self.bytes, "seconds": self.seconds}
