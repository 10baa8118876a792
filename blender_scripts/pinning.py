"""Core pinning of a Blender worker, done before ``import bpy`` (pure Python, stdlib only).

Why before bpy: TBB and Blender size their thread pools from the process's
affinity mask when bpy starts, so a worker pinned to one core keeps no idle
pool thread spinning in ``sched_yield`` on other workers' cores. Pinning after
``import bpy`` would leave those pools at the size of the whole machine.

``blender_scripts/worker.py`` calls ``claim_cores()`` as its first statement
after the standard library imports; ``SHAPENETCOCO_PIN_CORES`` (set by
``shapenetcoco/pipeline/blender.py``'s ``WorkerProcess(pin_cores=...)``) says how many.
"""

from __future__ import annotations

import os
import sys
import time

_CORE_LOCKS: list[int] = []  # fds whose flocks claim this worker's cores


def claim_cores() -> list[int]:
    """Pin this process to ``SHAPENETCOCO_PIN_CORES`` cores of its own, before bpy starts its
    thread pools (TBB and Blender size them from the affinity mask, so a one-core worker keeps
    no idle pool thread spinning in sched_yield on other workers' cores).

    A core is claimed with an flock on ``<tmp>/shapenetcoco-<host>-cpu-<core>.lock``, held for
    the life of the process (the kernel drops it when the process dies), so the workers of one
    run, of a Ray node's actors and of two runs on one machine (same TMPDIR) get cores no other
    worker holds. Only cores of this process's affinity mask (a SLURM or cgroup cpuset) are
    tried. With fewer free cores than asked, it tries again for 2 s (a killed predecessor may
    still hold its core for a moment), then runs unpinned and says so on stderr (the worker
    log). Returns the claimed cores."""
    wanted = int(os.environ.get("SHAPENETCOCO_PIN_CORES", "0") or 0)
    if wanted < 1 or not hasattr(os, "sched_setaffinity"):  # affinity is Linux only
        return []
    import fcntl
    import socket
    import tempfile

    prefix = os.path.join(tempfile.gettempdir(), f"shapenetcoco-{socket.gethostname()}-cpu-")
    deadline = time.monotonic() + 2.0
    while True:
        held = []
        for core in sorted(os.sched_getaffinity(0)):
            fd = _open_lock(f"{prefix}{core}.lock")
            if fd is None:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            held.append((core, fd))
            if len(held) == wanted:
                _CORE_LOCKS.extend(fd for _, fd in held)
                cores = [core for core, _ in held]
                os.sched_setaffinity(0, cores)
                return cores
        for _, fd in held:
            os.close(fd)
        if time.monotonic() > deadline:
            print(f"shapenetcoco worker: fewer than {wanted} free core(s) in {sorted(os.sched_getaffinity(0))} "
                  f"(locks {prefix}*.lock held by other workers); running unpinned", file=sys.stderr)
            return []
        time.sleep(0.1)


def _open_lock(path: str) -> int | None:
    """A read-only fd on ``path``, created if missing (another user's file opens read-only even
    where fs.protected_regular refuses O_CREAT on it); None when neither works."""
    for flags in (os.O_RDONLY, os.O_RDONLY | os.O_CREAT):
        try:
            return os.open(path, flags, 0o644)
        except OSError:
            continue
    return None
