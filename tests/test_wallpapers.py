"""fetch_wallpapers: the nature photographs of Debian's mate-backgrounds as a licensed photo folder.

The real package is downloaded with ``apt-get download`` (~47 MB; nothing is
installed); that test is skipped only where apt-get does not exist.  The
extraction, licence parsing and error paths are also checked on a small
``.deb`` built here.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import stat
import tarfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from shapenetcoco.sources.backgrounds import BackgroundError, PhotoFolder, fetch_wallpapers
from shapenetcoco.sources.backgrounds.wallpapers import licences_from_copyright

COPYRIGHT = """Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: ukui-wallpapers

Files: *
Copyright: 2013-2020 Ubuntu Kylin community contributors
License: CC-BY-SA-3.0
Comments:
 This work is licensed under the Creative Commons Attribution-ShareAlike 3.0

Files: special-*.png
Copyright: 2020 Someone Else
License: CC0-1.0

Files: debian/*
Copyright: 2020, handsome_feng
License: GPL-2+

License: CC-BY-SA-3.0
 Creative Commons Attribution-ShareAlike 3.0 Unported
"""


def make_deb(path: Path, files: dict[str, bytes], compression: str = "xz") -> Path:
    """A minimal binary .deb (ar archive: debian-binary, control.tar.gz, data.tar.<compression>)."""

    def tar_bytes(entries: dict[str, bytes], mode: str) -> bytes:
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode=mode) as t:
            for name, data in entries.items():
                info = tarfile.TarInfo(name)
                info.size = len(data)
                t.addfile(info, io.BytesIO(data))
        return buf.getvalue()

    members = [("debian-binary", b"2.0\n"), ("control.tar.gz", tar_bytes({"./control": b"Package: x\n"}, "w:gz")),
               (f"data.tar.{compression}", tar_bytes(files, f"w:{compression}"))]
    out = bytearray(b"!<arch>\n")
    for name, data in members:
        out += f"{name + '/':<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(data):<10}`\n".encode()
        out += data + (b"\n" if len(data) % 2 else b"")
    path.write_bytes(bytes(out))
    return path


def png_bytes(colour) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (96, 64), colour).save(buf, format="PNG")
    return buf.getvalue()


def test_licences_from_copyright():
    got = licences_from_copyright(COPYRIGHT, ["usr/share/backgrounds/mate/nature/a.png", "usr/share/backgrounds/mate/nature/special-1.png"])
    assert got == {"usr/share/backgrounds/mate/nature/a.png": "CC-BY-SA-3.0", "usr/share/backgrounds/mate/nature/special-1.png": "CC0-1.0"}
    only_debian = "Files: debian/*\nCopyright: x\nLicense: GPL-2+\n"
    assert licences_from_copyright(only_debian, ["usr/share/backgrounds/mate/nature/a.png"]) == {
        "usr/share/backgrounds/mate/nature/a.png": "unknown"}


def test_fetch_from_a_built_deb(tmp_path):
    deb = make_deb(tmp_path / "mate-backgrounds_1.0_all.deb", {
        "./usr/share/backgrounds/mate/nature/red.png": png_bytes((255, 0, 0)),
        "./usr/share/backgrounds/mate/nature/special-blue.png": png_bytes((0, 0, 255)),
        "./usr/share/backgrounds/mate/nature/notes.txt": b"not an image",
        "./usr/share/ukui-background-properties/ukui-wallpapers.xml": b"<xml/>",
        "./usr/share/doc/mate-backgrounds/copyright": COPYRIGHT.encode(),
    })
    dest = fetch_wallpapers(tmp_path / "walls", deb=deb)
    assert sorted(p.name for p in dest.iterdir()) == [".shapenetcoco-photos", "LICENSES.json", "copyright", "red.png",
                                                      "special-blue.png"]  # the mark: a folder fetch-photos made
    assert json.loads((dest / "LICENSES.json").read_text()) == {"red.png": "CC-BY-SA-3.0",
                                                                "special-blue.png": "CC0-1.0"}
    src = PhotoFolder(dest)
    assert src.describe()["licences"] == {"CC-BY-SA-3.0": 1, "CC0-1.0": 1}
    assert PhotoFolder(dest, include=["red.png"]).describe()["licences"] == {"CC-BY-SA-3.0": 1}  # the used ones
    spec, img, _ = src.choose_loaded(np.random.default_rng(0), 48, 32)
    assert img.shape == (32, 48, 3)
    # not a package / zstd: one-line errors
    (tmp_path / "junk.deb").write_bytes(b"hello")
    with pytest.raises(BackgroundError, match="not a Debian package"):
        fetch_wallpapers(tmp_path / "x", deb=tmp_path / "junk.deb")
    empty = make_deb(tmp_path / "empty.deb", {"./usr/share/doc/mate-backgrounds/copyright": COPYRIGHT.encode()})
    with pytest.raises(BackgroundError, match="holds no images"):
        fetch_wallpapers(tmp_path / "y", deb=empty)


def fake_apt(tmp_path: Path, script: str) -> dict:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    apt = bin_dir / "apt-get"
    apt.write_text("#!/bin/sh\n" + script)
    apt.chmod(apt.stat().st_mode | stat.S_IEXEC)
    return {"PATH": str(bin_dir)}


def test_errors_without_apt(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "nothing-here"))
    with pytest.raises(BackgroundError, match="apt-get was not found") as info:
        fetch_wallpapers(tmp_path / "walls")
    assert "\n" not in str(info.value)
    monkeypatch.setenv("PATH", fake_apt(tmp_path, "echo 'E: Unable to locate package mate-backgrounds' >&2\nexit 100\n")
                       ["PATH"])
    with pytest.raises(BackgroundError, match="Unable to locate package.*apt-get update") as info:
        fetch_wallpapers(tmp_path / "walls")
    assert "\n" not in str(info.value)


@pytest.mark.skipif(shutil.which("apt-get") is None, reason="apt-get is not available (not a Debian/Ubuntu system)")
def test_fetch_the_real_package(tmp_path):
    try:
        dest = fetch_wallpapers(tmp_path / "mate")
    except BackgroundError as exc:
        pytest.fail(f"fetching the real package failed: {exc}", pytrace=False)
    table = json.loads((dest / "LICENSES.json").read_text())
    assert len(table) >= 10 and set(table.values()) == {"GPL-2+"}
    assert all((dest / name).is_file() and name.endswith(".jpg") for name in table)
    assert "Storm.jpg" in table and "GNU General Public License" in (dest / "copyright").read_text()
    assert not [p for p in dest.rglob("*") if p.suffix in (".mo", ".xml", ".gz")]  # only images + licence files
    src = PhotoFolder(dest)
    assert src.describe()["licences"] == {"GPL-2+": len(table)}
    spec, img, warnings = src.choose_loaded(np.random.default_rng(0), 160, 120)
    assert img.shape == (120, 160, 3) and warnings == []  # 1280x1024 and up: never upscaled at this size
    # a second call finds the complete copy and downloads nothing
    mtime = os.path.getmtime(dest / "LICENSES.json")
    assert fetch_wallpapers(dest) == dest and os.path.getmtime(dest / "LICENSES.json") == mtime


def test_fetch_photos_command(tmp_path):
    """The CLI command fetches into DEST from a given .deb and answers errors in one line (exit 2, as
    every command's user errors)."""
    import subprocess
    import sys

    deb = make_deb(tmp_path / "mate-backgrounds_1.0_all.deb", {
        "./usr/share/backgrounds/mate/nature/red.png": png_bytes((255, 0, 0)),
        "./usr/share/doc/mate-backgrounds/copyright": COPYRIGHT.encode()})
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "fetch-photos", str(tmp_path / "p"), "--deb",
                           str(deb)], cwd=root, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "p" / "red.png").is_file() and (tmp_path / "p" / "LICENSES.json").is_file()
    (tmp_path / "junk.deb").write_bytes(b"junk")
    done = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "fetch-photos", str(tmp_path / "q"), "--deb",
                           str(tmp_path / "junk.deb")], cwd=root, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "not a Debian package" in done.stderr
