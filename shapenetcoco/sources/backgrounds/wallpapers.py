"""Optional sharp background photographs: the nature photos of Debian's ``mate-backgrounds``.

:func:`fetch_wallpapers` downloads the package with ``apt-get download``
(nothing is installed; no root needed), unpacks it in pure Python (a
``.deb`` is an ``ar`` archive whose ``data.tar.{xz,gz,bz2}`` member holds
the files; decompressed in full, so a damaged or truncated stream is refused,
then read with :mod:`tarfile`) and copies into a folder:

* the photographs of ``/usr/share/backgrounds/mate/nature/`` (twelve JPEG
  photographs, 1280x1024 to 2560x1920: a storm over a road, dunes, a meadow,
  flowers, insects, wood, rain drops; GPL-2+, by the authors the copyright
  file names), each decoded in full before it is written;
* ``copyright``: the package's Debian copyright file (authors, licence text);
* ``LICENSES.json``: ``{"<image file name>": "<licence>"}``, each image's
  licence parsed from the machine-readable copyright file (DEP-5: the last
  ``Files:`` paragraph whose pattern matches the image wins). It is the
  folder's record: removed before the photos are replaced, written last.

The folder is written by the contained writer (:class:`~shapenetcoco.dataset.writer.OutputFolder`):
DEST is new, empty or ours (it holds :data:`MARK`, or is a photo folder of an earlier version:
``LICENSES.json``, ``copyright`` and the photos it lists), every file is staged in
``DEST/.partial/`` and renamed into place (a link there is replaced, never written through),
and the whole package is read and checked before anything is written.

The folder is then a :class:`~.photos.PhotoFolder` (``--backgrounds
FOLDER``), whose :meth:`~.photos.PhotoFolder.describe` records the licence
count in ``dataset.json``. The GPL asks that the photos' licence and authors
travel with copies: a dataset with these backgrounds should carry
``copyright`` and say so. (Debian's ``ukui-wallpapers`` was considered: its
images are digital artwork, not photographs.)
"""

from __future__ import annotations

import bz2
import fnmatch
import gzip
import io
import json
import lzma
import os
import shutil
import stat
import subprocess
import tarfile
import tempfile
import zlib
from pathlib import Path, PurePosixPath

from ... import __version__
from ...dataset.jsonfile import JsonFileError, read_json
from ...dataset.writer import OutputFolder, describe_mode
from .base import MAX_PIXELS, PHOTO_EXTENSIONS, BackgroundError
from .photos import LICENSES_FILE

__all__ = ["PACKAGE", "fetch_wallpapers", "licences_from_copyright", "read_deb_data"]

#: The Debian package fetched by :func:`fetch_wallpapers`.
PACKAGE = "mate-backgrounds"
#: Folder of the photographs inside the package.
IMAGES_DIR = "usr/share/backgrounds/mate/nature"
#: The package's copyright file.
COPYRIGHT = f"usr/share/doc/{PACKAGE}/copyright"
#: The hidden file that makes a photo folder fetch-photos' own (written first).
MARK = ".shapenetcoco-photos"
#: Largest .deb read (the real one is about 47 MB) and largest data.tar it may unpack to.
MAX_DEB_BYTES = 512 << 20
MAX_DATA_BYTES = 1 << 30
#: What a damaged compressed stream raises, by module.
STREAM_ERRORS = (lzma.LZMAError, zlib.error, OSError, ValueError)
DECOMPRESSORS = {".xz": lzma.LZMAFile, ".lzma": lzma.LZMAFile, ".bz2": bz2.BZ2File,
                 ".gz": lambda fileobj: gzip.GzipFile(fileobj=fileobj)}


def check_deb(deb) -> Path:
    """The ``--deb`` path, checked without opening it: a regular file within the size limit
    (a FIFO or device would block a read or never end); :class:`BackgroundError` otherwise."""
    deb = Path(deb).expanduser()
    try:
        st = os.stat(deb)
    except FileNotFoundError:
        broken = " (a broken link)" if os.path.islink(deb) else ""
        raise BackgroundError(f"--deb: {deb} does not exist{broken}") from None
    except OSError as exc:
        raise BackgroundError(f"--deb: cannot read {deb}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise BackgroundError(f"--deb: {deb} {describe_mode(st.st_mode)}, not a Debian package; "
                              f"give the downloaded {PACKAGE}_*.deb file")
    if st.st_size > MAX_DEB_BYTES:
        raise BackgroundError(f"--deb: {deb} is {st.st_size >> 20} MiB, over the {MAX_DEB_BYTES >> 20} MiB "
                              f"a {PACKAGE} package may be")
    return deb


def _read_package(deb: Path) -> bytes:
    """The bytes of the checked package ``deb``, opened without blocking and read once."""
    try:
        fd = os.open(deb, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise BackgroundError(f"cannot read Debian package {deb}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise BackgroundError(f"--deb: {deb} is not a regular file, not a Debian package")
        try:
            data = f.read(min(st.st_size, MAX_DEB_BYTES) + 1)
        except OSError as exc:
            raise BackgroundError(f"cannot read Debian package {deb}: {exc.strerror}") from None
    if len(data) > st.st_size:
        raise BackgroundError(f"{deb} grew while it was read; run again once it is downloaded")
    return data


def _ar_members(data: bytes, source: str):
    """``(name, bytes)`` of the members of a System V / GNU ``ar`` archive (a ``.deb``)."""
    if not data.startswith(b"!<arch>\n"):
        raise BackgroundError(f"{source} is not a Debian package (no ar archive header)")
    pos = 8
    while pos + 60 <= len(data):
        header = data[pos:pos + 60]
        name = header[:16].decode("ascii", "replace").strip().rstrip("/")
        try:
            size = int(header[48:58].decode("ascii").strip())
        except ValueError:
            raise BackgroundError(f"{source} has a corrupt ar member header at byte {pos}") from None
        body = data[pos + 60:pos + 60 + size]
        if len(body) != size:
            raise BackgroundError(f"{source} is truncated (ar member {name!r})")
        yield name, body
        pos += 60 + size + (size & 1)



def licences_from_copyright(text: str, paths) -> dict[str, str]:
    """Licence name of each of ``paths`` under a DEP-5 (machine-readable) copyright file.

    ``paths``: package-relative POSIX paths.  A ``Files:`` paragraph matches
    a path when one of its patterns (``fnmatch``) matches the path or any of
    its trailing parts (``nature/Aqua.jpg``, ``Aqua.jpg``: the patterns name
    upstream source paths, not installed ones; ``debian/*`` is Debian's own
    packaging and never matches an installed file).  The last matching
    paragraph wins; its ``License:`` line's first line is the name.  Paths no
    paragraph matches are ``"unknown"``.
    """
    paragraphs = []
    for block in text.replace("\r\n", "\n").split("\n\n"):
        fields: dict[str, str] = {}
        key = None
        for line in block.split("\n"):
            if line[:1] in (" ", "\t"):
                if key:
                    fields[key] += "\n" + line.strip()
            elif ":" in line:
                key, value = line.split(":", 1)
                key = key.strip().lower()
                fields[key] = value.strip()
        if "files" in fields and fields.get("license"):
            patterns = fields["files"].split()
            paragraphs.append((patterns, fields["license"].split("\n", 1)[0].strip()))
    out = {}
    for p in paths:
        p = PurePosixPath(p).as_posix()
        parts = PurePosixPath(p).parts
        candidates = {"/".join(parts[i:]) for i in range(len(parts))}
        licence = "unknown"
        for patterns, name in paragraphs:
            if any(pat != "debian/*" and fnmatch.fnmatchcase(c, pat) for pat in patterns for c in candidates):
                licence = name
        out[p] = licence
    return out



def _download(workdir: Path) -> Path:
    apt = shutil.which("apt-get")
    if apt is None:
        raise BackgroundError(f"apt-get was not found: fetching {PACKAGE} needs a Debian or Ubuntu system "
                              f"(or download {PACKAGE}_*.deb elsewhere and pass it as deb=)")
    try:
        done = subprocess.run([apt, "download", PACKAGE], cwd=workdir, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise BackgroundError(f"`apt-get download {PACKAGE}` did not run: {exc}") from None
    debs = sorted(workdir.glob(f"{PACKAGE}_*.deb"))
    if done.returncode != 0 or not debs:
        lines = [ln.strip() for ln in (done.stderr or done.stdout or "").splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("E:")] or lines
        why = errors[-1] if errors else f"exit status {done.returncode}"
        raise BackgroundError(f"`apt-get download {PACKAGE}` failed ({why}); run `apt-get update` and retry, "
                              f"or pass an already downloaded .deb as deb=")
    return debs[-1]


def _decompress(name: str, body: bytes, deb: Path) -> bytes:
    """The whole uncompressed ``data.tar`` of the member ``name``: every byte of the stream is
    read, so its checksum is checked; a damaged, truncated or oversized one is refused."""
    suffix = PurePosixPath(name).suffix
    if suffix == ".zst":
        raise BackgroundError(f"{deb} stores its files as {name} (zstd), which Python's tarfile cannot "
                              "read; unpack it with `dpkg -x` and use the folder instead")
    if name == "data.tar":
        return body
    opener = DECOMPRESSORS.get(suffix)
    if opener is None:
        raise BackgroundError(f"{deb} stores its files as {name}, a compression this reader does not know; "
                              "unpack it with `dpkg -x` and use the folder instead")
    out = bytearray()
    try:
        with opener(io.BytesIO(body)) as stream:
            while chunk := stream.read(1 << 20):
                out += chunk
                if len(out) > MAX_DATA_BYTES:
                    raise BackgroundError(f"{name} of {deb} unpacks to over {MAX_DATA_BYTES >> 20} MiB: "
                                          f"not the expected {PACKAGE}")
    except EOFError:
        raise BackgroundError(f"{name} of {deb} is truncated (the compressed data ends early); "
                              "download the package again") from None
    except STREAM_ERRORS as exc:
        raise BackgroundError(f"{name} of {deb} is damaged ({exc}); download the package again") from None
    return bytes(out)


def read_deb_data(deb: Path) -> tarfile.TarFile:
    """The ``data.tar.*`` member of the ``.deb`` at ``deb``, unpacked and opened with :mod:`tarfile`.

    Raises :class:`BackgroundError` (one line: what is wrong, what to do)
    when the file is not a package, is damaged or truncated, or its compression is not supported.
    """
    deb = check_deb(deb)
    for name, body in _ar_members(_read_package(deb), str(deb)):
        if name.startswith("data.tar"):
            data = _decompress(name, body, deb)
            try:
                return tarfile.open(fileobj=io.BytesIO(data), mode="r:")
            except tarfile.TarError as exc:
                raise BackgroundError(f"cannot unpack {name} of {deb}: {exc}") from None
    raise BackgroundError(f"{deb} has no data.tar member: not a Debian binary package")


def undecodable(data: bytes) -> str | None:
    """Why the photo ``data`` cannot be used (not an image, truncated, damaged, too big), or None
    when Pillow decodes every pixel of it."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as image:
            if image.width * image.height > MAX_PIXELS:
                return f"{image.width}x{image.height} is over the {MAX_PIXELS // 1_000_000} MP budget"
            image.load()
    except (OSError, SyntaxError, ValueError, EOFError, Image.DecompressionBombError) as exc:
        return str(exc) or type(exc).__name__
    return None


def _package_contents(package: Path) -> tuple[dict[str, bytes], dict[str, str], str]:
    """``({photo name: bytes}, {photo name: licence}, copyright text)`` of the package: every
    photo decoded in full, or :class:`BackgroundError` naming the first that is not."""
    try:
        with read_deb_data(package) as tar:
            images, copyright_text = {}, None
            for member in tar.getmembers():
                name = PurePosixPath(member.name.lstrip("./")).as_posix()
                if not member.isfile():
                    continue
                parent, base = name.rsplit("/", 1) if "/" in name else ("", name)
                if name == COPYRIGHT:
                    copyright_text = tar.extractfile(member).read().decode("utf-8", "replace")
                elif (parent == IMAGES_DIR and not base.startswith(".")
                      and os.path.splitext(base)[1].lower() in PHOTO_EXTENSIONS):
                    images[name] = tar.extractfile(member).read()
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise BackgroundError(f"cannot unpack the files of {package}: {exc}; download the package again") from None
    if not images:
        raise BackgroundError(f"{package} holds no images under /{IMAGES_DIR}: not the expected {PACKAGE}")
    if copyright_text is None:
        raise BackgroundError(f"{package} has no /{COPYRIGHT}: the images' licence is unknown")
    for name, data in sorted(images.items()):
        why = undecodable(data)
        if why:
            raise BackgroundError(f"{package}: the photo /{name} cannot be decoded ({why}); the package is "
                                  "damaged: download it again")
    licences = licences_from_copyright(copyright_text, sorted(images))
    photos = {PurePosixPath(n).name: data for n, data in images.items()}
    return photos, {PurePosixPath(n).name: licences[n] for n in images}, copyright_text


def _listed(dest: Path) -> dict | None:
    """DEST's ``LICENSES.json`` when it is a regular file holding a non-empty object, else None."""
    path = dest / LICENSES_FILE
    if not os.path.isfile(path) or os.path.islink(path):
        return None
    try:
        table = read_json(path, expect=dict)
    except JsonFileError:
        return None
    return table if table and all(isinstance(k, str) for k in table) else None


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def _earlier_copy(dest: Path, names: list[str]) -> bool:
    """Whether DEST, without the mark, is a photo folder an earlier fetch-photos wrote: its
    ``LICENSES.json``, ``copyright`` and the photos that lists, nothing else."""
    table = _listed(dest)
    if table is None or not set(names) <= {LICENSES_FILE, "copyright", *table} or not _regular(dest / "copyright"):
        return False
    try:  # a user's own photo folder has a LICENSES.json too: only the package's copyright file tells
        with open(dest / "copyright", "rb") as f:
            head = f.read(4096).decode("utf-8", "replace")
    except OSError:
        return False
    return PACKAGE in head


def _complete(dest: Path) -> bool:
    """Whether DEST holds a whole copy: its record lists photos that are all regular files that
    decode, beside the copyright file."""
    table = _listed(dest)
    if table is None or not _regular(dest / "copyright"):
        return False
    for name in table:
        if "/" in name or not _regular(dest / name):
            return False
        try:
            if undecodable((dest / name).read_bytes()):
                return False
        except OSError:
            return False
    return True


def fetch_wallpapers(dest: Path, *, deb: Path | None = None) -> Path:
    """Fetch ``mate-backgrounds``' photographs into ``dest`` as a licensed photo folder; returns ``dest``.

    Parameters
    ----------
    dest : path
        Folder that receives the images, ``copyright`` and ``LICENSES.json``
        (module docstring): new (its parent must exist), empty, or one this
        function wrote.  If it already holds a complete copy and no ``deb`` is
        given, nothing is downloaded.
    deb : path, optional
        An already downloaded ``mate-backgrounds_*.deb`` (~47 MB); default: ``apt-get
        download`` into a temporary folder (removed afterwards).

    Every path is checked before any work; the package is read and each photo decoded
    before anything is written. Raises :class:`BackgroundError` or
    :class:`~shapenetcoco.dataset.writer.OutputError` (one line: what failed and what to
    do) when DEST cannot be used, apt-get is missing, the download fails, or the package is
    not a readable ``mate-backgrounds``; :class:`~shapenetcoco.errors.DiskFull` when DEST's
    disk fills (nothing half-written is left listed).
    """
    package = check_deb(deb) if deb is not None else None
    folder = OutputFolder("DEST", dest, MARK, command="shapenetcoco fetch-photos", earlier=_earlier_copy,
                          inputs=[("the package", package)],
                          mark_text=f"made by shapenetcoco {__version__} fetch-photos: its photos, copyright and "
                                    f"{LICENSES_FILE} here are replaced when it runs again\n")
    state = folder.check()
    if package is None and state == "ours" and _complete(folder.path):
        return folder.path
    with tempfile.TemporaryDirectory(prefix="mate-backgrounds-") as tmp:
        photos, licences, copyright_text = _package_contents(package or _download(Path(tmp)))
    record = json.dumps(licences, indent=1, sort_keys=True) + "\n"
    with folder:
        for name, data in sorted(photos.items()):
            folder.stage(name, data)
        folder.stage("copyright", copyright_text.encode("utf-8"))
        folder.stage(LICENSES_FILE, record.encode("utf-8"))
        folder.discard(LICENSES_FILE)  # the record goes first and comes back last
        for name in [*sorted(photos), "copyright", LICENSES_FILE]:
            folder.install(name)
    return folder.path
