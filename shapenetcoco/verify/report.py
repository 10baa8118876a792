"""Verify's results: the tolerances of its checks, problems, notes, skipped checks and the report.

- a **problem** fails the run (exit 1);
- a **note** is something verify saw and reports that does not make the data wrong
  (a file another tool left beside ours); it fails only with ``--strict``;
- a **skip** names a check that did not run and why (the mesh or the photo source is
  not at hand, ``--quick``); it fails only with ``--strict``.

Per instance, skips live in ``InstanceResult.stats["skipped"]`` (``[{"check", "reason"}]``)
so that check functions handed only the stats dict can record them (:func:`record_skip`),
and the ``--json`` report carries them with the instance's figures.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

SKIPPED = "skipped"  # the stats key of an instance's skipped checks


@dataclass(frozen=True)
class Tolerances:
    """Limits of the checks (docs/accuracy.md, "Verify tolerances": each comes from measurements on clean data)."""

    nocs_range: float = 1e-4          # NOCS outside [0, 1] by more than this fails
    png_levels: int = 1               # 8-bit PNG vs round(255 * EXR), in levels
    reprojection_px_p99: float = 0.25  # NOCS point projected back onto its own pixel
    reprojection_px_max: float = 1.0
    depth_rel_p99: float = 1e-3       # |z - depth| / diagonal
    depth_order: float = 1e-3         # depth_01 may lie this far (diagonals) in front of depth_00 (grazing hits)
    cross_view_fraction: float = 0.15  # points another view should see but does not agree with
    cross_view_depth: float = 0.01    # ... by more than this fraction of the diagonal
    cross_view_smooth: float = 0.05   # judged only where the 5x5 depth range is below this (diagonals)
    dlt_rms_px: float = 0.5           # DLT reprojection RMS
    dlt_min_points: int = 12          # fewer first-hit points in a view: the DLT is not judged
    dlt_planarity: float = 1e-2       # smallest / largest singular value of the centred points below
    #                                   this: (nearly) coplanar, the camera is not determined, not judged
    chamfer_to_mesh_x100: float = 0.01  # one-way Chamfer x100: the union's points to the mesh surface
    background_levels: int = 2        # Color_00 vs the recorded background, in 8-bit levels
    background_fraction: float = 0.001  # ... of the pixels no geometry can reach
    background_halo_px: int = 3       # reach of Color_00 beyond the mask: the filter footprint (1) + denoiser (2)
    background_denoise_px: int = 2    # reach of Color_00 beyond the pixels a mesh edge's footprint touches
    background_gross_fraction: float = 0.25  # without the mesh: the fraction no thin geometry explains


@dataclass
class Problem:
    path: str       # file or folder, relative to OUT
    check: str      # structure | content | camera | geometry
    message: str


@dataclass
class Note:
    """Seen and reported, not a failure (unless ``--strict``)."""

    path: str       # file or folder, relative to OUT
    check: str
    message: str


@dataclass(frozen=True)
class Skip:
    """A check that did not run: ``check`` names it for people, ``reason`` says why."""

    check: str      # e.g. "Chamfer to the mesh", "geometry"
    reason: str     # e.g. "mesh not found: pass --meshes DIR", "--quick"


def record_skip(stats: dict, check: str, reason: str) -> None:
    """Record in an instance's ``stats`` that ``check`` did not run (once per check and reason)."""
    entry = {"check": check, "reason": reason}
    skipped = stats.setdefault(SKIPPED, [])
    if entry not in skipped:
        skipped.append(entry)


@dataclass
class InstanceResult:
    key: str
    problems: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    hashed: dict = field(default_factory=dict)  # files.Hasher.as_dict(): files, bytes, seconds

    def skip(self, check: str, reason: str) -> None:
        """``check`` did not run on this instance, because ``reason``."""
        record_skip(self.stats, check, reason)

    def note(self, path, check: str, message: str) -> None:
        self.notes.append(Note(str(path), check, message))

    @property
    def skipped(self) -> list[Skip]:
        return [Skip(s["check"], s["reason"]) for s in self.stats.get(SKIPPED, ())]

    def passed(self, strict: bool = False) -> bool:
        return not self.problems and not (strict and (self.notes or self.skipped))


class Report:
    def __init__(self, strict: bool = False):
        self.problems: list[Problem] = []
        self.notes: list[Note] = []
        self.skips: list[Skip] = []  # checks not run on the whole dataset (e.g. geometry with --quick)
        self.instances: list[InstanceResult] = []
        self.in_progress: str | None = None
        self.strict = strict
        self.sample = None  # sample.Sample: the instances checked in full
        self.background_pixels: int | None = None  # seeded pixels of a panorama background per view
        self.workers = 1
        self.seconds = 0.0

    def add(self, path, check, message):
        self.problems.append(Problem(str(path), check, message))

    def note(self, path, check, message):
        self.notes.append(Note(str(path), check, message))

    def skip(self, check, reason):
        if Skip(check, reason) not in self.skips:
            self.skips.append(Skip(check, reason))

    @property
    def ok(self) -> bool:
        """No problem (and, with ``strict``, no note and no skipped check)."""
        if self.problems or any(r.problems for r in self.instances):
            return False
        return not (self.strict and (self.all_notes() or self.not_checked()))

    def all_problems(self) -> list[Problem]:
        return self.problems + [p for r in self.instances for p in r.problems]

    def all_notes(self) -> list[Note]:
        return self.notes + [n for r in self.instances for n in r.notes]

    def not_checked(self) -> list[tuple[Skip, int]]:
        """Every check that did not run, once per (check, reason), with how many instances
        it was skipped for (0: the whole dataset, e.g. ``--quick``)."""
        counts: dict[Skip, int] = {s: 0 for s in self.skips}
        for r in self.instances:
            for s in r.skipped:
                counts[s] = counts.get(s, 0) + 1
        return list(counts.items())

    def not_checked_text(self) -> list[str]:
        """``"Chamfer to the mesh for 3 instances (mesh not found: pass --meshes DIR)"``, one per skip."""
        lines = []
        for s, n in self.not_checked():
            scope = "" if n == 0 else f" for {n} instance{'s' if n != 1 else ''}"
            lines.append(f"{s.check}{scope} ({s.reason})")
        return lines

    def hashes(self) -> dict:
        """Files, bytes and seconds (reading and hashing, summed over the processes) hashed by
        the instance checks, and bytes per second of one process."""
        files = sum(r.hashed.get("files", 0) for r in self.instances)
        size = sum(r.hashed.get("bytes", 0) for r in self.instances)
        seconds = sum(r.hashed.get("seconds", 0.0) for r in self.instances)
        return {"files": files, "bytes": size, "seconds": seconds,
                "bytes_per_second": size / seconds if seconds > 0 else None}

    def background_views(self) -> dict:
        """Views whose Color_00 was compared with a photo or panorama background on sampled
        pixels (``"sampled"``) and at every pixel (``"every_pixel"``)."""
        counts = {"sampled": 0, "every_pixel": 0}
        for r in self.instances:
            for k in counts:
                counts[k] += (r.stats.get("background") or {}).get(k, 0)
        return counts

    def coverage_text(self) -> list[str]:
        """What the checks covered where they do not cover everything: the seeded pixels of
        the background check, the hash throughput."""
        lines = []
        views = self.background_views()
        if views["sampled"]:
            full = f", every pixel of {views['every_pixel']}" if views["every_pixel"] else ""
            lines.append(f"Color_00 against the background at {self.background_pixels} seeded pixels in "
                         f"{views['sampled']} views{full} (--background-pixels all: every pixel)")
        h = self.hashes()
        if h["files"]:
            rate = f" at {h['bytes_per_second'] / 1e6:.0f} MB/s per process" if h["bytes_per_second"] else ""
            lines.append(f"hashed {h['files']} files, {h['bytes'] / 1e6:.1f} MB{rate}")
        return lines

    def to_json(self) -> dict:
        return {"ok": self.ok, "strict": self.strict, "in_progress": self.in_progress,
                "sample": self.sample.to_json() if self.sample is not None else None,
                "background_pixels": self.background_pixels, "background_views": self.background_views(),
                "hashes": self.hashes(), "workers": self.workers, "seconds": self.seconds,
                "problems": [asdict(p) for p in self.all_problems()],
                "notes": [asdict(n) for n in self.all_notes()],
                # "all": skipped for the whole dataset (--quick); else the instances it was skipped for
                "skipped": [{**asdict(s), "all": n == 0,
                             "instances": [r.key for r in self.instances if s in r.skipped]}
                            for s, n in self.not_checked()],
                "instances": {r.key: {"ok": r.passed(self.strict), **r.stats} for r in self.instances}}
