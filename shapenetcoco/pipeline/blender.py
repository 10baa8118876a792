"""Blender worker processes: start ``blender_scripts/worker.py``, hand it job files,
wait for its answers with a timeout, restart it after a crash or a hang.

One process renders many instances (a fresh scene per job, BVH kept between the
views of a job), so ``import bpy`` is paid once per worker, not per view.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

# the repository's blender_scripts/ folder, shipped inside the package (pyproject: package-dir);
# wheels install unzipped, so the resource is a real file
WORKER_SCRIPT = Path(str(resources.files("shapenetcoco.blender_scripts") / "worker.py"))


def _note_for_tests(event: str) -> None:
    """A test hook (tests/conftest.py, "the blender marker"): where SHAPENETCOCO_BLENDER_LOG names
    a file, every worker start ("start", or "refused" under SHAPENETCOCO_NO_BLENDER) and every job
    handed to a worker already running ("job") appends a line, so the suite sees which tests, or
    their subprocesses, used Blender. Unset outside the tests: nothing is written."""
    path = os.environ.get("SHAPENETCOCO_BLENDER_LOG")
    if path:
        with open(path, "a") as f:  # one short append per line: safe from many processes
            f.write(f"{os.getpid()} {event}\n")


class RenderError(RuntimeError):
    """A job the worker could not finish: error text, crash or timeout."""


class WorkerProcess:
    """One Blender worker. ``run(job_path, timeout)`` -> the worker's timings dict."""

    def __init__(self, log_path: Path, threads: int = 0, memory_limit_mb: int | None = None,
                 gpu: int | str | None = None, pin_cores: int = 0):
        self.log_path = Path(log_path)
        self.pin_cores = pin_cores  # claim this many cores of its own (blender_scripts/worker.py)
        self.gpu = gpu
        self.threads = threads
        self.memory_limit_mb = memory_limit_mb
        self.proc: subprocess.Popen | None = None
        self._buffer = b""

    def start(self) -> None:
        _note_for_tests("refused" if os.environ.get("SHAPENETCOCO_NO_BLENDER") else "start")
        if os.environ.get("SHAPENETCOCO_NO_BLENDER"):  # the test suite's guard of its blender marker
            raise RenderError("starting Blender is disabled (SHAPENETCOCO_NO_BLENDER is set; in the tests: "
                              "this test starts Blender, mark it with @pytest.mark.blender)")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        if self.threads:
            env["SHAPENETCOCO_THREADS"] = str(self.threads)

        if self.pin_cores:
            env["SHAPENETCOCO_PIN_CORES"] = str(self.pin_cores)
        if self.memory_limit_mb:
            env["SHAPENETCOCO_MEMORY_MB"] = str(self.memory_limit_mb)
        if self.gpu is not None:  # this worker sees only its own GPU
            env["CUDA_VISIBLE_DEVICES"] = str(self.gpu)
        # own session: a timeout kills the worker's whole group; the worker exits by itself
        # when this process dies (it watches its parent)
        self.proc = subprocess.Popen([sys.executable, str(WORKER_SCRIPT)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=log, env=env, start_new_session=True)
        log.close()
        self._buffer = b""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def run(self, job_path: Path, timeout: float) -> dict:
        if not self.alive():
            self.start()
        else:
            _note_for_tests("job")  # a job for a worker started earlier (a test's shared worker)
        assert self.proc and self.proc.stdin and self.proc.stdout
        try:
            self.proc.stdin.write((str(job_path) + "\n").encode())
            self.proc.stdin.flush()
        except BrokenPipeError:
            self.kill()
            raise RenderError(f"Blender worker died before taking the job (log: {self.log_path})")
        line = self._read_line(timeout)
        try:
            answer = json.loads(line)
        except json.JSONDecodeError:
            answer = None
        if not isinstance(answer, dict) or answer.get("job") != str(job_path):
            self.kill()  # out of step: later answers could belong to other jobs
            raise RenderError(f"Blender worker answered out of protocol ({line[:200]!r}); worker restarted")
        if not answer.get("ok"):
            raise RenderError(answer.get("error", "unknown error in the Blender worker"))
        return answer.get("timings", {})

    def _read_line(self, timeout: float) -> bytes:
        deadline = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                self.kill()
                raise RenderError(f"timed out after {timeout:.0f} s (--timeout); worker killed")
            ready, _, _ = select.select([fd], [], [], min(left, 1.0))
            if not ready:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                code = self.proc.wait()
                self.proc = None
                reason = f"signal {-code}" if code < 0 else f"exit code {code}"
                raise RenderError(f"Blender worker crashed ({reason}); last lines of {self.log_path}: "
                                  + tail(self.log_path))
            self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        return line

    def kill(self) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.proc.wait()
        self.proc = None

    def interrupt(self) -> None:
        """SIGKILL the worker's process group from any thread; the thread waiting for its
        answer then sees the worker die (a RenderError)."""
        proc = self.proc
        if proc is not None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def close(self) -> None:
        if self.alive():
            try:
                self.proc.stdin.write(b"\n")
                self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except Exception:
                self.kill()
        self.proc = None


def tail(path: Path, lines: int = 3) -> str:
    try:
        text = Path(path).read_text(errors="replace").strip().splitlines()
    except OSError:
        return "(no log)"
    return " | ".join(text[-lines:])
