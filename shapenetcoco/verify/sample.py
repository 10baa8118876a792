"""What one verify run covers: ``--sample N|FRACTION --seed S`` (a seeded subset of the
instances checked in full), ``--unsampled hashes|skip`` (what the others get),
``--background-pixels N|all`` and ``--workers auto|N``.

The sample is drawn from the manifest's instance keys, sorted, with
``numpy.random.default_rng(seed)``: the same dataset, ``--sample`` and ``--seed`` give the same
instances on every machine, and a CI job can walk through a dataset run by run with
``--seed $RUN_NUMBER``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

HASHES, SKIP = "hashes", "skip"  # --unsampled: structure, hashes and record; or left out
WORKER_MEMORY_MB = 600  # a worker checking a 640x480 instance of 20 views in full peaks near 300 MB


class SampleError(ValueError):
    """A --sample, --background-pixels or --workers value that is not one."""


def parse_sample(text: str | None) -> int | float | None:
    """``--sample``: a count of instances (``10``), a fraction (``0.05``, ``5%``), or None (all)."""
    if text is None:
        return None
    value = text.strip()
    try:
        if value.endswith("%"):
            fraction = float(value[:-1]) / 100.0
        elif any(c in value for c in ".eE"):
            fraction = float(value)
        else:
            fraction, count = None, int(value)
    except ValueError:
        raise SampleError(f"must be a count (10), a fraction (0.05) or a percentage (5%), got {text!r}") from None
    if fraction is None:
        if count < 1:
            raise SampleError(f"must be a count >= 1 or a fraction in (0, 1], got {text!r}")
        return count
    if not (0 < fraction <= 1) or not math.isfinite(fraction):
        raise SampleError(f"a fraction must lie in (0, 1], got {text!r}")
    return fraction


def parse_pixels(text: str | None) -> int | None:
    """``--background-pixels``: a count >= 1, or ``all`` (None: every pixel)."""
    if text is None or text.strip().lower() == "all":
        return None
    try:
        n = int(text)
    except ValueError:
        raise SampleError(f"must be a pixel count or all, got {text!r}") from None
    if n < 1:
        raise SampleError(f"must be a pixel count >= 1 or all, got {text!r}")
    return n


def parse_workers(text: str | int | None) -> int | None:
    """``--workers``: a count from 1 to 256, or ``auto`` (None)."""
    if text is None or str(text).strip().lower() == "auto":
        return None
    try:
        workers = int(text)
    except ValueError:
        raise SampleError(f"must be a number or auto, got {text!r}") from None
    if not 1 <= workers <= 256:
        raise SampleError(f"must be between 1 and 256, got {workers}")
    return workers


def auto_workers(tasks: int) -> int:
    """``--workers auto``: one process per usable core, at most one per instance and per
    :data:`WORKER_MEMORY_MB` of available memory."""
    from ..pipeline.executors import free_memory_mb, usable_cores

    memory = free_memory_mb()
    by_memory = int(memory // WORKER_MEMORY_MB) if memory else usable_cores()
    return max(1, min(usable_cores(), tasks, by_memory))


@dataclass
class Sample:
    """The instances of a run checked in full (``chosen``) and what the others get."""

    size: int | float | None = None   # as given: a count, a fraction, or None (every instance)
    seed: int = 0
    unsampled: str = HASHES
    total: int = 0
    chosen: set = field(default_factory=set)

    @property
    def active(self) -> bool:
        return self.size is not None and len(self.chosen) < self.total

    def given(self) -> str:
        return f"--sample {self.size:g} --seed {self.seed}" if isinstance(self.size, float) else \
            f"--sample {self.size} --seed {self.seed}"

    def to_json(self) -> dict | None:
        if self.size is None:
            return None
        return {"sample": self.size, "seed": self.seed, "unsampled": self.unsampled, "instances": self.total,
                "checked_in_full": len(self.chosen), "chosen": sorted(self.chosen)}


def choose(keys: list[str], size: int | float | None, seed: int, unsampled: str = HASHES) -> Sample:
    """The seeded sample of ``keys`` (instance keys): ``size`` of them (a fraction: that share,
    rounded up, at least one)."""
    keys = sorted(set(keys))
    sample = Sample(size, seed, unsampled, len(keys))
    if size is None:
        sample.chosen = set(keys)
        return sample
    n = min(len(keys), size if isinstance(size, int) else max(1, math.ceil(size * len(keys) - 1e-9)))
    rng = np.random.default_rng(int(seed))
    sample.chosen = {keys[i] for i in rng.choice(len(keys), size=n, replace=False)} if keys else set()
    return sample
