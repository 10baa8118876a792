"""An input mesh prepared under the instance's limits, in a helper process.

Reading, checking and canonicalising a user's mesh file (``meshes/prepare.py``) would run in
the driver's Python, where ``--timeout`` and ``--memory-limit`` do not reach: one hostile file
could hold or sink the whole run. :func:`prepare_within` hands it to a helper process instead
(one per driver thread, started on the first input mesh and kept, like a Blender worker):

- its address space is capped at ``--memory-limit`` MB, as a Blender worker's is;
- it is killed after ``--timeout`` seconds on one mesh, and started again for the next;
- a crash, a kill or a ``MemoryError`` ends that instance as one failure naming the limit,
  and the run goes on.

Procedural models (the tool's own, bounded) are prepared in place. The helper runs
``python -m shapenetcoco.pipeline.limits``; requests and answers are length-prefixed pickles
over its stdin and stdout (both ends are this package: nothing else writes to them).
"""

from __future__ import annotations

import atexit
import os
import pickle
import resource
import select
import struct
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

from ..meshes import prepare
from ..sources.items import MeshItem
from .blender import WorkerStartError

MEMORY_ENV = "SHAPENETCOCO_PREPARE_MEMORY_MB"
START_TIMEOUT = 120.0  # seconds for a helper to import its modules
_HEADER = struct.Struct("<Q")


class PrepareBug(RuntimeError):
    """An unexpected exception while preparing a mesh in the helper (a bug): its one-line text;
    the helper's traceback is the exception's note."""

    def __init__(self, text: str):
        first, _, detail = text.partition("\n")
        super().__init__(first)
        if detail:
            self.add_note(detail)


def _write(stream, value) -> None:
    data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read_exact(fd: int, n: int, deadline: float | None) -> bytes:
    """``n`` bytes from ``fd``; TimeoutError past ``deadline`` (monotonic), EOFError at its end."""
    chunks, left = [], n
    while left:
        if deadline is not None:
            wait = deadline - time.monotonic()
            if wait <= 0 or not select.select([fd], [], [], wait)[0]:
                raise TimeoutError
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            raise EOFError
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read(fd: int, deadline: float | None):
    (size,) = _HEADER.unpack(_read_exact(fd, _HEADER.size, deadline))
    return pickle.loads(_read_exact(fd, size, deadline))


class Preparer:
    """One helper process; ``run(item, work, timeout)`` -> PreparedMesh or MeshError."""

    def __init__(self, memory_mb: int | None):
        self.memory_mb = memory_mb
        self.proc: subprocess.Popen | None = None

    def _start(self) -> subprocess.Popen:
        env = dict(os.environ)
        env.pop(MEMORY_ENV, None)
        if self.memory_mb:
            env[MEMORY_ENV] = str(self.memory_mb)
        # its own session: a Ctrl-C at the terminal reaches the driver, which stops the helpers itself
        return subprocess.Popen([sys.executable, "-m", "shapenetcoco.pipeline.limits"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, env=env, close_fds=True, start_new_session=True)

    def close(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            for stream in (self.proc.stdin, self.proc.stdout):
                stream.close()
            self.proc = None

    def _ready(self) -> None:
        """Wait for the new helper's first answer, sent once its modules are imported: its start
        is not counted against a mesh's --timeout."""
        try:
            kind, _ = _read(self.proc.stdout.fileno(), time.monotonic() + START_TIMEOUT)
            why = "" if kind == "ready" else f"it answered {kind!r} first"
        except TimeoutError:
            why = f"it gave no sign of life within {START_TIMEOUT:.0f} s"
        except EOFError:
            why = f"it exited (code {self.proc.wait()})"
        if why:
            self.close()
            raise WorkerStartError(f"the mesh-preparing helper (python -m shapenetcoco.pipeline.limits) did not "
                                   f"start: {why}")

    def run(self, item: MeshItem, work: Path, timeout: float) -> prepare.PreparedMesh:
        if self.proc is None or self.proc.poll() is not None:
            self.close()
            self.proc = self._start()
            self._ready()
        try:
            _write(self.proc.stdin, (item, Path(work)))
            kind, value = _read(self.proc.stdout.fileno(), time.monotonic() + timeout)
        except TimeoutError:
            self.close()
            raise prepare.MeshError(f"mesh {item.path}: timed out after {timeout:g} s (--timeout) preparing it; "
                                    "stopped: simplify the mesh or raise --timeout") from None
        except (EOFError, BrokenPipeError):
            code = self.proc.wait()
            self.close()
            raise prepare.MeshError(f"mesh {item.path}: preparing it ended the process (exit {code}); simplify "
                                    "the mesh or raise --memory-limit") from None
        if kind == "ok":
            return value
        if kind == "memory":
            self.close()  # a fresh helper for the next mesh
            raise prepare.MeshError(f"mesh {item.path}: preparing it needs more than --memory-limit "
                                    f"{self.memory_mb} MB; raise the limit or simplify the mesh")
        if kind == "mesh":
            raise prepare.MeshError(value)
        raise PrepareBug(value)


_LOCAL = threading.local()
_ALL: list[Preparer] = []
_ALL_LOCK = threading.Lock()


@atexit.register
def close_all() -> None:
    """Stop every helper of this process (each also ends by itself when its stdin closes): at
    the end of a run, on an interrupt, at exit. A thread asking again gets a new one."""
    with _ALL_LOCK:
        for preparer in _ALL:
            preparer.close()
        _ALL.clear()


def prepare_within(item: MeshItem, work: Path, source_dir: Path | None, *, timeout: float,
                   memory_mb: int | None) -> prepare.PreparedMesh:
    """:func:`meshes.prepare.prepare` of ``item``; a non-procedural one in this thread's helper
    process, limited to ``memory_mb`` MB of address space (None: no cap) and ``timeout``
    seconds. MeshError naming the limit where one is passed, or what is wrong with the mesh."""
    if item.procedural is not None:
        return prepare.prepare(item, work, source_dir)
    preparer = getattr(_LOCAL, "preparer", None)
    with _ALL_LOCK:
        if preparer is None or preparer.memory_mb != memory_mb or preparer not in _ALL:  # none, or closed
            if preparer is not None:
                preparer.close()
            preparer = _LOCAL.preparer = Preparer(memory_mb)
            _ALL.append(preparer)
    return preparer.run(item, work, timeout)


def _serve() -> None:
    """The helper: prepare each (item, work) read from stdin, answer on stdout, until EOF."""
    memory = os.environ.get(MEMORY_ENV)
    if memory:
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        limit = int(memory) << 20
        resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    stdin = sys.stdin.buffer
    stdout = os.fdopen(os.dup(1), "wb")  # the answer pipe; fd 1 itself goes to stderr, so nothing
    os.dup2(2, 1)                        # a library prints (at C level too) can reach the answers
    sys.stdout = sys.stderr
    _write(stdout, ("ready", os.getpid()))
    while True:
        try:
            item, work = _read(stdin.fileno(), None)
        except (EOFError, KeyboardInterrupt):
            return
        try:
            answer = ("ok", prepare.prepare(item, work, None))
        except prepare.MeshError as exc:
            answer = ("mesh", str(exc))
        except MemoryError:
            answer = ("memory", "")
        except Exception as exc:  # a bug: the driver raises it with this traceback as its note
            answer = ("bug", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
        except KeyboardInterrupt:
            return
        _write(stdout, answer)


if __name__ == "__main__":
    _serve()
