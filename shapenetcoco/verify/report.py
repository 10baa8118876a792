"""Verify's results: the tolerances of its checks, problems and the report."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class Tolerances:
    """Limits of the checks (docs/accuracy.md, "Verify tolerances": each comes from measurements on clean data)."""

    nocs_range: float = 1e-4          # NOCS outside [0, 1] by more than this fails
    png_levels: int = 1               # 8-bit PNG vs round(255 * EXR), in levels
    reprojection_px_p99: float = 0.25  # NOCS point projected back onto its own pixel
    reprojection_px_max: float = 1.0
    depth_rel_p99: float = 1e-3       # |z - depth| / diagonal
    cross_view_fraction: float = 0.15  # points another view should see but does not agree with
    cross_view_depth: float = 0.01    # ... by more than this fraction of the diagonal
    cross_view_smooth: float = 0.05   # judged only where the 5x5 depth range is below this (diagonals)
    dlt_rms_px: float = 0.5           # DLT reprojection RMS
    chamfer_x100: float = 0.3         # union of the views' points vs the mesh surface


@dataclass
class Problem:
    path: str       # file or folder, relative to OUT
    check: str      # structure | content | camera | geometry
    message: str


@dataclass
class InstanceResult:
    key: str
    problems: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


class Report:
    def __init__(self):
        self.problems: list[Problem] = []
        self.instances: list[InstanceResult] = []
        self.in_progress: str | None = None

    def add(self, path, check, message):
        self.problems.append(Problem(str(path), check, message))

    @property
    def ok(self) -> bool:
        return not self.problems and not any(r.problems for r in self.instances)

    def all_problems(self) -> list[Problem]:
        return self.problems + [p for r in self.instances for p in r.problems]

    def to_json(self) -> dict:
        return {"ok": self.ok, "in_progress": self.in_progress,
                "problems": [asdict(p) for p in self.all_problems()],
                "instances": {r.key: {"ok": not r.problems, **r.stats} for r in self.instances}}
