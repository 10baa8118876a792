"""The generate pipeline: plan each instance, render it in a Blender worker, write
its files into a temporary folder, move it into place, then list it in the manifest.

The unit of work is ``build.build_instance``; executors (``pipeline/executors.py``) run it
where they like; this driver alone installs results and writes the manifest.

Layout and guarantees (docs/format.md, docs/failures.md):

- an instance is built in ``OUT/.partial/<synset>_<model_id>/`` and renamed
  into ``OUT/<split>/<synset>/<model_id>/`` only when every file is written;
  its manifest line is appended after the rename, so a listed instance is
  always complete; a folder without a manifest line is redone on resume;
- a failing instance (bad mesh, worker crash, timeout) is recorded in
  ``failures.jsonl`` and the run goes on;
- re-running the same command resumes: listed instances are skipped.
"""

from __future__ import annotations

import errno
import json
import os
import platform
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

from tqdm import tqdm

from .. import __version__
from ..dataset import contract
from ..dataset import manifest as mf
from ..dataset.exr import ExrError
from ..dataset.jsonfile import read_json
from ..dataset.out import (DatasetMismatch, OutUnusable, check_or_write_dataset, clear_partial, hold_lock,
                           make_partial, only_view_files, sweep_unlisted, update_dataset, write_index)
from ..sources.items import MeshItem
from .blender import RenderError, WorkerStartError
from .build import Built, BuildSpec, RemoteError, failure_reason, partial_dir, portable_text, source_record
from .settings import RenderSettings, RunSettings


DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
MIN_FREE_BYTES = 1024 * 1024


def disk_full(out: Path, exc: BaseException) -> bool:
    """Whether ``exc`` (or what it came from) means OUT ran out of space."""
    seen = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in DISK_FULL_ERRNOS:
            return True
        seen = seen.__cause__ or seen.__context__
    if isinstance(exc, (RenderError, RemoteError)) and ("No space left" in str(exc) or "[Errno 28]" in str(exc)):
        return True
    if isinstance(exc, (RenderError, RemoteError, OSError, ExrError)):  # a write that failed in other words
        try:
            return shutil.disk_usage(out).free < MIN_FREE_BYTES
        except OSError:
            return False
    return False


@dataclass
class Summary:
    made: int = 0
    skipped: int = 0
    failed: int = 0
    views: int = 0
    seconds: float = 0.0
    warnings: int = 0           # warning lines printed (dropped textures, skipped or upscaled photos, ...)
    failures: list = field(default_factory=list)
    phases: dict = field(default_factory=dict)
    stopped: str | None = None  # why the run stopped before the end (disk full), for the user
    stop_reason: str = "the disk was full"  # the same in a few fixed words, for dataset.json
    interrupted: bool = False   # Ctrl-C: the same command resumes

    def line(self) -> str:
        rate = self.views / self.seconds if self.seconds > 0 else 0.0
        warned = f", {self.warnings} warning(s) above" if self.warnings else ""
        return (f"made {self.made}, skipped {self.skipped} (already done), failed {self.failed}{warned}; "
                f"{self.views} views in {self.seconds:.1f} s ({rate:.2f} views/s)")


def versions() -> dict:
    out = {"shapenetcoco": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for package in ("bpy", "numpy", "trimesh", "OpenEXR", "pillow"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = None
    return out


def dataset_record(settings: RenderSettings, counts: dict | None = None, completion: dict | None = None) -> dict:
    """dataset.json: the format, the generator, the settings that shaped the data, versions, counts,
    and how far the last run got (``Generator.completion``; {} before a run begins)."""
    return {
        "format": contract.FORMAT,
        "generator": {"name": "shapenetcoco", "version": __version__},
        "variant": settings.variant,
        "seed": settings.seed,
        "intrinsics": settings.intrinsics.to_dict(),
        "config": settings.record(),
        "versions": versions(),
        "counts": counts or {},
        "completion": completion or {},
    }


class Generator:
    """The driver of a run: prepares OUT, hands the instances to an executor, installs what
    comes back, and writes the manifest, splits and dataset.json."""

    def __init__(self, out: Path, settings: RenderSettings, items: list[MeshItem], split_of: dict[str, str], *,
                 background=None, progress: bool = True, synsets: tuple[str, ...] = ()):
        self.out = Path(out)
        # every requested category gets a folder in every split, even an empty one (the original
        # multi-view loader with category='all' expects them)
        self.synsets = tuple(sorted(set(synsets) | {i.synset for i in items}))
        self.settings = settings
        self.items = items
        self.split_of = split_of
        self.background = background  # the live source(s) the caller opened, or None (white)
        self.progress = progress
        self.lock = threading.Lock()
        self.summary = Summary()
        self.done: set[str] | None = None  # keys already in the manifest, set by prepare_out

    # ------------------------------------------------------------------ setup

    def prepare_out(self) -> set[str]:
        """Create and lock OUT, check dataset.json, rewrite the manifest with one line per
        finished instance, clear everything unlisted; return the finished keys. An OS error on
        the way (a file where a folder goes, a lock file of another user, a full disk) is
        :class:`OutUnusable`, naming OUT and the reason; nothing listed is touched."""
        lock = self.out / contract.LOCK
        had_lock = lock.exists() or lock.is_symlink()
        try:
            return self._prepare_out()
        except BaseException as exc:
            if getattr(self, "lock_file", None) is not None:  # refused: leave no lock of ours behind
                self.lock_file.close()
                self.lock_file = None
                if not had_lock:
                    lock.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                where = f" ({exc.filename})" if exc.filename else ""
                raise OutUnusable(f"{self.out} cannot be prepared for this run: {exc.strerror or exc}{where}; "
                                  "fix or free it, or choose another OUT folder") from exc
            raise

    def _prepare_out(self) -> set[str]:
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        self.lock_file = hold_lock(out)
        check_or_write_dataset(out, dataset_record(self.settings))
        manifest = out / contract.MANIFEST
        manifest.touch()
        mf.repair(manifest)
        mf.repair(out / contract.FAILURES)
        records: dict[str, dict] = {}
        sources = {item.key: source_record(item) for item in self.items}
        for record in mf.read_lines(manifest):
            key = contract.record_key(record)
            if key in sources and record.get("source") != sources[key]:
                raise DatasetMismatch(f"{key} is listed in {manifest} as made from {record.get('source')} but "
                                      f"that id now comes from {sources[key]}; resume with the same inputs "
                                      "or choose a new OUT folder")
            folder = out / contract.instance_rel(record["split"], key)
            if folder.is_dir() and self.split_of.get(key, record["split"]) == record["split"]:
                records[key] = record
        lines = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records.values())
        if lines.encode() != manifest.read_bytes():
            mf.write_atomic(manifest, lines)
        clear_partial(out)
        make_partial(out)
        sweep_unlisted(out, records)
        for split in contract.SPLITS:
            for synset in self.synsets:
                (out / split / synset).mkdir(parents=True, exist_ok=True)
        self.done = set(records)
        # until the run ends, OUT says it is being made: a run killed on the way leaves "running";
        # a run refused before it builds anything puts back what was there (undo_start)
        self.before = {"completion": read_json(out / contract.DATASET_JSON, limit="dataset",
                                               expect=dict).get("completion", {}),
                       "failures": (out / contract.FAILURES).read_bytes() if (out / contract.FAILURES).is_file()
                       else None}
        update_dataset(out, completion=self.completion(self.done, state="running"))
        return self.done

    def undo_start(self) -> None:
        """OUT as it was before this run, for a run refused before any instance came back (an
        executor that cannot start: ``--ray-address`` unreachable, no GPU): its completion and
        the failures of the run before are put back, the build folder removed, the lock freed."""
        before = getattr(self, "before", None)
        try:
            clear_partial(self.out)
            if before is not None:
                update_dataset(self.out, completion=before["completion"])
                if before["failures"] is not None:
                    mf.write_atomic(self.out / contract.FAILURES, before["failures"].decode("utf-8", "replace"))
        finally:
            self.release()

    def completion(self, listed: set[str], state: str | None = None) -> dict:
        """dataset.json's ``completion``: the instances this run planned, how many of them are
        listed, how many failed, and ``state``: ``finished`` (every planned instance listed),
        ``incomplete`` (with its ``reason``) or ``running``. Only end states are recorded, never
        times: a resumed run that finishes writes what an uninterrupted one writes."""
        planned = {item.key for item in self.items}
        made = len(planned & set(listed))
        record = {"planned": len(planned), "made": made, "failed": self.summary.failed}
        if state is None:
            state = "finished" if made == len(planned) else "incomplete"
        record["state"] = state
        if state == "incomplete":
            record["reason"] = (self.summary.stop_reason if self.summary.stopped else "interrupted"
                                if self.summary.interrupted else f"{self.summary.failed} failed (failures.jsonl)")
        return record

    # ------------------------------------------------------------------ one instance

    def warn(self, message: str) -> None:
        with self.lock:
            self.summary.warnings += 1
            tqdm.write(message, file=sys.stderr)

    def install(self, built: Built) -> None:
        """Move a built instance into place and list it: the only writer of the manifest."""
        t0 = time.perf_counter()
        partial = Path(built.partial)
        record = built.record
        key = contract.record_key(record)
        source = partial / "source"
        final = self.out / contract.instance_rel(record["split"], key)
        if not final.resolve().is_relative_to(self.out.resolve()):
            raise ValueError(f"model id {record['model_id']!r} would leave the output folder")
        with self.lock:
            dest = self.out / contract.source_rel(key)
            if source.exists() and (dest.exists() or dest.is_symlink()):
                # prepare_out swept every unlisted sources/ folder whose job file proved it ours
                raise ValueError(f"{dest} exists and holds files shapenetcoco did not write; "
                                 "move it away and run the same command again")
            job_dest = self.out / contract.job_rel(key)
            job_dest.parent.mkdir(parents=True, exist_ok=True)
            # the job first: it is the record that makes the sources folder ours if the run dies here
            os.replace(partial / "job.stored.json", job_dest)
            if source.exists():
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(source, dest)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists() or final.is_symlink():
                if final.is_symlink() or not final.is_dir() or not only_view_files(final):
                    raise ValueError(f"{final} exists and holds files shapenetcoco did not write; "
                                     "move it away and run the same command again")
                shutil.rmtree(final)
            os.replace(partial / "instance", final)
            mf.sync_dir(final.parent)
            mf.append_line(self.out / contract.MANIFEST, record)
        shutil.rmtree(partial, ignore_errors=True)
        built.timings["finalize"] = built.timings.get("finalize", 0.0) + time.perf_counter() - t0

    def reset_failures(self) -> None:
        """failures.jsonl lists the failures of this run only (those of a run before are retried): an
        empty file, made atomically, that :meth:`fail` appends to, so it exists after every run,
        empty when nothing failed. On a full disk it is truncated in place (no new block needed)."""
        path = self.out / contract.FAILURES
        try:
            mf.write_atomic(path, "")
        except OSError as exc:
            if not disk_full(self.out, exc):
                raise
            with open(path, "w"):
                pass

    def fail(self, item: MeshItem, exc: BaseException) -> None:
        shutil.rmtree(partial_dir(self.out, item.key), ignore_errors=True)
        if isinstance(exc, WorkerStartError):  # nothing can render: stop, and blame no mesh
            with self.lock:
                if not self.summary.stopped:
                    self.summary.stopped = f"{exc}; fix the installation (pip check) and run the same command again"
                    self.summary.stop_reason = "a worker process did not start"
            return
        if disk_full(self.out, exc):
            free = shutil.disk_usage(self.out).free / 2**20
            with self.lock:
                self.summary.stopped = (f"the disk holding {self.out} is full ({free:.0f} MB free) while "
                                        f"writing {item.key}; nothing half-written is listed. Free some "
                                        "space and run the same command again to finish the job")
            return
        record = {"synset": item.synset, "model_id": item.model_id, "category": item.category,
                  "source": source_record(item), "reason": portable_text(failure_reason(exc), item)}
        if item.id_kind is not None:
            record["id_kind"] = item.id_kind
        with self.lock:
            self.summary.failed += 1
            self.summary.failures.append(record)
            try:
                mf.append_line(self.out / contract.FAILURES, record)
            except OSError as write_error:
                if disk_full(self.out, write_error):
                    self.summary.stopped = (f"the disk holding {self.out} is full; free some space and run "
                                            "the same command again")
                else:
                    raise

    # ------------------------------------------------------------------ run

    def spec(self, run: RunSettings) -> BuildSpec:
        """What every build of this run needs (picklable; the opened background travels along
        only within this process)."""
        from ..sources.select import describe_background

        # the record names a photo folder as given; a build elsewhere reopens it by absolute path
        return BuildSpec(out=str(self.out), render=self.settings, split_of=dict(self.split_of),
                         device=run.device, timeout=run.timeout,
                         background=None if self.background is None else describe_background(self.background),
                         opened=self.background)

    def run(self, executor, run: RunSettings) -> Summary:
        """Build every unfinished instance with ``executor`` (``executors.LocalExecutor`` or
        ``RayExecutor``: ``run(spec, items, on_result, stop)``) and install the results as they come."""
        start, cpu0 = time.perf_counter(), os.times()
        done = self.done if self.done is not None else self.prepare_out()
        self.reset_failures()
        todo = [i for i in self.items if i.key not in done]
        if len({i.key for i in todo}) != len(todo):
            raise ValueError("an instance is listed twice")
        self.summary.skipped = len(self.items) - len(todo)
        views = int(self.settings.views)
        (self.out / contract.LOGS_DIR).mkdir(exist_ok=True)
        bar = tqdm(total=len(todo), unit="inst", disable=not self.progress, dynamic_ncols=True,
                   desc="generate", file=sys.stderr)

        results = []  # one entry per instance that came back: a refusal before the first is undone

        def on_result(item: MeshItem, built: Built | None, exc: BaseException | None) -> None:
            results.append(item.key)
            if exc is None:
                try:
                    self.install(built)
                except Exception as install_error:
                    exc = install_error
            if exc is not None:
                self.fail(item, exc)
            else:
                with self.lock:
                    self.summary.made += 1
                    self.summary.views += views
                    for k, v in built.timings.items():
                        if isinstance(v, (int, float)) and k not in ("rss_mb", "pid"):
                            self.summary.phases[k] = self.summary.phases.get(k, 0.0) + v
                    try:
                        mf.append_line(self.out / contract.LOGS_DIR / "timings.jsonl",
                                       {"key": item.key, **built.timings})
                    except OSError:
                        pass  # a log line is not worth failing a finished instance for
            with self.lock:
                elapsed = time.perf_counter() - start
                bar.set_postfix(views_s=f"{self.summary.views / max(elapsed, 1e-9):.2f}",
                                failed=self.summary.failed)
                bar.update(1)

        try:
            executor.run(self.spec(run), todo, on_result, lambda: bool(self.summary.stopped), warn=self.warn)
        except KeyboardInterrupt:  # the executor has killed its workers; nothing half-made is listed
            self.summary.interrupted = True
        except BaseException:
            if not results:  # refused before it built anything: OUT is left as it was
                self.undo_start()
            raise
        finally:
            bar.close()
        clear_partial(self.out)
        try:
            self.write_splits_and_counts()
        except OSError as exc:
            if not disk_full(self.out, exc):
                raise
            self.summary.stopped = self.summary.stopped or (
                f"the disk holding {self.out} is full; free some space and run the same command again")
        self.summary.seconds = time.perf_counter() - start
        self.log_run(cpu0, run, getattr(executor, "pin_cores", None))
        self.release()
        return self.summary

    def release(self) -> None:
        """Let go of OUT's lock (the run is over: another run or verify may use OUT)."""
        if getattr(self, "lock_file", None) is not None:
            self.lock_file.close()
            self.lock_file = None

    def log_run(self, cpu0: os.times_result, run: RunSettings, pin_cores: int | None) -> None:
        """One line per run in ``.logs/runs.jsonl``: how it went (workers, threads, pinning,
        wall and this driver's own CPU seconds, not its workers'), for benchmarks and post-mortems."""
        cpu1 = os.times()
        line = {"finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "made": self.summary.made,
                "failed": self.summary.failed, "views": self.summary.views, "wall_s": self.summary.seconds,
                "driver_cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
                **run.log_record(), "pin_cores": pin_cores, "engine": self.settings.engine}
        try:
            mf.append_line(self.out / contract.LOGS_DIR / "runs.jsonl", line)
        except OSError:
            pass  # a log line is not worth failing a run for

    def write_splits_and_counts(self) -> None:
        """Sort the manifest by key (the same bytes whatever the order instances finished in,
        and for merged shards), then write the splits and dataset.json's counts."""
        records = mf.read_lines(self.out / contract.MANIFEST)
        listed = {contract.record_key(r) for r in records}
        write_index(self.out, records, dataset_record(self.settings, completion=self.completion(listed)))


