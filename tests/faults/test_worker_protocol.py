"""The worker's protocol has pipes of its own: whatever Blender prints goes to the log and is
never taken for an answer, and a worker that cannot start (bpy does not import) stops the
run in one line naming the worker's last log line and the log, instead of failing every
instance. The broken Blender here is a stand-in ``bpy`` module put first on the worker's
path: it is what a wrong numpy or a broken install looks like to the driver."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from conftest import SMALL, run_cli
from test_json_inputs import tree_digest

pytestmark = pytest.mark.blender  # each test starts a worker (a stand-in Blender's, but a worker)

NOT_IMPORTING = '''import sys
print("Unable to initialise audio")          # Blender's chatter on stdout, before anything else
sys.stdout.flush()
raise ImportError("numpy.core.multiarray failed to import (a stand-in for a broken bpy)")
'''
ABORTING = '''import os
os.abort()                                     # SIGABRT while bpy loads: the install, not a kill
'''
EXITING = '''import os, sys
sys.stdout.write('{"job": "x", "ok": true}\\n')  # a line that looks like an answer
sys.stdout.flush()
os._exit(7)
'''
CHATTY = '''import sys


class _Anything:
    """Every attribute, call and item is another _Anything; it prints as it goes."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        print(f"blender says: {name}")
        return _Anything()

    def __call__(self, *args, **kwargs):
        print("blender says: a call", flush=True)
        return _Anything()

    def __iter__(self):
        return iter(())


class app:
    version_string = "0.0.0 stand-in"
    handlers = _Anything()


Matrix = _Anything


def __getattr__(name):
    print(f"blender says: bpy.{name}", flush=True)
    return _Anything()
'''


def broken_bpy(tmp_path: Path, text: str) -> dict:
    """An environment whose Python finds ``text`` as bpy (and as bmesh and mathutils, which
    Blender's Python modules come with)."""
    folder = tmp_path / "fake"
    folder.mkdir()
    for name in ("bpy", "bmesh", "mathutils"):
        (folder / f"{name}.py").write_text(text)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(folder), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


@pytest.mark.parametrize("text, says", [(NOT_IMPORTING, "numpy.core.multiarray failed to import"),
                                        (EXITING, "did not start"), (ABORTING, "signal 6")])
def test_a_worker_that_cannot_start_stops_the_run_in_one_line(tmp_path, text, says):
    env = broken_bpy(tmp_path, text)
    (tmp_path / "around").mkdir()
    (tmp_path / "around" / "keep.txt").write_text("not the tool's")
    before = tree_digest(tmp_path / "around")
    out = tmp_path / "out"
    result = run_cli("generate", out, "--limit", "1", "--variant", "plain", "--views", "1", *SMALL, env=env,
                     timeout=300)
    assert result.returncode == 3, result.stderr
    assert "Traceback" not in result.stderr
    stopped = [line for line in result.stderr.splitlines() if line.startswith("stopped: ")]
    assert len(stopped) == 1, result.stderr
    assert "the Blender worker did not start" in stopped[0] and says in stopped[0], stopped[0]
    assert str(out / ".logs" / "worker0.log") in stopped[0]
    assert "out of protocol" not in result.stderr
    assert not any(line.startswith("failed: ") for line in result.stderr.splitlines())  # no mesh is blamed
    assert (out / "failures.jsonl").read_text() == ""
    completion = json.loads((out / "dataset.json").read_text())["completion"]
    assert completion["state"] == "incomplete" and completion["reason"] == "a worker process did not start"
    assert tree_digest(tmp_path / "around") == before


def test_blender_output_on_stdout_is_never_an_answer(tmp_path):
    """A worker whose Blender prints at every step still answers each job on its own pipe: the
    job fails for what it is (this stand-in cannot render), never as a protocol error."""
    env = broken_bpy(tmp_path, CHATTY)
    out = tmp_path / "out"
    result = run_cli("generate", out, "--limit", "1", "--categories", "cars", "--variant", "plain", "--views", "1",
                     *SMALL, env=env, timeout=300)
    assert result.returncode == 1, result.stderr
    assert "out of protocol" not in result.stderr and "did not start" not in result.stderr
    (failure,) = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    assert "out of protocol" not in failure["reason"]
    assert "blender says" in (out / ".logs" / "worker0.log").read_text()  # the chatter went to the log
