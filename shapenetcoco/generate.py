"""The generate pipeline: plan each instance, render it in a Blender worker, write
its files into a temporary folder, move it into place, then list it in the manifest.

Layout and guarantees (README "Data format", "Failure behaviour"):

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
import fcntl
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

from . import __version__, composite, meshprep, plan
from .io import manifest as mf
from .io.exr import ExrError
from .render import RenderError, WorkerProcess
from .sources.items import MeshItem
from .splits import SPLITS

# settings that change how a run goes, not what it makes: ignored when resuming
RUNTIME_KEYS = ("workers", "timeout", "threads", "progress", "memory_limit_mb", "limit", "categories",
                "device", "gpus", "shard", "executor", "ray_address", "out", "pin", "pin_cores")


class DatasetMismatch(ValueError):
    """OUT holds a dataset made with another configuration."""


class DatasetBusy(ValueError):
    """Another run holds OUT's lock."""


class DiskFull(OSError):
    """OUT's file system is full: the run stops, the same command resumes it."""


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
    failures: list = field(default_factory=list)
    phases: dict = field(default_factory=dict)
    stopped: str | None = None  # why the run stopped before the end (disk full)

    def line(self) -> str:
        rate = self.views / self.seconds if self.seconds > 0 else 0.0
        return (f"made {self.made}, skipped {self.skipped} (already done), failed {self.failed}; "
                f"{self.views} views in {self.seconds:.1f} s ({rate:.2f} views/s)")


def versions() -> dict:
    out = {"shapenetcoco": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for package in ("bpy", "numpy", "trimesh", "OpenEXR", "pillow"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = None
    return out


def dataset_record(config: dict, counts: dict | None = None) -> dict:
    return {
        "format": "shapenetcoco-v1",
        "generator": {"name": "shapenetcoco", "version": __version__},
        "variant": config["variant"],
        "seed": config["seed"],
        "intrinsics": plan.intrinsics(config).to_dict(),
        "config": {k: v for k, v in config.items() if k not in RUNTIME_KEYS},
        "versions": versions(),
        "counts": counts or {},
    }


def check_or_write_dataset(out: Path, config: dict) -> None:
    path = out / "dataset.json"
    record = dataset_record(config)
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetMismatch(f"{path} is unreadable ({exc}); use a new OUT folder") from exc
        if old.get("config") != record["config"]:
            changed = sorted(k for k in set(old.get("config", {})) | set(record["config"])
                             if old.get("config", {}).get(k) != record["config"].get(k))
            raise DatasetMismatch(f"{out} holds a dataset made with other settings ({', '.join(changed)}); "
                                  "resume with the same options or choose a new OUT folder")
        return
    mf.write_atomic(path, json.dumps(record, indent=1, sort_keys=True) + "\n")


def instance_dir(out: Path, split: str, item: MeshItem) -> Path:
    path = out / split / item.synset / item.model_id
    if not path.resolve().is_relative_to(out.resolve()):
        raise ValueError(f"model id {item.model_id!r} would leave the output folder")
    return path


class RemoteError(RuntimeError):
    """A failure reported by a build that ran elsewhere (a Ray actor); its text is the reason."""


def failure_reason(exc: BaseException) -> str:
    known = (meshprep.MeshError, RenderError, composite.EmptyView, RemoteError)
    return str(exc) if isinstance(exc, known) else f"{type(exc).__name__}: {exc}"


@dataclass
class Built:
    """An instance written into its partial folder, ready to be installed by the driver."""

    partial: str
    record: dict
    timings: dict


def portable_mesh_path(path: Path, partial: Path, item: MeshItem) -> str:
    """The mesh path as stored: relative to OUT for meshes the dataset carries, else the
    input file (absolute; a converted PLY/GLB/OFF/STL names its original)."""
    try:
        return f"sources/{item.key}/{path.relative_to(partial / 'source')}"
    except ValueError:
        return str(Path(item.path).resolve())


def build_instance(out: Path, config: dict, item: MeshItem, split: str, background, worker: WorkerProcess,
                   warn=lambda message: None) -> Built:
    """Render one instance and write all its files into ``OUT/.partial/<synset>_<id>/``.

    Runs wherever the executor puts it (a thread here, a Ray actor on another
    node): it never touches the manifest or the final folders.
    """
    out = Path(out)
    partial = out / ".partial" / f"{item.synset}_{item.model_id}"
    shutil.rmtree(partial, ignore_errors=True)
    raw, inst, source = partial / "raw", partial / "instance", partial / "source"
    for d in (raw, inst):
        d.mkdir(parents=True)
    t0 = time.perf_counter()
    mesh = meshprep.prepare(item, partial, source if item.procedural is not None else None)
    job, meta, backgrounds = plan.build_job(item, mesh, config, str(raw), background)
    for warning in mesh.warnings:
        warn(f"warning: {item.key}: {warning}")
    for view_meta in meta:
        for warning in view_meta.get("background_warnings", ()):
            warn(f"warning: {item.key}: background skipped: {warning}")
    job_path = partial / "job.json"
    job_path.write_text(json.dumps(job, indent=1))
    t1 = time.perf_counter()
    timings = worker.run(job_path, float(config["timeout"]))
    t2 = time.perf_counter()
    for view, view_meta, bg in zip(job["views"], meta, backgrounds):
        composite.write_view(raw, inst, job, view, view_meta, bg, half=bool(config.get("half")),
                             all_layers=int(config["layers"]) > 1)
    shutil.rmtree(raw)
    t3 = time.perf_counter()
    records = {f"{split}/{item.key}/{p.name}": mf.sync_and_hash(p) for p in sorted(inst.iterdir())}
    if source.exists():
        records.update({f"sources/{item.key}/{p.name}": mf.sync_and_hash(p) for p in sorted(source.iterdir())})
        mf.sync_dir(source)
    mf.sync_dir(inst)
    stored_job = dict(job, raw_dir=None)
    stored_job["mesh"] = dict(job["mesh"], path=portable_mesh_path(Path(job["mesh"]["path"]), partial, item))
    (partial / "job.stored.json").write_text(json.dumps(stored_job, indent=1, sort_keys=True))
    records[f"jobs/{item.key}.json"] = mf.sync_and_hash(partial / "job.stored.json")
    record = {"split": split, "category": item.category, "synset": item.synset,
              "model_id": item.model_id, "views": len(job["views"]),
              "source": str(Path(item.path).resolve()) if item.path else {"procedural": list(item.procedural)},
              "nocs": job["nocs"], "faces": mesh.faces, "files": records}
    if mesh.warnings:
        record["warnings"] = list(mesh.warnings)
    timings.update({"prepare": t1 - t0, "worker": t2 - t1, "write": t3 - t2,
                    "finalize": time.perf_counter() - t3})
    return Built(str(partial), record, timings)


class Generator:
    def __init__(self, out: Path, config: dict, items: list[MeshItem], split_of: dict[str, str],
                 background=None, progress: bool = True):
        self.out = Path(out)
        self.config = config
        self.items = items
        self.split_of = split_of
        self.background = background
        self.progress = progress
        self.lock = threading.Lock()
        self.summary = Summary()
        self.done: set[str] | None = None  # keys already in the manifest, set by prepare_out

    # ------------------------------------------------------------------ setup

    def lock_out(self) -> None:
        """Hold OUT/.lock for the run; a second run on the same OUT is refused.

        flock is released by the kernel when the holder dies, so a crashed run
        never leaves a stale lock behind.
        """
        self.lock_file = open(self.out / ".lock", "a+")
        try:
            fcntl.flock(self.lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.lock_file.seek(0)
            holder = self.lock_file.read().strip() or "another process"
            self.lock_file.close()
            raise DatasetBusy(f"{self.out} is being written by {holder}; wait for it to finish "
                              "or use another OUT folder") from None
        self.lock_file.seek(0)
        self.lock_file.truncate()
        self.lock_file.write(f"pid {os.getpid()} on {platform.node()}\n")
        self.lock_file.flush()

    def prepare_out(self) -> set[str]:
        """Create and lock OUT, check dataset.json, rewrite the manifest with one line per
        finished instance, clear everything unlisted; return the finished keys."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.lock_out()
        check_or_write_dataset(self.out, self.config)
        manifest = self.out / "manifest.jsonl"
        manifest.touch()
        mf.repair(manifest)
        mf.repair(self.out / "failures.jsonl")
        records: dict[str, dict] = {}
        for record in mf.read_lines(manifest):
            folder = self.out / record["split"] / record["synset"] / record["model_id"]
            key = f"{record['synset']}/{record['model_id']}"
            if folder.is_dir() and self.split_of.get(key, record["split"]) == record["split"]:
                records[key] = record
        lines = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records.values())
        if lines.encode() != manifest.read_bytes():
            mf.write_atomic(manifest, lines)
        shutil.rmtree(self.out / ".partial", ignore_errors=True)
        # folders moved into place by a run killed before their manifest line
        listed = {(r["split"], k) for k, r in records.items()}
        for split in SPLITS:
            for folder in (self.out / split).glob("*/*"):
                if (split, f"{folder.parent.name}/{folder.name}") not in listed:
                    shutil.rmtree(folder)
        for folder in (self.out / "sources").glob("*/*"):
            if f"{folder.parent.name}/{folder.name}" not in records:
                shutil.rmtree(folder)
        for path in (self.out / "jobs").glob("*/*.json"):
            if f"{path.parent.name}/{path.stem}" not in records:
                path.unlink()
        self.done = set(records)
        return self.done

    # ------------------------------------------------------------------ one instance

    def warn(self, message: str) -> None:
        with self.lock:
            tqdm.write(message, file=sys.stderr)

    def install(self, built: "Built") -> None:
        """Move a built instance into place and list it: the only writer of the manifest."""
        t0 = time.perf_counter()
        partial = Path(built.partial)
        record = built.record
        key = f"{record['synset']}/{record['model_id']}"
        source = partial / "source"
        final = self.out / record["split"] / record["synset"] / record["model_id"]
        if not final.resolve().is_relative_to(self.out.resolve()):
            raise ValueError(f"model id {record['model_id']!r} would leave the output folder")
        with self.lock:
            if source.exists():
                dest = self.out / "sources" / key
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.rmtree(dest, ignore_errors=True)
                os.replace(source, dest)
            job_dest = self.out / "jobs" / f"{key}.json"
            job_dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(partial / "job.stored.json", job_dest)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():
                shutil.rmtree(final)
            os.replace(partial / "instance", final)
            mf.sync_dir(final.parent)
            mf.append_line(self.out / "manifest.jsonl", record)
        shutil.rmtree(partial, ignore_errors=True)
        built.timings["finalize"] = built.timings.get("finalize", 0.0) + time.perf_counter() - t0

    def fail(self, item: MeshItem, exc: BaseException) -> None:
        shutil.rmtree(self.out / ".partial" / f"{item.synset}_{item.model_id}", ignore_errors=True)
        if disk_full(self.out, exc):
            free = shutil.disk_usage(self.out).free / 2**20
            with self.lock:
                self.summary.stopped = (f"the disk holding {self.out} is full ({free:.0f} MB free) while "
                                        f"writing {item.key}; nothing half-written is listed. Free some "
                                        "space and run the same command again to finish the job")
            return
        reason = failure_reason(exc)
        record = {"synset": item.synset, "model_id": item.model_id, "category": item.category,
                  "source": str(Path(item.path).resolve()) if item.path else {"procedural": list(item.procedural)},
                  "reason": reason}
        with self.lock:
            self.summary.failed += 1
            self.summary.failures.append(record)
            try:
                mf.append_line(self.out / "failures.jsonl", record)
            except OSError as write_error:
                if disk_full(self.out, write_error):
                    self.summary.stopped = (f"the disk holding {self.out} is full; free some space and run "
                                            "the same command again")
                else:
                    raise

    # ------------------------------------------------------------------ run

    def background_for(self, item: MeshItem):
        return self.background.get(item.category) if isinstance(self.background, dict) else self.background

    def run(self, workers: int = 1, executor=None) -> Summary:
        """Build every unfinished instance with ``executor`` (default: a local pool of
        ``workers`` Blender processes) and install the results as they come."""
        from .executors import LocalExecutor

        start, cpu0 = time.perf_counter(), os.times()
        done = self.done if self.done is not None else self.prepare_out()
        (self.out / "failures.jsonl").unlink(missing_ok=True)  # failures of this run only; retried
        todo = [i for i in self.items if i.key not in done]
        if len({i.key for i in todo}) != len(todo):
            raise ValueError("an instance is listed twice")
        self.summary.skipped = len(self.items) - len(todo)
        views = int(self.config["views"])
        (self.out / ".logs").mkdir(exist_ok=True)
        bar = tqdm(total=len(todo), unit="inst", disable=not self.progress, dynamic_ncols=True,
                   desc="generate", file=sys.stderr)

        def on_result(item: MeshItem, built, exc) -> None:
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
                        mf.append_line(self.out / ".logs" / "timings.jsonl", {"key": item.key, **built.timings})
                    except OSError:
                        pass  # a log line is not worth failing a finished instance for
            with self.lock:
                elapsed = time.perf_counter() - start
                bar.set_postfix(views_s=f"{self.summary.views / max(elapsed, 1e-9):.2f}",
                                failed=self.summary.failed)
                bar.update(1)

        stop = lambda: bool(self.summary.stopped)  # noqa: E731
        try:
            if executor is None or executor.name == "local":
                executor = executor or LocalExecutor(workers, int(self.config.get("threads", 0)),
                                                     self.config.get("memory_limit_mb"), self.out / ".logs")
                executor.run(lambda item, worker: build_instance(
                    self.out, self.config, item, self.split_of[item.key], self.background_for(item), worker,
                    self.warn), todo, on_result, stop)
            else:
                args = {"out": str(self.out), "config": self.config, "background": self.config["background"]
                        if self.background is not None else None,
                        "split_of": {i.key: self.split_of[i.key] for i in todo}}
                executor.run(args, todo, on_result, stop)
        finally:
            bar.close()
        shutil.rmtree(self.out / ".partial", ignore_errors=True)
        try:
            self.write_splits_and_counts()
        except OSError as exc:
            if not disk_full(self.out, exc):
                raise
            self.summary.stopped = self.summary.stopped or (
                f"the disk holding {self.out} is full; free some space and run the same command again")
        self.summary.seconds = time.perf_counter() - start
        self.log_run(cpu0)
        return self.summary

    def log_run(self, cpu0: os.times_result) -> None:
        """One line per run in ``.logs/runs.jsonl``: how it went (workers, threads, pinning,
        wall and this driver's own CPU seconds, not its workers'), for benchmarks and post-mortems."""
        cpu1 = os.times()
        line = {"finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "made": self.summary.made,
                "failed": self.summary.failed, "views": self.summary.views, "wall_s": self.summary.seconds,
                "driver_cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
                **{k: self.config.get(k) for k in ("workers", "threads", "pin", "pin_cores", "executor", "device",
                                                  "engine")}}
        try:
            mf.append_line(self.out / ".logs" / "runs.jsonl", line)
        except OSError:
            pass  # a log line is not worth failing a run for

    def write_splits_and_counts(self) -> None:
        """Sort the manifest by key (the same bytes whatever the order instances finished in,
        and for merged shards), then write the splits and dataset.json's counts."""
        records = sorted(mf.read_lines(self.out / "manifest.jsonl"), key=lambda r: (r["synset"], r["model_id"]))
        lines = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)
        if lines.encode() != (self.out / "manifest.jsonl").read_bytes():
            mf.write_atomic(self.out / "manifest.jsonl", lines)
        (self.out / "splits").mkdir(exist_ok=True)
        per_split = {s: sorted(f"{r['synset']}/{r['model_id']}" for r in records if r["split"] == s)
                     for s in SPLITS}
        for split, keys in per_split.items():
            mf.write_atomic(self.out / "splits" / f"{split}.txt", "".join(k + "\n" for k in keys))
        counts = {"instances": len(records), "views": sum(r["views"] for r in records),
                  "per_split": {s: len(k) for s, k in per_split.items()},
                  "per_category": {}}
        for r in records:
            counts["per_category"][r["category"]] = counts["per_category"].get(r["category"], 0) + 1
        record = dataset_record(self.config, counts)
        mf.write_atomic(self.out / "dataset.json", json.dumps(record, indent=1, sort_keys=True) + "\n")
