"""Optional sharp background photographs: the nature photos of Debian's ``mate-backgrounds``.

:func:`fetch_wallpapers` downloads the package with ``apt-get download``
(nothing is installed; no root needed), unpacks it in pure Python (a
``.deb`` is an ``ar`` archive whose ``data.tar.{xz,gz,bz2}`` member holds
the files; read with :mod:`tarfile`) and copies into a folder:

* the photographs of ``/usr/share/backgrounds/mate/nature/`` (twelve JPEG
  photographs, 1280x1024 to 2560x1920: a storm over a road, dunes, a meadow,
  flowers, insects, wood, rain drops; GPL-2+, by the authors the copyright
  file names);
* ``copyright``: the package's Debian copyright file (authors, licence text);
* ``LICENSES.json``: ``{"<image file name>": "<licence>"}``, each image's
  licence parsed from the machine-readable copyright file (DEP-5: the last
  ``Files:`` paragraph whose pattern matches the image wins).

The folder is then a :class:`~.photos.PhotoFolder` (``--backgrounds
FOLDER``), whose :meth:`~.photos.PhotoFolder.describe` records the licence
count in ``dataset.json``. The GPL asks that the photos' licence and authors
travel with copies: a dataset with these backgrounds should carry
``copyright`` and say so. (Debian's ``ukui-wallpapers`` was considered: its
images are digital artwork, not photographs.)
"""

from __future__ import annotations

import fnmatch
import io
import json
import os
import shutil
import subprocess
import tarfile
import tempfile
from pathlib import Path, PurePosixPath

from ...dataset.jsonfile import JsonFileError, read_json
from .base import PHOTO_EXTENSIONS, BackgroundError
from .photos import LICENSES_FILE

__all__ = ["PACKAGE", "fetch_wallpapers", "licences_from_copyright", "read_deb_data"]

#: The Debian package fetched by :func:`fetch_wallpapers`.
PACKAGE = "mate-backgrounds"
#: Folder of the photographs inside the package.
IMAGES_DIR = "usr/share/backgrounds/mate/nature"
#: The package's copyright file.
COPYRIGHT = f"usr/share/doc/{PACKAGE}/copyright"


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


def read_deb_data(deb: Path) -> tarfile.TarFile:
    """The ``data.tar.*`` member of the ``.deb`` at ``deb``, opened with :mod:`tarfile`.

    Raises :class:`BackgroundError` (one line: what is wrong, what to do)
    when the file is not a package or its compression is not supported.
    """
    deb = Path(deb)
    try:
        raw = deb.read_bytes()
    except OSError as exc:
        raise BackgroundError(f"cannot read Debian package {deb}: {exc}") from None
    for name, body in _ar_members(raw, str(deb)):
        if name.startswith("data.tar"):
            if name.endswith(".zst"):
                raise BackgroundError(f"{deb} stores its files as {name} (zstd), which Python's tarfile cannot "
                                      "read; unpack it with `dpkg -x` and use the folder instead")
            try:
                return tarfile.open(fileobj=io.BytesIO(body), mode="r:*")
            except (tarfile.TarError, EOFError, OSError) as exc:
                raise BackgroundError(f"cannot unpack {name} of {deb}: {exc}") from None
    raise BackgroundError(f"{deb} has no data.tar member: not a Debian binary package")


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


def _complete(dest: Path) -> bool:
    try:
        table = read_json(dest / LICENSES_FILE, expect=dict)
    except JsonFileError:
        return False
    return isinstance(table, dict) and bool(table) and all((dest / k).is_file() for k in table) \
        and (dest / "copyright").is_file()


def fetch_wallpapers(dest: Path, *, deb: Path | None = None) -> Path:
    """Fetch ``mate-backgrounds``' photographs into ``dest`` as a licensed photo folder; returns ``dest``.

    Parameters
    ----------
    dest : path
        Folder (created if missing) that receives the images, ``copyright``
        and ``LICENSES.json`` (module docstring).  If it already holds a
        complete copy, nothing is downloaded.
    deb : path, optional
        An already downloaded ``mate-backgrounds_*.deb`` (~47 MB); default: ``apt-get
        download`` into a temporary folder (removed afterwards).

    Raises :class:`BackgroundError` with a one-line message (what failed and
    what to do) when apt-get is missing, the download fails, or the package
    holds no images.
    """
    dest = Path(dest).expanduser().absolute()
    if deb is None and _complete(dest):
        return dest
    with tempfile.TemporaryDirectory(prefix="mate-backgrounds-") as tmp:
        package = Path(deb) if deb is not None else _download(Path(tmp))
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
                    images[name] = member
            if not images:
                raise BackgroundError(f"{package} holds no images under /{IMAGES_DIR}: not the expected {PACKAGE}")
            if copyright_text is None:
                raise BackgroundError(f"{package} has no /{COPYRIGHT}: the images' licence is unknown")
            licences = licences_from_copyright(copyright_text, sorted(images))
            dest.mkdir(parents=True, exist_ok=True)
            table = {}
            for name, member in sorted(images.items()):
                base = PurePosixPath(name).name
                with tar.extractfile(member) as src, open(dest / base, "wb") as out:
                    shutil.copyfileobj(src, out)
                table[base] = licences[name]
    (dest / "copyright").write_text(copyright_text, encoding="utf-8")
    (dest / LICENSES_FILE).write_text(json.dumps(table, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return dest
