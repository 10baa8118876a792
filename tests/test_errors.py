"""A user's mistake is one line and exit 2; anything else is a bug: a traceback, a line asking
for a report, and exit 1. Both in process (click's runner) and through the console entry
point in a subprocess. Pure Python, no Blender: the errors are raised before any render."""

from __future__ import annotations

import subprocess
import sys

from click.testing import CliRunner

from shapenetcoco import cli, commands, errors
from shapenetcoco.dataset import points
from shapenetcoco.sources import select


def invoke(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args])


def test_an_internal_error_is_a_bug_with_its_traceback(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        return {}["no such key"]  # a KeyError, as a real bug would raise

    monkeypatch.setattr(select, "select", broken)
    result = invoke("generate", tmp_path / "out", "--no-progress")
    assert result.exit_code == commands.EXIT_BUG == 1, (result.exit_code, result.output)
    assert "Traceback (most recent call last)" in result.stderr
    assert "KeyError: 'no such key'" in result.stderr
    assert "this is a bug in shapenetcoco" in result.stderr.splitlines()[-1]
    assert not (tmp_path / "out").exists(), "nothing is written before the sources are chosen"


def test_an_internal_value_error_is_not_taken_for_bad_arguments(tmp_path, monkeypatch):
    """ValueError and OSError were once read as the user's mistakes: a bug raising one must
    still be reported as a bug."""
    for exc in (ValueError("bad internal state"), OSError("internal I/O bug")):
        def broken(*args, exc=exc, **kwargs):
            raise exc

        monkeypatch.setattr(select, "select", broken)
        result = invoke("generate", tmp_path / "out", "--no-progress")
        assert result.exit_code == 1, (exc, result.exit_code, result.stderr)
        assert "Traceback" in result.stderr and str(exc) in result.stderr


def test_a_users_mistake_is_one_line_and_exit_2(tmp_path, monkeypatch):
    def refused(*args, **kwargs):
        raise errors.UserError("the folder holds nothing usable")

    monkeypatch.setattr(select, "select", refused)
    result = invoke("generate", tmp_path / "out", "--no-progress")
    assert result.exit_code == commands.EXIT_USAGE == 2
    assert result.stderr.strip().splitlines() == ["shapenetcoco generate: error: the folder holds nothing usable"]


def test_a_user_error_a_command_does_not_catch_is_still_one_line(monkeypatch, tmp_path):
    """The command group maps any UserError, not only those a command catches itself."""
    def refused(path):
        raise errors.UserError(f"{path}: not a point set")

    monkeypatch.setattr(points, "points_from", refused)
    (tmp_path / "a.npy").write_bytes(b"")
    result = invoke("chamfer", tmp_path / "a.npy", tmp_path / "a.npy")
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [f"shapenetcoco chamfer: error: {tmp_path / 'a.npy'}: not a point set"]


def run_entry_point(code: str, *args: str) -> subprocess.CompletedProcess:
    """The console entry point ``cli.run`` in a fresh interpreter, after ``code``."""
    script = (f"import sys\n{code}\nfrom shapenetcoco import cli\n"
              f"sys.argv = ['shapenetcoco', *{list(args)!r}]\ncli.run()\n")
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)


def test_entry_point_bug_and_mistake(tmp_path):
    missing = tmp_path / "missing.npy"
    mistake = run_entry_point("", "chamfer", str(missing), str(missing))
    assert mistake.returncode == 2
    assert mistake.stderr.strip().splitlines() == [f"shapenetcoco chamfer: error: {missing} does not exist"]
    bug = run_entry_point("import shapenetcoco.dataset.points as p\np.points_from = lambda path: 1 / 0",
                          "chamfer", str(missing), str(missing))
    assert bug.returncode == 1, bug.stderr
    assert "ZeroDivisionError" in bug.stderr and "Traceback" in bug.stderr
    assert bug.stderr.strip().splitlines()[-1].startswith("shapenetcoco 0.") and "bug" in bug.stderr.splitlines()[-1]


def test_user_errors_are_one_family():
    """The errors a user can cause are UserErrors, so the CLI maps every one of them."""
    from shapenetcoco.dataset.contract import UnsafePath
    from shapenetcoco.dataset.jsonfile import JsonFileError
    from shapenetcoco.dataset.merge import MergeError
    from shapenetcoco.dataset.out import DatasetBusy, DatasetMismatch
    from shapenetcoco.dataset.splits import SplitError
    from shapenetcoco.dataset.exr import ExrError
    from shapenetcoco.dataset.out import OutUnusable
    from shapenetcoco.dataset.points import PointSetError
    from shapenetcoco.meshes.prepare import MeshError
    from shapenetcoco.pipeline.job import JobError
    from shapenetcoco.sources.backgrounds.base import BackgroundError
    from shapenetcoco.sources.bop import BopError
    from shapenetcoco.sources.catalog import CategoryError
    from shapenetcoco.sources.meshfolder import MeshFolderError
    from shapenetcoco.sources.shapenet import ShapeNetError
    from shapenetcoco.viz.data import PreviewError

    for kind in (errors.ArgError, UnsafePath, JsonFileError, MergeError, DatasetBusy, DatasetMismatch, SplitError,
                 PointSetError, ExrError, OutUnusable, MeshError, JobError, BackgroundError, BopError, CategoryError,
                 MeshFolderError,
                 ShapeNetError, PreviewError):
        assert issubclass(kind, errors.UserError), kind


def test_a_nested_command_is_named_in_full():
    """``shapenetcoco model eval: error: ...``, not the group's name alone."""
    import click

    @click.group(cls=commands.CommandGroup)
    def top():
        pass

    @top.group(cls=commands.CommandGroup)
    def sub():
        pass

    @sub.command()
    def leaf():
        raise errors.UserError("nothing to do")

    result = CliRunner().invoke(top, ["sub", "leaf"], prog_name="anything")
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == ["shapenetcoco sub leaf: error: nothing to do"]


def test_an_out_that_cannot_be_prepared_is_the_users(tmp_path):
    """A file where generate keeps a folder (found only once OUT is being prepared): one
    line naming OUT and the reason, not a traceback."""
    from shapenetcoco import options
    from shapenetcoco.dataset.out import OutUnusable
    from shapenetcoco.pipeline.driver import Generator
    from shapenetcoco.sources.select import SourceOptions, find_items

    items, cats, source = find_items(SourceOptions(categories="cars", limit=1, seed=0))
    settings = options.render_settings("plain").replace(source=source)
    out = tmp_path / "out"
    out.mkdir()
    (out / "train").write_text("in the way\n")
    gen = Generator(out, settings, items, {i.key: "train" for i in items}, progress=False,
                    synsets=tuple(c.synset for c in cats))
    try:
        gen.prepare_out()
    except OutUnusable as exc:
        assert str(out) in str(exc) and "cannot be prepared" in str(exc), exc
    else:
        raise AssertionError("prepare_out took a file for a folder")
    finally:
        getattr(gen, "lock_file", None) and gen.lock_file.close()
    assert (out / "train").read_text() == "in the way\n", "the user's file was touched"
