"""The dataset's own record is checked: verify plans every instance again from dataset.json's
config and seed and compares the jobs, the Camera.json files and the view counts with it,
and names a dataset whose last run did not make everything it planned.

Each tamper here is consistent: the files and the manifest's hashes are edited together,
so only the cross-checks of ``verify/record.py`` and ``verify/structure.py`` can catch it.
Each asserts the exit code, the FAIL line naming the file, no traceback, and that verify
changed nothing."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import SMALL, run_cli
from shapenetcoco import cli
from test_json_inputs import tree_digest


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("record") / "ds"
    run_cli("generate", out, "--limit", "1", "--categories", "cars", "--views", "3", "--seed", "11", *SMALL,
            check=0)
    return out


def copy_of(dataset: Path, tmp_path: Path) -> tuple[Path, dict, Path]:
    out = tmp_path / "ds"
    shutil.copytree(dataset, out, symlinks=True)
    (record,) = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    return out, record, out / record["split"] / record["synset"] / record["model_id"]


def resign(out: Path, record: dict) -> None:
    """The manifest line of ``record`` rewritten with every listed file's hash as it is now."""
    for rel in list(record["files"]):
        path = out / rel
        if not path.exists():
            del record["files"][rel]
            continue
        data = path.read_bytes()
        record["files"][rel] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (out / "manifest.jsonl").write_text(json.dumps(record, sort_keys=True) + "\n")


def edit_json(path: Path, change) -> None:
    value = json.loads(path.read_text())
    change(value)
    path.write_text(json.dumps(value, indent=1, sort_keys=True) + "\n")


def verify(out: Path, *args: str):
    before = tree_digest(out)
    result = CliRunner().invoke(cli.main, ["verify", str(out), "--quick", "--no-progress", *args])
    assert "Traceback" not in result.output + result.stderr, result.output
    assert tree_digest(out) == before  # verify reads, never writes
    return result


def fails(out: Path, *needles: str) -> list[str]:
    result = verify(out)
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("FAIL record")]
    for needle in needles:
        assert any(needle in line for line in lines), (needle, result.output)
    assert result.output.strip().splitlines()[-1].startswith("FAILED: ")
    return lines


def test_the_untouched_dataset_passes(recorded, tmp_path):
    out, _, _ = copy_of(recorded, tmp_path)
    result = verify(out)
    assert result.exit_code == 0 and not any(line.startswith("FAIL") for line in result.output.splitlines()), \
        result.output


@pytest.mark.parametrize("field, value, says", [("samples", 64, "samples 4 (config gives 64)"),
                                                ("max_bounces", 9, "max_bounces"),
                                                ("width", 97, "width 96 (config gives 97)")])
def test_a_changed_config_fails_against_the_jobs(recorded, tmp_path, field, value, says):
    out, _, _ = copy_of(recorded, tmp_path)
    edit_json(out / "dataset.json", lambda d: d["config"].__setitem__(field, value))
    fails(out, "render settings differ from dataset.json's config", says)


def test_a_changed_seed_fails_against_every_camera(recorded, tmp_path):
    out, record, _ = copy_of(recorded, tmp_path)

    def reseed(d):
        d["seed"] = d["config"]["seed"] = 12
    edit_json(out / "dataset.json", reseed)
    lines = fails(out, "world_to_camera differs from what dataset.json's config and seed give")
    assert sum("Camera.json" in line for line in lines) >= 3


def test_an_instance_cut_from_three_views_to_two_fails(recorded, tmp_path):
    out, record, folder = copy_of(recorded, tmp_path)
    for path in folder.glob("frame_00000002_*"):
        path.unlink()
    record["views"] = 2
    resign(out, record)
    fails(out, "view counts disagree (dataset.json config.views 3, the manifest line 2, the job 3)")


def test_an_instance_cut_with_its_job_and_config_left_fails_on_the_counts(recorded, tmp_path):
    """Views cut in the files, the manifest and the job alike: dataset.json still says 3."""
    out, record, folder = copy_of(recorded, tmp_path)
    for path in folder.glob("frame_00000002_*"):
        path.unlink()
    record["views"] = 2
    job = out / "jobs" / record["synset"] / f"{record['model_id']}.json"
    edit_json(job, lambda j: j.__setitem__("views", j["views"][:2]))
    resign(out, record)
    lines = fails(out, "view counts disagree (dataset.json config.views 3, the manifest line 2, the job 2)")
    assert any("counts.views" in line for line in verify(out).output.splitlines()) or lines


@pytest.mark.parametrize("what", ["job", "camera"])
def test_a_changed_camera_record_fails(recorded, tmp_path, what):
    out, record, folder = copy_of(recorded, tmp_path)
    if what == "job":  # the job's camera moved: the files were not rendered from it
        job = out / "jobs" / record["synset"] / f"{record['model_id']}.json"
        edit_json(job, lambda j: j["views"][1]["world_to_camera"][0].__setitem__(3, j["views"][1]["world_to_camera"]
                                                                               [0][3] + 0.01))
        resign(out, record)
        fails(out, "view 1: world_to_camera differs")
    else:  # Camera.json says another azimuth than the one rendered
        edit_json(folder / "frame_00000001_Camera.json", lambda c: c.__setitem__("azimuth", c["azimuth"] + 5.0))
        resign(out, record)
        fails(out, "frame_00000001_Camera.json", "azimuth differs")


def test_changed_counts_fail(recorded, tmp_path):
    out, _, _ = copy_of(recorded, tmp_path)
    edit_json(out / "dataset.json", lambda d: d["counts"].__setitem__("views", 4))
    fails(out, "counts.views is 4 but the manifest lists 3")


# ---------------------------------------------------------------- a run that did not finish


def bad_meshes(root: Path) -> Path:
    root.mkdir()
    (root / "a.obj").write_text("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n")
    (root / "b.off").write_text("OFF\n3 5 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return root


def test_a_run_whose_instances_failed_is_named_incomplete(tmp_path):
    """0 of 2 planned instances made: dataset.json says so, verify says NOTE (FAIL with --strict)."""
    out = tmp_path / "out"
    result = CliRunner().invoke(cli.main, ["generate", str(out), "--meshes", str(bad_meshes(tmp_path / "m")),
                                           "--category", "thing", "--variant", "plain", "--views", "1",
                                           "--no-progress"])
    assert result.exit_code == 1
    completion = json.loads((out / "dataset.json").read_text())["completion"]
    assert completion == {"planned": 2, "made": 0, "failed": 2, "state": "incomplete",
                          "reason": "2 failed (failures.jsonl)"}
    lenient = verify(out)
    assert lenient.exit_code == 0 and "NOTE complete: dataset.json: incomplete: the last run made 0 of 2" in \
        lenient.output
    strict = verify(out, "--strict")
    assert strict.exit_code == 1 and "FAIL complete: dataset.json: incomplete" in strict.output


def test_a_run_killed_after_preparing_out_is_named_unfinished(tmp_path):
    """What a run killed before its end leaves: dataset.json in state running."""
    from shapenetcoco.pipeline.driver import Generator
    from shapenetcoco.pipeline.settings import RenderSettings
    from shapenetcoco.pipeline.defaults import load_preset
    from shapenetcoco.sources.items import MeshItem

    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    settings = RenderSettings.from_preset(load_preset("plain"), views=1, width=32, height=24)
    items = [MeshItem("thing", "m", "thing", str(tmp_path / "m.obj"))]
    generator = Generator(tmp_path / "out", settings, items, {"thing/m": "train"}, progress=False)
    generator.prepare_out()
    generator.lock_file.close()  # the process ends here, as a SIGKILL would end it
    completion = json.loads((tmp_path / "out" / "dataset.json").read_text())["completion"]
    assert completion["state"] == "running" and completion["planned"] == 1
    result = verify(tmp_path / "out")
    assert "incomplete: the last run did not finish" in result.output
    assert verify(tmp_path / "out", "--strict").exit_code == 1


def test_a_finished_run_records_finished(recorded):
    completion = json.loads((recorded / "dataset.json").read_text())["completion"]
    assert completion == {"planned": 1, "made": 1, "failed": 0, "state": "finished"}
    assert np.isfinite(completion["made"])


@pytest.mark.parametrize("where", ["report.json", "train/report.json"])
def test_the_json_report_is_never_written_inside_the_dataset(recorded, tmp_path, where):
    out, _, _ = copy_of(recorded, tmp_path)
    before = tree_digest(out)
    result = CliRunner().invoke(cli.main, ["verify", str(out), "--quick", "--no-progress", "--json", str(out / where)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "--json" in result.stderr and "lies inside the dataset" in result.stderr, result.stderr
    assert tree_digest(out) == before


def test_a_run_refused_before_it_builds_leaves_out_as_it_was(tmp_path):
    """An executor that cannot start (here: one that refuses like an unreachable --ray-address)
    leaves dataset.json's completion and the failures of the run before as they were."""
    from shapenetcoco.errors import ArgError
    from shapenetcoco.pipeline.driver import Generator
    from shapenetcoco.pipeline.settings import RenderSettings, RunSettings
    from shapenetcoco.sources.items import MeshItem

    out = tmp_path / "out"
    CliRunner().invoke(cli.main, ["generate", str(out), "--meshes", str(bad_meshes(tmp_path / "m")), "--category",
                                  "thing", "--variant", "plain", "--views", "1", "--no-progress"])
    before = tree_digest(out)

    class Refusing:
        def run(self, spec, items, on_result, stop, warn):
            raise ArgError("--ray-address", "cannot join the cluster")

    settings = RenderSettings.from_record(json.loads((out / "dataset.json").read_text())["config"])
    items = [MeshItem("thing", "thing", "a", str(tmp_path / "m" / "a.obj")),
             MeshItem("thing", "thing", "b", str(tmp_path / "m" / "b.off"))]
    generator = Generator(out, settings, items, {"thing/a": "train", "thing/b": "train"}, progress=False)
    with pytest.raises(ArgError):
        generator.run(Refusing(), RunSettings(out=out))
    after = tree_digest(out)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed <= {".lock", ".logs", ".logs/runs.jsonl"}, changed  # the lock's pid line, the run log
    assert json.loads((out / "dataset.json").read_text())["completion"]["state"] == "incomplete"
    assert not (out / ".partial").exists() and generator.lock_file is None
