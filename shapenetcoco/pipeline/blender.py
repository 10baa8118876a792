"""Blender worker processes: start ``blender_scripts/worker.py``, hand it job files,
wait for its answers with a timeout, restart it after a crash or a hang.

One process renders many instances (a fresh scene per job, BVH kept between the
views of a job), so ``import bpy`` is paid once per worker, not per view.

The protocol has pipes of its own (``SHAPENETCOCO_PROTOCOL_FDS``: the worker reads job
paths from one and answers on the other), and the worker's stdout and stderr both go to
its log, so nothing Blender prints can be taken for an answer. The worker's first line is
``{"ready": true, ...}``, sent once ``bpy`` is imported: a worker that dies or answers
anything else first did not start (:class:`WorkerStartError`, with the last line of its log
and the log's path), which stops a run at once instead of failing every instance.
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


class WorkerStartError(RenderError):
    """A Blender worker that could not start (bpy does not import, the machine refuses the
    process): nothing of the run can render, so the run stops."""


PROTOCOL_ENV = "SHAPENETCOCO_PROTOCOL_FDS"
#: Signals that end a starting worker from outside (a kill, the OOM killer, a closed terminal):
#: the instance's crash. Any other end before the ready line (an exit, SIGABRT or SIGSEGV
#: while ``bpy`` loads) is an install that cannot start.
EXTERNAL_SIGNALS = {signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGHUP}
START_TIMEOUT = 300.0  # seconds for ``import bpy`` and the worker's set-up


class WorkerProcess:
    """One Blender worker. ``run(job_path, timeout)`` -> the worker's timings dict."""

    #: "pipes": the protocol on pipes of its own, opened by a ready line (this version's worker);
    #: "stdio": job paths on stdin, answers on stdout, no ready line (a worker of an older checkout)
    protocol = "pipes"

    def __init__(self, log_path: Path, threads: int = 0, memory_limit_mb: int | None = None,
                 gpu: int | str | None = None, pin_cores: int = 0):
        self.log_path = Path(log_path)
        self.pin_cores = pin_cores  # claim this many cores of its own (blender_scripts/worker.py)
        self.gpu = gpu
        self.threads = threads
        self.memory_limit_mb = memory_limit_mb
        self.proc: subprocess.Popen | None = None
        self._jobs = None       # the binary stream job paths are written to
        self._answers = -1      # the fd answers are read from
        self._buffer = b""
        self.last_exit: int | None = None  # the exit status of the worker that last ended (negative: a signal)

    def start(self) -> None:
        _note_for_tests("refused" if os.environ.get("SHAPENETCOCO_NO_BLENDER") else "start")
        if os.environ.get("SHAPENETCOCO_NO_BLENDER"):  # the test suite's guard of its blender marker
            raise RenderError("starting Blender is disabled (SHAPENETCOCO_NO_BLENDER is set; in the tests: "
                              "this test starts Blender, mark it with @pytest.mark.blender)")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env.pop(PROTOCOL_ENV, None)
        if self.threads:
            env["SHAPENETCOCO_THREADS"] = str(self.threads)
        if self.pin_cores:
            env["SHAPENETCOCO_PIN_CORES"] = str(self.pin_cores)
        if self.memory_limit_mb:
            env["SHAPENETCOCO_MEMORY_MB"] = str(self.memory_limit_mb)
        if self.gpu is not None:  # this worker sees only its own GPU
            env["CUDA_VISIBLE_DEVICES"] = str(self.gpu)
        self._buffer = b""
        with open(self.log_path, "ab") as log:
            if self.protocol == "stdio":
                self._start_stdio(env, log)
                return
            jobs_r, jobs_w = os.pipe()
            answers_r, answers_w = os.pipe()
            env[PROTOCOL_ENV] = f"{jobs_r},{answers_w}"
            try:
                # own session: a timeout kills the worker's whole group; the worker exits by itself
                # when this process dies (it watches its parent)
                self.proc = subprocess.Popen([sys.executable, str(WORKER_SCRIPT)], stdin=subprocess.DEVNULL,
                                             stdout=log, stderr=log, env=env, start_new_session=True,
                                             pass_fds=(jobs_r, answers_w))
            except OSError as exc:
                for fd in (jobs_w, answers_r):
                    os.close(fd)
                self.proc = None
                raise WorkerStartError(f"the Blender worker could not be started: {exc}") from exc
            finally:
                os.close(jobs_r)  # the worker's ends: this process keeps none of them open
                os.close(answers_w)
        self._jobs, self._answers = os.fdopen(jobs_w, "wb"), answers_r
        self._await_ready()

    def _start_stdio(self, env: dict, log) -> None:
        self.proc = subprocess.Popen([sys.executable, str(WORKER_SCRIPT)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=log, env=env, start_new_session=True)
        self._jobs, self._answers = self.proc.stdin, self.proc.stdout.fileno()

    def _await_ready(self) -> None:
        """Read the worker's first line: its ready message, or the reason it did not start."""
        self.last_exit = None
        try:
            line = self._read_line(START_TIMEOUT)
        except RenderError as exc:
            if self.last_exit is not None and -self.last_exit in EXTERNAL_SIGNALS:  # killed: a crash, not a bad install
                raise RenderError(f"Blender worker crashed while starting (signal {-self.last_exit}); "
                                  f"log: {self.log_path}") from None
            how = "it timed out" if "timed out" in str(exc) else str(exc).split(";")[0].lower()
            raise WorkerStartError(f"the Blender worker did not start: {last_line(self.log_path)} ({how}; log: "
                                   f"{self.log_path})") from None
        try:
            ready = json.loads(line)
        except json.JSONDecodeError:
            ready = None
        if not (isinstance(ready, dict) and ready.get("ready") is True):
            self.kill()
            raise WorkerStartError(f"the Blender worker did not start: it answered {line[:120]!r} where it says "
                                   f"it is ready (log: {self.log_path})")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def run(self, job_path: Path, timeout: float) -> dict:
        if not self.alive():
            self.start()
        else:
            _note_for_tests("job")  # a job for a worker started earlier (a test's shared worker)
        assert self.proc and self._jobs is not None
        try:
            self._jobs.write((str(job_path) + "\n").encode())
            self._jobs.flush()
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
        fd = self._answers
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                self.kill()
                raise RenderError(f"timed out after {timeout:g} s (--timeout); worker killed")
            ready, _, _ = select.select([fd], [], [], min(left, 1.0))
            if not ready:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                code = self.last_exit = self.proc.wait()
                self._drop()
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
        self._drop()

    def _drop(self) -> None:
        """Forget the stopped worker and close this side of its protocol."""
        if self._jobs is not None:
            try:
                self._jobs.close()
            except OSError:
                pass
        if self._answers >= 0 and self.protocol == "pipes":
            os.close(self._answers)
        self._jobs, self._answers, self.proc = None, -1, None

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
                self._jobs.write(b"\n")
                self._jobs.flush()
                self.proc.wait(timeout=10)
            except Exception:
                self.kill()
        if self.proc is not None:
            self._drop()


def tail(path: Path, lines: int = 3) -> str:
    try:
        text = Path(path).read_text(errors="replace").strip().splitlines()
    except OSError:
        return "(no log)"
    return " | ".join(text[-lines:])


def last_line(path: Path) -> str:
    """The last line of a worker's log that says something (its error, as a rule)."""
    try:
        lines = [line.strip() for line in Path(path).read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "(no log)"
    return lines[-1][:300] if lines else "(the log is empty)"
