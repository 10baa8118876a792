"""Every command's output goes through one contained writer (``dataset/writer.py``) held to
generate's rules: the destination checked before any work (new, empty or ours; its folder
must exist; never a link, a FIFO, a device, nor inside an input), every file staged and
renamed into place, no link followed, a full disk one line and exit 3 with nothing
half-written left looking finished.

``fetch-photos`` (from small .deb files built here, corrupt and truncated ones included;
nothing is downloaded), ``verify --json`` and ``preview -o`` are held to it. Each refusal is
one stderr line and leaves everything around it (inputs included) byte for byte as it was.
Pure Python, no Blender: the preview draws are stand-ins.
"""

from __future__ import annotations

import errno
import io
import json
import os
import subprocess
import sys
import tarfile
import types
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from test_disk_and_out import tmpfs
from test_json_inputs import invoke, one_line, tree_digest

from shapenetcoco.dataset import writer

ROOT = Path(__file__).resolve().parents[2]
IMAGES = "./usr/share/backgrounds/mate/nature"
COPYRIGHT = ("Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/\n"  # as the package's
             "Upstream-Name: MATE Backgrounds\nSource: https://git.mate-desktop.org/mate-backgrounds/\n\n"
             "Files: *\nCopyright: 2010 Someone\nLicense: GPL-2+\n")
MARK = ".shapenetcoco-photos"


# ---------------------------------------------------------------- fake packages


def jpeg(seed: int, size: int = 64) -> bytes:
    """A noise JPEG (barely compressible), different per seed."""
    pixels = np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def photos(n: int = 3, size: int = 64, seed: int = 0) -> dict[str, bytes]:
    return {f"photo{i}.jpg": jpeg(seed + i, size) for i in range(n)}


def tar_bytes(entries: dict[str, bytes], mode: str) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as t:
        for name, data in entries.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def ar_bytes(members: list[tuple[str, bytes]]) -> bytes:
    out = bytearray(b"!<arch>\n")
    for name, data in members:
        out += f"{name + '/':<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(data):<10}`\n".encode()
        out += data + (b"\n" if len(data) % 2 else b"")
    return bytes(out)


def deb(path: Path, images: dict[str, bytes] | None = None, compression: str = "xz", mangle=None) -> Path:
    """A mate-backgrounds-like .deb at ``path``: debian-binary, control.tar.gz and
    data.tar.<compression> holding ``images`` and the copyright file; ``mangle(data)`` alters
    the compressed data member (its ar header then states the altered size)."""
    images = photos() if images is None else images
    files = {f"{IMAGES}/{name}": data for name, data in images.items()}
    files["./usr/share/doc/mate-backgrounds/copyright"] = COPYRIGHT.encode()
    data = tar_bytes(files, f"w:{compression}")
    if mangle is not None:
        data = mangle(data)
    path.write_bytes(ar_bytes([("debian-binary", b"2.0\n"),
                               ("control.tar.gz", tar_bytes({"./control": b"Package: mate-backgrounds\n"}, "w:gz")),
                               (f"data.tar.{compression}", data)]))
    return path


def flip_middle(data: bytes) -> bytes:
    middle = len(data) // 2
    return data[:middle] + bytes(b ^ 0x5A for b in data[middle:middle + 16]) + data[middle + 16:]


def bad_gzip_crc(data: bytes) -> bytes:
    return data[:-8] + bytes(b ^ 0xFF for b in data[-8:-4]) + data[-4:]  # the CRC32 of the trailer


def truncated_photo() -> dict[str, bytes]:
    images = photos()
    images["photo1.jpg"] = images["photo1.jpg"][: len(images["photo1.jpg"]) // 2]
    return images


# ---------------------------------------------------------------- helpers


@pytest.fixture
def place(tmp_path) -> Path:
    """``in/`` (the inputs), ``outside/`` (what links point at), ``out/`` (where DEST goes)."""
    for name in ("in", "out", "outside"):
        (tmp_path / name).mkdir()
    (tmp_path / "outside" / "target.jpg").write_bytes(b"not to be overwritten")
    (tmp_path / "outside" / "folder").mkdir()
    (tmp_path / "outside" / "folder" / "keep.txt").write_text("keep")
    return tmp_path


def around(root: Path, *allowed: Path) -> dict[str, str]:
    """tree_digest of ``root`` without what lies under ``allowed``."""
    skip = [str(a.relative_to(root)) for a in allowed]
    return {k: v for k, v in tree_digest(root).items()
            if not any(k == s or k.startswith(s + os.sep) for s in skip)}


def fetch(dest: Path, package: Path | None = None):
    return invoke("fetch-photos", dest, *(["--deb", package] if package is not None else []))


def assert_complete(dest: Path, names) -> None:
    """DEST holds exactly the photos, their record and copyright, each photo whole."""
    table = json.loads((dest / "LICENSES.json").read_text())
    assert sorted(table) == sorted(names) and set(table.values()) == {"GPL-2+"}
    for name in table:
        assert not (dest / name).is_symlink()
        with Image.open(dest / name) as image:
            image.load()
    assert sorted(p.name for p in dest.iterdir()) == sorted([MARK, "LICENSES.json", "copyright", *names])


def not_finished(dest: Path) -> None:
    """Nothing in DEST looks finished: no record, nothing staged left."""
    assert not (dest / "LICENSES.json").exists()
    assert not (dest / ".partial").exists()


# ---------------------------------------------------------------- fetch-photos: links in DEST


@pytest.mark.parametrize("name", ["photo0.jpg", "copyright", "LICENSES.json", ".partial", MARK])
def test_a_link_planted_in_a_fresh_dest_is_refused(place, name):
    dest = place / "out" / "walls"
    dest.mkdir()
    target = place / "outside" / ("folder" if name == ".partial" else "target.jpg")
    (dest / name).symlink_to(target)
    package = deb(place / "in" / "mate.deb")
    before = around(place, dest)
    line = one_line(fetch(dest, package), 2, "DEST", "not empty and was not made by shapenetcoco fetch-photos")
    assert name in line
    assert around(place, dest) == before and os.readlink(dest / name) == str(target)
    assert sorted(os.listdir(dest)) == [name]


@pytest.mark.parametrize("name", ["photo0.jpg", "copyright", "LICENSES.json"])
def test_a_link_planted_in_our_dest_is_replaced_never_written_through(place, name):
    dest = place / "out" / "walls"
    package = deb(place / "in" / "mate.deb")
    assert fetch(dest, package).exit_code == 0
    (dest / name).unlink()
    (dest / name).symlink_to(place / "outside" / "target.jpg")
    before = around(place, dest)
    result = fetch(dest, package)
    assert result.exit_code == 0, result.output
    assert around(place, dest) == before  # the link's target is untouched
    assert_complete(dest, photos())


@pytest.mark.parametrize("planted", [".partial", MARK])
def test_a_link_in_place_of_our_staging_folder_or_mark_is_refused(place, planted):
    dest = place / "out" / "walls"
    package = deb(place / "in" / "mate.deb")
    assert fetch(dest, package).exit_code == 0
    if planted == MARK:
        (dest / MARK).unlink()
    (dest / planted).symlink_to(place / "outside" / "folder")
    before = tree_digest(place)
    one_line(fetch(dest, package), 2, "DEST", planted if planted == ".partial" else "not made by")
    assert tree_digest(place) == before


@pytest.mark.parametrize("kind", ["file", "link to a folder", "fifo", "missing parent", "inside nothing new"])
def test_a_dest_that_is_not_a_usable_folder_is_refused_before_any_work(place, kind):
    package = deb(place / "in" / "mate.deb")
    dest = place / "out" / "walls"
    says = {"file": "is a file, not a folder", "link to a folder": "is a symbolic link",
            "fifo": "is a FIFO", "missing parent": "does not exist; create it first",
            "inside nothing new": "not empty"}[kind]
    if kind == "file":
        dest.write_text("a user's file")
    elif kind == "link to a folder":
        dest.symlink_to(place / "outside" / "folder")
    elif kind == "fifo":
        os.mkfifo(dest)
    elif kind == "missing parent":
        dest = place / "out" / "no" / "such" / "walls"
    else:  # the folder holding the package
        dest = place / "in"
    before = tree_digest(place)
    line = one_line(fetch(dest, package), 2, "shapenetcoco fetch-photos: error: DEST", says)
    assert str(dest) in line
    assert tree_digest(place) == before
    assert not (place / "out" / "no").exists()


# ---------------------------------------------------------------- fetch-photos: damaged packages


@pytest.mark.parametrize("compression, mangle, says", [
    ("xz", flip_middle, "damaged"),
    ("xz", lambda data: data[: len(data) // 2], "truncated"),
    ("gz", flip_middle, "damaged"),
    ("gz", bad_gzip_crc, "damaged"),
    ("gz", lambda data: data[: len(data) // 2], "truncated"),
    ("bz2", flip_middle, "damaged"),
])
def test_a_damaged_or_truncated_data_tar_is_refused_and_nothing_written(place, compression, mangle, says):
    package = deb(place / "in" / "mate.deb", compression=compression, mangle=mangle)
    dest = place / "out" / "walls"
    before = tree_digest(place)
    line = one_line(fetch(dest, package), 2, f"data.tar.{compression}", says, "download the package again")
    assert str(package) in line
    assert tree_digest(place) == before and not dest.exists()


def test_a_truncated_deb_is_refused(place):
    package = deb(place / "in" / "mate.deb")
    package.write_bytes(package.read_bytes()[:-500])
    before = tree_digest(place)
    one_line(fetch(place / "out" / "walls", package), 2, "is truncated")
    assert tree_digest(place) == before


@pytest.mark.parametrize("compression", ["gz", "xz"])
def test_a_photo_that_does_not_decode_is_never_listed(place, compression):
    package = deb(place / "in" / "mate.deb", truncated_photo(), compression)
    dest = place / "out" / "walls"
    dest.mkdir()  # an empty DEST stays empty
    before = tree_digest(place)
    one_line(fetch(dest, package), 2, "photo1.jpg cannot be decoded", "download it again")
    assert tree_digest(place) == before and not list(dest.iterdir())
    # the package downloaded again: the same command makes the folder
    deb(package)
    assert fetch(dest, package).exit_code == 0
    assert_complete(dest, photos())


def fake_apt(place: Path, monkeypatch, package: Path) -> None:
    """An apt-get whose ``download`` copies ``package`` into the current folder (nothing fetched)."""
    bin_dir = place / "bin"
    bin_dir.mkdir(exist_ok=True)
    apt = bin_dir / "apt-get"
    apt.write_text(f"#!/bin/sh\ncp '{package}' ./mate-backgrounds_1.0_all.deb\n")
    apt.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")


def test_the_same_command_repairs_a_damaged_photo(place, monkeypatch):
    package = deb(place / "in" / "mate.deb")
    fake_apt(place, monkeypatch, package)
    dest = place / "out" / "walls"
    assert fetch(dest).exit_code == 0
    good = tree_digest(dest)
    (dest / "photo2.jpg").write_bytes((dest / "photo2.jpg").read_bytes()[:300])  # damaged after the fetch
    result = fetch(dest)
    assert result.exit_code == 0, result.output
    assert tree_digest(dest) == good
    before = tree_digest(place)
    assert fetch(dest).exit_code == 0  # complete: nothing downloaded, nothing rewritten
    assert tree_digest(place) == before


def test_an_earlier_versions_folder_with_a_broken_photo_listed_is_repaired(place, monkeypatch):
    """The old writer listed a photo it never decoded, and its rerun kept it: this one adopts
    the folder (it holds only what LICENSES.json lists) and replaces the photo."""
    package = deb(place / "in" / "mate.deb")
    fake_apt(place, monkeypatch, package)
    dest = place / "out" / "walls"
    dest.mkdir()
    for name, data in photos().items():
        (dest / name).write_bytes(data[:200] if name == "photo0.jpg" else data)
    (dest / "copyright").write_text(COPYRIGHT)
    (dest / "LICENSES.json").write_text(json.dumps(dict.fromkeys(photos(), "GPL-2+")))
    result = fetch(dest)
    assert result.exit_code == 0, result.output
    assert_complete(dest, photos())
    # a user's file beside them: not that earlier layout, so refused and left alone
    other = place / "out" / "other"
    other.mkdir()
    (other / "LICENSES.json").write_text(json.dumps({"a.jpg": "GPL-2+"}))
    (other / "notes.txt").write_text("mine")
    before = tree_digest(place)
    one_line(fetch(other), 2, "not empty", "notes.txt")
    assert tree_digest(place) == before


# ---------------------------------------------------------------- fetch-photos: --deb not a file


@pytest.mark.parametrize("kind, says", [("fifo", "is a FIFO"), ("device", "is a device file"),
                                        ("folder", "is a folder"), ("broken link", "a broken link")])
def test_a_deb_that_is_not_a_regular_file_is_refused_without_opening_it(place, kind, says):
    given = place / "in" / "mate.deb"
    if kind == "fifo":
        os.mkfifo(given)  # opened, it would block forever
    elif kind == "device":
        given = Path("/dev/zero")  # read, it would never end
    elif kind == "folder":
        given.mkdir()
    else:
        given.symlink_to(place / "in" / "gone.deb")
    before = tree_digest(place)
    done = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "fetch-photos", str(place / "out" / "walls"),
                           "--deb", str(given)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--deb" in lines[0] and says in lines[0] and "Traceback" not in done.stderr, lines
    assert tree_digest(place) == before and not (place / "out" / "walls").exists()


# ---------------------------------------------------------------- fetch-photos: a full disk


@pytest.mark.parametrize("given", ["new", "empty"])
def test_a_full_disk_stops_fetch_photos_with_exit_3_and_the_same_command_finishes(place, given):
    package = deb(place / "in" / "mate.deb", photos(4, 256))  # about 4 x 60 kB
    with tmpfs(place / "small", "96k") as disk:
        dest = disk / "walls"
        if given == "empty":
            dest.mkdir()
        before = tree_digest(place)
        one_line(fetch(dest, package), 3, "DEST", "is full", "run the same command again")
        assert tree_digest(place) == before  # a new DEST removed again, an empty one left empty
        subprocess.run(["mount", "-o", "remount,size=8m", str(disk)], check=True)
        assert fetch(dest, package).exit_code == 0
        assert_complete(dest, photos(4, 256))


def fill(disk: Path) -> Path:
    """Fill the file system of ``disk`` to the last byte with one file; returns it."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    try:
        for size in (65536, 4096, 512, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_keeps_the_previous_copy_whole(place):
    old = deb(place / "in" / "old.deb", photos(2, 64, seed=10))
    new = deb(place / "in" / "new.deb", photos(4, 256))
    with tmpfs(place / "small", "2m") as disk:
        dest = disk / "walls"
        assert fetch(dest, old).exit_code == 0
        kept = tree_digest(dest)
        filler = fill(disk)
        one_line(fetch(dest, new), 3, "is full")
        assert tree_digest(dest) == kept  # the old copy, whole and listed
        filler.unlink()
        assert fetch(dest, new).exit_code == 0
        assert_complete(dest, photos(4, 256))


# ---------------------------------------------------------------- verify --json


@pytest.fixture
def no_checks(monkeypatch):
    """verify's checks, made to fail loudly: a refusal must come before them."""
    import shapenetcoco.verify as verify_module

    def checks(*args, **kwargs):
        raise AssertionError("the checks ran before --json was checked")

    monkeypatch.setattr(verify_module, "verify", checks)


def fake_dataset(folder: Path) -> Path:
    folder.mkdir()
    (folder / "dataset.json").write_text("{}")
    (folder / "manifest.jsonl").write_text("")
    return folder


@pytest.mark.parametrize("kind, says", [("folder", "is a folder"), ("missing parent", "does not exist"),
                                        ("link", "is a symbolic link"), ("fifo", "is a FIFO"),
                                        ("parent is a file", "is not a folder")])
def test_verify_json_is_checked_before_any_check_runs(place, no_checks, kind, says):
    ds = fake_dataset(place / "in" / "ds")
    report = place / "out" / "report.json"
    if kind == "folder":
        report.mkdir()
    elif kind == "missing parent":
        report = place / "out" / "no" / "report.json"
    elif kind == "link":
        report.symlink_to(place / "outside" / "target.jpg")
    elif kind == "fifo":
        os.mkfifo(report)
    else:
        (place / "out" / "file").write_text("x")
        report = place / "out" / "file" / "report.json"
    before = tree_digest(place)
    result = invoke("verify", ds, "--json", report, "--no-progress")
    one_line(result, 2, "shapenetcoco verify: error: --json", says)
    assert result.stdout == ""
    assert tree_digest(place) == before


def test_verify_json_replaces_a_report_whole_and_keeps_the_verdict(place):
    ds = fake_dataset(place / "in" / "ds")
    report = place / "out" / "report.json"
    report.write_text("an old report")
    before = around(place, report)
    result = invoke("verify", ds, "--json", report, "--no-progress")
    assert result.exit_code == 1, result.output  # the fake dataset fails its checks
    assert result.stdout.splitlines()[-1].startswith("FAILED: ")
    assert "instances" in json.loads(report.read_text())
    assert sorted(os.listdir(place / "out")) == ["report.json"]  # nothing staged left
    assert around(place, report) == before


def test_verify_json_on_a_full_disk_is_exit_3_and_the_old_report_stays(place):
    ds = fake_dataset(place / "in" / "ds")
    with tmpfs(place / "small", "64k") as disk:
        report = disk / "report.json"
        report.write_text("the old report")
        fill(disk)
        before = around(place, disk / "filler")
        one_line(invoke("verify", ds, "--json", report, "--no-progress"), 3, "--json", "is full")
        assert around(place, disk / "filler") == before
        assert sorted(os.listdir(disk)) == ["filler", "report.json"]


# ---------------------------------------------------------------- preview's outputs


def fake_instance(folder: Path) -> Path:
    """A folder preview takes for an instance (a frame file), which it never gets to read."""
    folder.mkdir(parents=True)
    (folder / "frame_00000000_Color_00.png").write_bytes(b"not read")
    return folder


@pytest.mark.parametrize("args, arg, says", [
    (["-o", "{out}/no/such/sheet.png"], "-o", "does not exist; create it first"),
    (["--ply", "{out}/no/cloud.ply"], "--ply", "does not exist"),
    (["--html", "{out}/no/cloud.html"], "--html", "does not exist"),
    (["-o", "{out}/sheet.png", "--layout", "{out}/no/layout.json"], "--layout", "does not exist"),
    (["-o", "{out}/link.png"], "-o", "is a symbolic link"),
    (["-o", "{out}/fifo.png"], "-o", "is a FIFO"),
    (["-o", "{inst}/sheet.png"], "-o", "lies inside PATH"),
])
def test_preview_outputs_are_checked_before_anything_is_read(place, args, arg, says):
    inst = fake_instance(place / "in" / "inst")
    out = place / "out"
    (out / "link.png").symlink_to(place / "outside" / "target.jpg")
    os.mkfifo(out / "fifo.png")
    before = tree_digest(place)
    given = [a.format(out=out, inst=inst) for a in args]
    one_line(invoke("preview", inst, *given), 2, f"shapenetcoco preview: error: {arg}", says)
    assert tree_digest(place) == before and not (out / "no").exists()


def test_preview_makes_no_folder_at_the_root(place):
    inst = fake_instance(place / "in" / "inst")
    missing = Path("/") / f"shapenetcoco-test-{os.getpid()}-missing"
    assert not missing.exists()
    one_line(invoke("preview", inst, "-o", missing / "deeper" / "sheet.png"), 2, "does not exist", str(missing))
    assert not missing.exists()


@pytest.fixture
def drawn(monkeypatch):
    """A stand-in for the contact sheet (no dataset, no Blender): a noise image and its layout."""
    from shapenetcoco.viz import data, sheet

    def instance(path, *args, **kwargs):
        return types.SimpleNamespace(path=Path(path), views=[0], key="02958343/m", category="cars",
                                     model_id="m", split="train")

    def contact_sheet(inst, rows, **kwargs):
        pixels = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
        return Image.fromarray(pixels), {"rows": [0]}, []

    monkeypatch.setattr(data, "find_instance", instance)
    monkeypatch.setattr(sheet, "contact_sheet", contact_sheet)


def test_preview_replaces_its_outputs_whole(place, drawn):
    inst = fake_instance(place / "in" / "inst")
    out = place / "out"
    (out / "sheet.png").write_text("an old sheet")
    before = around(place, out)
    result = invoke("preview", inst, "-o", out / "sheet.png", "--layout", out / "sheet.json")
    assert result.exit_code == 0, result.output
    assert Image.open(out / "sheet.png").size == (256, 256)
    assert json.loads((out / "sheet.json").read_text()) == {"rows": [0]}
    assert sorted(os.listdir(out)) == ["sheet.json", "sheet.png"]  # nothing staged left
    assert around(place, out) == before


def test_preview_on_a_full_disk_is_exit_3_and_the_old_image_stays(place, drawn):
    inst = fake_instance(place / "in" / "inst")
    with tmpfs(place / "small", "96k") as disk:
        sheet = disk / "sheet.png"
        sheet.write_text("the old sheet")  # the new one (a 256x256 noise PNG) is about 200 kB
        before = tree_digest(place)
        one_line(invoke("preview", inst, "-o", sheet), 3, "-o", "is full")
        assert tree_digest(place) == before and sorted(os.listdir(disk)) == ["sheet.png"]


# ---------------------------------------------------------------- the writer itself


def test_a_staged_file_is_removed_when_its_writer_fails(tmp_path):
    target = tmp_path / "x.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with writer.staged(target, "--x") as tmp:
            tmp.write_text("half")
            raise RuntimeError("the caller failed")
    assert sorted(os.listdir(tmp_path)) == ["x.json"] and target.read_text() == "old"


def test_a_killed_runs_staging_folder_is_cleared_only_when_it_holds_files(place):
    dest = place / "out" / "walls"
    package = deb(place / "in" / "mate.deb")
    assert fetch(dest, package).exit_code == 0
    (dest / ".partial").mkdir()
    (dest / ".partial" / "photo0.jpg").write_bytes(b"half a photo")  # a killed run's
    assert fetch(dest, package).exit_code == 0
    assert_complete(dest, photos())
    (dest / ".partial").mkdir()
    (dest / ".partial" / "mine").mkdir()  # not something the writer stages
    before = tree_digest(place)
    one_line(fetch(dest, package), 2, ".partial holds a folder (mine)")
    assert tree_digest(place) == before


@pytest.mark.parametrize("copyright_text", [None, "Photos by me, CC-BY-4.0\n"])
def test_a_users_own_photo_folder_is_never_taken_for_an_earlier_fetch(place, copyright_text):
    """A --backgrounds folder of one's own holds photos and the LICENSES.json that lists them,
    as an earlier fetch-photos' did; without the package's copyright file it is not ours."""
    dest = place / "out" / "mine"
    dest.mkdir()
    for name, data in photos().items():
        (dest / name).write_bytes(data)
    (dest / "LICENSES.json").write_text(json.dumps(dict.fromkeys(photos(), "CC-BY-4.0")))
    if copyright_text is not None:
        (dest / "copyright").write_text(copyright_text)
    before = tree_digest(place)
    one_line(fetch(dest, deb(place / "in" / "mate.deb")), 2, "not empty")
    after = tree_digest(place)
    assert {k: v for k, v in after.items() if not k.startswith("in")} == \
        {k: v for k, v in before.items() if not k.startswith("in")}  # DEST and the rest untouched
