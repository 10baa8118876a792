"""Scale-out: shards that merge into exactly one run, the Ray executor against the local
pool, a Ray task killed mid-instance, and worker memory over many instances."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import ROOT, SMALL, instances, run_cli
from shapenetcoco.verify import verify

ARGS = ["--limit", "2", "--categories", "cars,chairs", "--views", "2", "--seed", "41", *SMALL]


@pytest.fixture(scope="module")
def single(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scale") / "single"
    run_cli("generate", out, *ARGS, check=0)
    return out


def same_dataset(a: Path, b: Path) -> None:
    for name in ("manifest.jsonl", "dataset.json", "splits/train.txt", "splits/val.txt", "splits/test.txt",
                 "README.md", "contact_sheet.png"):  # the dataset card too: a merge writes a single run's
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_two_driver_threads_per_worker_make_the_same_dataset(single, tmp_path):
    """SHAPENETCOCO_THREADS_PER_WORKER=2 (one thread prepares and composites while the other's
    instance renders; executors.WorkerPool lends the one worker) gives the same files."""
    out = tmp_path / "two_threads"
    env = {**os.environ, "SHAPENETCOCO_THREADS_PER_WORKER": "2"}
    run_cli("generate", out, *ARGS, "--workers", "1", check=0, env=env)
    same_dataset(out, single)
    assert len(list((out / ".logs").glob("worker*.log"))) == 1  # both threads shared the one worker


def test_shards_merge_into_one_run(single, tmp_path):
    shards = [tmp_path / f"shard{i}" for i in range(3)]
    sizes = []
    for i, shard in enumerate(shards):
        run_cli("generate", shard, *ARGS, "--shard", f"{i}/3", check=0)
        sizes.append(len(instances(shard)))
    assert sum(sizes) == 4 and max(sizes) < 4
    merged = tmp_path / "merged"
    run_cli("merge", merged, *shards, check=0)
    same_dataset(merged, single)
    assert verify(merged, progress=False).ok
    again = run_cli("merge", merged, *shards)
    assert again.returncode == 2 and "not empty" in again.stderr
    clash = run_cli("merge", tmp_path / "clash", shards[0], shards[0])
    assert clash.returncode == 2 and "two shards" in clash.stderr


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray", reason="Ray is not installed (the test extra has it on Python 3.11)")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def ray_generate(out: Path, extra=()):
    """generate --executor ray inside this process (it joins the fixture's local cluster)."""
    from click.testing import CliRunner

    from shapenetcoco.cli import main

    return CliRunner().invoke(main, ["generate", str(out), *ARGS, "--executor", "ray", "--workers", "2",
                                     "--threads", "1", *extra])


def test_ray_executor_matches_local(single, tmp_path, ray_cluster):
    out = tmp_path / "ray"
    result = ray_generate(out)
    assert result.exit_code == 0, result.output
    same_dataset(out, single)
    if len(os.sched_getaffinity(0)) >= 2:  # each actor's one-thread worker claimed a core of its own
        pinned = [r["cpus"] for r in worker_runs(out).values()]
        assert len(pinned) == 2 and all(len(c) == 1 for c in pinned) and pinned[0] != pinned[1], pinned


def test_ray_device_auto_without_gpus_renders_on_cpus(single, tmp_path, ray_cluster):
    """--device auto asks Ray for GPU actors only where the cluster has GPUs: on this GPU-less
    cluster the actors render on their CPUs (an actor waiting for a GPU would hang the run)."""
    if ray_cluster.cluster_resources().get("GPU"):
        pytest.skip("this Ray cluster has GPUs: the GPU-less behaviour is not what it shows")
    out = tmp_path / "ray_auto"
    result = ray_generate(out, ["--device", "auto"])
    assert result.exit_code == 0, result.output
    timings = [json.loads(line) for line in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    assert {t["device"] for t in timings} == {"cpu"}
    assert (out / "manifest.jsonl").read_bytes() != b"" and len(instances(out)) == len(instances(single))


def test_ray_task_killed_mid_instance_is_retried(single, tmp_path, ray_cluster):
    out = tmp_path / "ray_killed"
    killed = []

    def ancestors(pid: int) -> list[int]:
        chain = []
        while pid > 1 and len(chain) < 64:
            try:
                pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                break
            chain.append(pid)
        return chain

    def killer():  # SIGKILL the first Ray actor process that starts a Blender worker
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            for entry in os.listdir("/proc"):
                if not entry.isdigit():
                    continue
                try:
                    cmd = Path(f"/proc/{entry}/cmdline").read_bytes()
                    stat = Path(f"/proc/{entry}/stat").read_text()
                except OSError:
                    continue
                if b"blender_scripts/worker.py" in cmd:
                    parent = int(stat.rsplit(")", 1)[1].split()[1])
                    # only an actor of this test's own Ray (raylet and actors descend from this
                    # process), never a process of some other run on the machine
                    if parent != os.getpid() and os.getpid() in ancestors(parent):
                        time.sleep(0.3)
                        try:
                            os.kill(parent, signal.SIGKILL)  # the actor dies with its task
                            killed.append(parent)
                        except ProcessLookupError:
                            continue
                        return
            time.sleep(0.02)

    thread = threading.Thread(target=killer)
    thread.start()
    result = ray_generate(out)
    thread.join()
    assert killed, "no Ray actor was killed"
    assert result.exit_code == 0, result.output
    same_dataset(out, single)
    assert verify(out, progress=False).ok


@pytest.mark.blender
def test_worker_memory_is_flat_over_many_instances(tmp_path):
    """One Blender worker renders 50 small instances in a row; its resident memory after the
    10th and the 50th instance differ by less than 60 MB (README, "Scale")."""
    out = tmp_path / "many"
    run_cli("generate", out, "--limit", "17", "--views", "1", "--seed", "3", "--workers", "1", *SMALL, check=0)
    rss = [json.loads(l)["rss_mb"] for l in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    assert len(rss) == 51
    growth = max(rss[10:]) - rss[10]
    assert growth < 60, rss


@pytest.mark.blender
def test_eevee_rgb_with_cycles_maps(tmp_path):
    """--engine eevee renders the RGB (recorded in dataset.json); the maps still come from
    Cycles' peeling, and the dataset verifies (Color_00 equals the background away from the object)."""
    out = tmp_path / "eevee"
    run_cli("generate", out, "--limit", "1", "--categories", "cars", "--views", "1", "--engine", "eevee",
            "--seed", "2", *SMALL, check=0)
    assert json.loads((out / "dataset.json").read_text())["config"]["engine"] == "eevee"
    report = verify(out, progress=False)
    assert report.ok, [f"{p.path}: {p.message}" for p in report.all_problems()]


def worker_runs(out: Path) -> dict[int, dict]:
    """Per Blender worker pid: the cores it ran on, its CPU and wall seconds, over the timings log."""
    runs: dict[int, dict] = {}
    for line in (out / ".logs" / "timings.jsonl").read_text().splitlines():
        t = json.loads(line)
        run = runs.setdefault(t["pid"], {"cpus": set(), "cpu_s": 0.0, "wall_s": 0.0})
        run["cpus"].update(t["cpus"])
        run["cpu_s"] += t["cpu_s"]
        run["wall_s"] += t["total"]
    return runs


@pytest.mark.blender
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs two cores")
def test_auto_workers_are_pinned_to_cores_of_their_own(tmp_path):
    """--workers auto on this machine starts one one-thread worker per core (at most one per
    instance), each pinned to a core no other worker has; a pinned worker's Blender keeps no
    idle pool threads spinning on other cores, so its CPU time stays within its wall time.
    With --no-pin every worker may run on every core."""
    cores = sorted(os.sched_getaffinity(0))
    out = tmp_path / "pinned"
    env = own_locks(tmp_path)
    run_cli("generate", out, "--limit", "2", "--categories", "cars", "--views", "2", "--seed", "4", *SMALL,
            check=0, env=env)
    runs = worker_runs(out)
    assert len(runs) == 2, runs
    pinned = [r["cpus"] for r in runs.values()]
    assert all(len(c) == 1 for c in pinned) and pinned[0] != pinned[1], pinned
    assert set().union(*pinned) <= set(cores)
    for r in runs.values():
        assert r["cpu_s"] <= 1.1 * r["wall_s"] + 0.05, runs
    for line in (out / ".logs" / "timings.jsonl").read_text().splitlines():  # every render, in view order
        per_view = json.loads(line)["per_view"]
        assert {k: len(v) for k, v in per_view.items()} == {"rgb": 2, "peel": 2, "peel_last": 2}
        assert all(t > 0 for v in per_view.values() for t in v)

    loose = tmp_path / "loose"
    run_cli("generate", loose, "--limit", "2", "--categories", "cars", "--views", "2", "--seed", "4", *SMALL,
            "--no-pin", check=0, env=env)
    assert all(r["cpus"] == set(cores) for r in worker_runs(loose).values())
    same_dataset(out, loose)


def test_pin_counts_and_auto_workers(monkeypatch):
    from shapenetcoco.pipeline import executors

    monkeypatch.setattr(executors.os, "sched_getaffinity", lambda pid: {4, 5, 6, 7})
    assert executors.pin_count(4, 1) == 1 and executors.pin_count(2, 2) == 2 and executors.pin_count(1, 1) == 1
    assert executors.pin_count(1, 4) == 0  # the whole machine: nothing to confine
    assert executors.pin_count(3, 2) == 0  # 6 threads on 4 cores: let the kernel balance
    monkeypatch.setattr(executors, "free_memory_mb", lambda: 64_000.0)
    assert executors.auto_workers(100) == 4
    assert executors.auto_workers(3) == 3
    assert executors.auto_workers(0) == 1
    assert executors.auto_workers(100, gpus=[0, 1]) == 2
    assert executors.auto_workers(100, gpu_render=True) == 1  # one GPU: one worker with every core
    monkeypatch.setattr(executors, "free_memory_mb", lambda: 2_000.0)
    assert executors.auto_workers(100) == 1


def own_locks(tmp_path: Path) -> dict:
    """An environment whose TMPDIR (where workers claim cores) no other run on this machine shares."""
    locks = tmp_path / "locks"
    locks.mkdir(exist_ok=True)
    return dict(os.environ, TMPDIR=str(locks))


def hold_core(env: dict, core: int):
    """Claim ``core`` as another worker would (an flock on its lock file); returns the open file."""
    import fcntl
    import socket

    f = open(Path(env["TMPDIR"]) / f"shapenetcoco-{socket.gethostname()}-cpu-{core}.lock", "w")
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return f


@pytest.mark.blender
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs two cores")
def test_a_core_claimed_elsewhere_is_left_alone(tmp_path):
    """A core another worker holds (another run on this machine) is skipped: the run's one
    one-thread worker pins itself to a free core; with every core held it runs unpinned and
    says so in its log, and the dataset is the same."""
    cores = sorted(os.sched_getaffinity(0))
    env = own_locks(tmp_path)
    args = ["--limit", "1", "--categories", "cars", "--views", "2", "--seed", "6", "--workers", "1",
            "--threads", "1", *SMALL]
    first = hold_core(env, cores[0])
    try:
        run_cli("generate", tmp_path / "a", *args, check=0, env=env)
        (a,) = worker_runs(tmp_path / "a").values()
        assert a["cpus"] == {cores[1]}, a
        others = [hold_core(env, c) for c in cores[1:]]
        run_cli("generate", tmp_path / "b", *args, check=0, env=env)
        (b,) = worker_runs(tmp_path / "b").values()
        assert b["cpus"] == set(cores), b
        assert "running unpinned" in (tmp_path / "b" / ".logs" / "worker0.log").read_text()
        for f in others:
            f.close()
    finally:
        first.close()
    same_dataset(tmp_path / "a", tmp_path / "b")


def cycles_gpu_kinds() -> dict:
    probe = subprocess.run([sys.executable, str(ROOT / "blender_scripts" / "devices.py")], capture_output=True,
                           text=True, timeout=120)
    return {k: v for k, v in json.loads(probe.stdout.strip().splitlines()[-1]).items() if v}


def test_devices_on_a_cpu_only_machine(single, tmp_path):
    """--device cuda / optix where Cycles finds none: one line, exit 2, nothing written;
    --device auto falls back to the CPU (recorded per instance) and makes the same dataset."""
    if cycles_gpu_kinds().get("CUDA") or cycles_gpu_kinds().get("OPTIX"):
        pytest.skip("this machine has a GPU: the CPU-only behaviour is not what it shows")
    for device in ("cuda", "optix"):
        result = run_cli("generate", tmp_path / device, *ARGS, "--device", device)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1, result.stderr
        assert f"no {device.upper()} device found" in lines[0] and "--device" in lines[0]
        assert not (tmp_path / device).exists()
    out = tmp_path / "auto"
    run_cli("generate", out, *ARGS, "--device", "auto", check=0)
    timings = [json.loads(line) for line in (out / ".logs" / "timings.jsonl").read_text().splitlines()]
    assert {t["device"] for t in timings} == {"cpu"} and len(timings) == 4
    from shapenetcoco.pipeline.executors import auto_workers

    assert len({t["pid"] for t in timings}) == auto_workers(4)  # auto: a worker per core, at most per instance

    def data_files(folder: Path) -> dict:  # job files record the device asked for; the data must not differ
        return {r["model_id"]: {k: v for k, v in r["files"].items() if not k.startswith("jobs/")}
                for r in instances(folder)}

    assert data_files(out) == data_files(single)
