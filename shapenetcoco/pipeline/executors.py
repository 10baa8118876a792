"""Where instances are built: a local pool of Blender workers, or a Ray cluster.

Both have one interface, ``run(spec, items, on_result, stop, warn)``: they run
``build.build_instance(spec, item, worker)`` for each instance and hand every result
back to the driver (``driver.Generator``) through ``on_result(item, built, error)``;
the driver alone moves instances into place and writes the manifest. ``stop()`` asks
them to start no new instance. With Ray, OUT must be on a filesystem every node
sees (NFS, Lustre, ...): builds write into ``OUT/.partial/`` and the driver
renames them, so an instance is complete or absent as with the local pool.
"""

from __future__ import annotations

import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path
from typing import Callable

from .build import Built, BuildSpec, RemoteError, build_instance, failure_reason
from ..errors import ArgError
from . import limits
from .blender import RenderError, WorkerProcess
from .settings import RunSettings
from ..sources.items import MeshItem

EXECUTORS = ("local", "ray")  # --executor
OnResult = Callable[[MeshItem, Built | None, BaseException | None], None]


#: Driver threads per Blender worker. With two, one thread prepares the next instance and
#: composites the last while the other's instance renders, so a worker never waits for the
#: driver; on 2 cores that ran 4 % slower than one (the driver's work then competes with both
#: workers; benchmarks/README.md, "Throughput"), so one is the default and
#: SHAPENETCOCO_THREADS_PER_WORKER=2 asks for two.
THREADS_PER_WORKER = 1


def threads_per_worker() -> int:
    try:
        return max(1, int(os.environ.get("SHAPENETCOCO_THREADS_PER_WORKER", THREADS_PER_WORKER)))
    except ValueError:
        return THREADS_PER_WORKER


class WorkerPool:
    """Up to ``size`` long-lived Blender workers, lent to the driver threads one job at a time.

    It has the interface ``build.build_instance`` uses of a worker: ``run(job_path, timeout)``
    and ``memory_limit_mb``. A worker is started on first need; a thread that finds every
    worker busy waits for one (in short waits, so that ``interrupt`` frees it at once)."""

    def __init__(self, size: int, make: Callable[[int], WorkerProcess], memory_limit_mb: int | None):
        self.size, self.make, self.memory_limit_mb = max(1, size), make, memory_limit_mb
        self.procs: list[WorkerProcess] = []
        self.free: queue.SimpleQueue[WorkerProcess] = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.interrupted = False

    def _take(self) -> WorkerProcess:
        with self.lock:
            if self.free.empty() and len(self.procs) < self.size:
                proc = self.make(len(self.procs))
                self.procs.append(proc)
                return proc
        while True:
            if self.interrupted:
                raise RenderError("the run was interrupted")
            try:
                return self.free.get(timeout=0.25)
            except queue.Empty:
                continue

    def run(self, job_path: Path, timeout: float) -> dict:
        proc = self._take()
        try:
            return proc.run(job_path, timeout)
        finally:
            self.free.put(proc)

    def interrupt(self) -> None:
        self.interrupted = True
        for proc in list(self.procs):
            proc.interrupt()

    def close(self) -> None:
        for proc in list(self.procs):
            proc.close()


class LocalExecutor:
    """``workers`` long-lived Blender processes, fed by ``threads_per_worker()`` driver threads
    each (``WorkerPool``)."""

    def __init__(self, workers: int, threads: int, memory_limit_mb: int | None, log_dir: Path,
                 gpus: list[int] | None = None, *, pin: bool = True):
        self.workers, self.threads, self.memory_limit_mb = workers, threads, memory_limit_mb
        self.pin_cores = pin_count(workers, threads) if pin else 0  # cores each worker claims; 0: unpinned
        self.log_dir, self.gpus = Path(log_dir), gpus or []
        self.pool = WorkerPool(workers, self._make_worker, memory_limit_mb)

    @property
    def procs(self) -> list[WorkerProcess]:
        return self.pool.procs

    def _make_worker(self, index: int) -> WorkerProcess:
        gpu = self.gpus[index % len(self.gpus)] if self.gpus else None
        return WorkerProcess(self.log_dir / f"worker{index}.log", threads=self.threads,
                             memory_limit_mb=self.memory_limit_mb, gpu=gpu, pin_cores=self.pin_cores)

    def run(self, spec: BuildSpec, items: list[MeshItem], on_result: OnResult, stop: Callable[[], bool],
            warn: Callable[[str], None] = lambda message: None) -> None:
        """Build ``items``; on Ctrl-C (or any exception in the driver) kill every Blender worker
        at once, report nothing more (an interrupted instance is neither made nor failed) and
        re-raise."""
        self.interrupted = False
        self.pool = WorkerPool(self.workers, self._make_worker, self.memory_limit_mb)

        def task(item: MeshItem) -> None:
            if stop() or self.interrupted:
                return
            try:
                built = build_instance(spec, item, self.pool, warn)
            except Exception as exc:  # every failure goes back to the driver
                if not self.interrupted:
                    on_result(item, None, exc)
            else:
                if not self.interrupted:
                    on_result(item, built, None)

        try:
            threads = min(len(items), max(1, self.workers) * threads_per_worker())
            if threads <= 1:
                for item in items:
                    task(item)
            else:
                pool = ThreadPoolExecutor(max_workers=threads)
                try:
                    pending = {pool.submit(task, item) for item in items}
                    while pending:  # short waits: a signal reaches this thread at once
                        _, pending = wait(pending, timeout=0.25)
                except BaseException:
                    self.interrupt()
                    raise
                finally:
                    pool.shutdown(wait=True, cancel_futures=True)
        except BaseException:
            self.interrupt()
            raise
        finally:
            self.pool.close()
            limits.close_all()  # the mesh-preparing helpers of this run's threads

    def interrupt(self) -> None:
        """Stop reporting results and kill every Blender worker's process group, and every
        mesh-preparing helper, now."""
        self.interrupted = True
        self.pool.interrupt()
        limits.close_all()


class RayExecutor:
    """One Ray actor per worker slot, each holding a Blender process; tasks lost with a node
    or a killed actor are retried (``max_task_retries``) on a restarted actor."""

    def __init__(self, address: str | None, workers: int | None, threads: int, memory_limit_mb: int | None,
                 *, gpus_per_task: float = 0.0, retries: int = 3, device_auto: bool = False, pin: bool = True):
        self.address, self.workers, self.threads = address, workers, threads
        self.memory_limit_mb, self.gpus_per_task, self.retries = memory_limit_mb, gpus_per_task, retries
        self.device_auto, self.pin = device_auto, pin
        self.pin_cores = None  # each actor decides

    def run(self, spec: BuildSpec, items: list[MeshItem], on_result: OnResult, stop: Callable[[], bool],
            warn: Callable[[str], None] = lambda message: None) -> None:
        import ray

        started_here = not ray.is_initialized()
        if started_here:
            try:
                ray.init(address=self.address, include_dashboard=False, log_to_driver=False,
                         ignore_reinit_error=True)
            except ConnectionError as exc:
                raise ArgError("--ray-address", f"cannot join the Ray cluster at {self.address}: {exc}") from None
        try:
            resources = ray.cluster_resources()
            gpus = int(resources.get("GPU", 0))
            if self.gpus_per_task and not gpus:
                if not self.device_auto:
                    raise ArgError("--device", "asks for GPUs but the Ray cluster has none (ray status); use "
                                   "--device cpu or auto")
                self.gpus_per_task = 0.0  # --device auto: the actors render on their CPUs
            slots = self.workers or max(1, int(resources.get("CPU", 1) // max(self.threads, 1)))
            if self.gpus_per_task:  # an actor waiting for a GPU that never frees would hang the run
                slots = min(slots, max(1, int(gpus // self.gpus_per_task)))
            actor_cls = ray.remote(max_restarts=-1, max_task_retries=self.retries)(BuildActor)
            actors = [actor_cls.options(num_cpus=self.threads, num_gpus=self.gpus_per_task).remote(
                spec, self.threads, self.memory_limit_mb, self.pin) for _ in range(min(slots, max(len(items), 1)))]
            pending: dict = {}
            queue = list(items)
            free = list(actors)
            while queue or pending:
                while queue and free and not stop():
                    actor = free.pop()
                    item = queue.pop(0)
                    pending[actor.build.remote(item)] = (item, actor)
                if not pending:
                    break
                done, _ = ray.wait(list(pending), num_returns=1)
                item, actor = pending.pop(done[0])
                free.append(actor)
                try:
                    built, error = ray.get(done[0])
                except Exception as exc:  # the actor died more times than it may be retried
                    on_result(item, None, exc)
                    continue
                if error is not None:
                    on_result(item, None, RemoteError(error))
                else:
                    on_result(item, built, None)
            for actor in actors:
                ray.kill(actor)
        finally:
            if started_here:
                ray.shutdown()


class BuildActor:
    """Lives in a Ray worker process; owns one Blender process for all its instances."""

    def __init__(self, spec: BuildSpec, threads: int, memory_limit_mb: int | None, pin: bool):
        self.spec = spec  # unpickled here: the background source is opened again on first use
        log = Path(spec.out) / ".logs" / f"ray-worker-{os.getpid()}.log"
        gpu_ids = _ray_gpu_ids()
        # Ray places at most a node's CPUs / threads actors on it; each worker claims cores of its own
        self.proc = WorkerProcess(log, threads=threads, memory_limit_mb=memory_limit_mb,
                                  gpu=gpu_ids[0] if gpu_ids else None,
                                  pin_cores=pin_count(1, threads) if pin else 0)

    def build(self, item: MeshItem):
        try:
            return build_instance(self.spec, item, self.proc), None
        except Exception as exc:  # reported to the driver, which records the failure
            return None, failure_reason(exc)


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask: a SLURM or cgroup cpuset counts;
    every logical CPU elsewhere)."""
    affinity = getattr(os, "sched_getaffinity", None)  # Linux only
    return len(affinity(0)) if affinity else os.cpu_count() or 1


def free_memory_mb() -> float | None:
    """Memory available to this process in MB: the host's MemAvailable, or less where a cgroup
    (SLURM's --mem, a container) caps it."""
    free = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            capped = (int(limit) - used) / 2**20
            free = capped if free is None else min(free, capped)
    except (OSError, ValueError):
        pass
    return free


WORKER_MEMORY_MB = 1500  # a 640x480 worker peaks near 400 MB; ShapeNet's largest meshes need more


def auto_workers(instances: int, gpus: list | None = None, gpu_render: bool = False, threads: int | None = None,
                 memory_limit_mb: int | None = None) -> int:
    """``--workers auto``: one per GPU of ``gpus``; one for a single GPU (``gpu_render``);
    otherwise one per ``threads`` usable cores (default 1: one-thread workers pinned to their
    own cores beat one many-thread worker: benchmarks/README.md, "Throughput"), at most one per instance to
    build and per ``WORKER_MEMORY_MB`` (or ``--memory-limit``) of available memory."""
    if gpus:
        return max(1, min(len(gpus), instances))
    if gpu_render:
        return 1
    memory = free_memory_mb()
    per_worker = max(WORKER_MEMORY_MB, memory_limit_mb or 0)
    by_memory = int(memory // per_worker) if memory else usable_cores()
    return max(1, min(usable_cores() // max(threads or 1, 1), instances, by_memory))


def pin_count(workers: int, threads: int) -> int:
    """How many cores each of ``workers`` workers with ``threads`` Cycles threads claims for
    itself (``threads``), or 0 (unpinned): when one worker has every core there is nothing to
    confine, and when the workers oversubscribe the cores the kernel balances them better."""
    cores = usable_cores()
    return threads if 1 <= threads < cores and workers * threads <= cores else 0


def _ray_gpu_ids() -> list[int]:
    try:
        import ray

        return [int(g) for g in ray.get_gpu_ids()]
    except Exception:
        return []


def make_executor(run: RunSettings, log_dir: Path):
    """The executor a run asks for."""
    if run.executor == "ray":
        return RayExecutor(run.ray_address, run.workers or None, run.threads, run.memory_limit_mb,
                           gpus_per_task=1.0 if run.device != "cpu" else 0.0, device_auto=run.device == "auto",
                           pin=run.pin)
    return LocalExecutor(run.workers, run.threads, run.memory_limit_mb, log_dir, list(run.gpus), pin=run.pin)
