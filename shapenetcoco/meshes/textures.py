"""Texture files for Blender: checked, copied into the instance's work folder, or dropped with
a warning.

Every texture of every mesh format (an MTL's maps, a PLY's ``TextureFile``, a GLB's or
GLTF's images) goes through one :class:`TextureStage`. A file is used only when

- its path, after every symlink, lies inside the model folder (``MeshItem.asset_root``, or
  the mesh's folder) and is a regular file (not a FIFO, device, folder or link loop) of at
  most :data:`MAX_TEXTURE_BYTES`;
- its header says at most :data:`MAX_TEXTURE_PIXELS` pixels (read before anything is
  decoded; an OpenEXR file also at most :data:`MAX_EXR_SAMPLES` over all its parts and
  channels);
- it decodes in full, every format alike (``meshes/images.py``: Pillow's formats by Pillow,
  OpenEXR by the OpenEXR library in a child process, Radiance HDR scanline by scanline).

Formats Blender reads (:data:`BLENDER_FORMATS`) are used byte for byte; any other format
Pillow reads (GIF, PPM, PCX, JPEG 2000, ...) is converted to PNG (the first frame of an
animation). The copy is made first and checked afterwards, so the bytes Blender reads are
the bytes that were checked. It is named ``tex_NNN.<ext>`` beside the canonical MTL
(``meshes/canonical.py``). A texture over the budget is dropped, not downscaled: the material keeps
its plain colour and the warning says so.

Memory: the driver holds at most two decoded images per texture step, as 8-bit samples
(:func:`tint` maps each channel through a 256-entry table, :func:`images.tint_tables`, instead
of computing in floats); an EXR is decoded in its child process, a Radiance HDR one
scanline at a time.

Warnings: :attr:`TextureStage.warnings` holds one line per dropped texture (the manifest line
records them all); :func:`group_warnings` folds the lines of one problem into one line for the
terminal (``27 textures dropped, each is missing: 'a.png' (...), ... and 24 more``).
"""

from __future__ import annotations

import errno
import hashlib
import os
import stat
import warnings
from pathlib import Path

from . import images

MAX_TEXTURE_PIXELS = 64_000_000
MAX_TEXTURE_BYTES = 512 << 20
MAX_MTL_BYTES = 16 << 20
#: An OpenEXR texture's samples over all its parts and channels (RGBA at the pixel budget)
MAX_EXR_SAMPLES = 4 * MAX_TEXTURE_PIXELS
#: Dropped textures of one problem that a grouped warning names as examples
GROUP_EXAMPLES = 3
# Pillow format -> extension of the copy; Blender reads these itself
BLENDER_FORMATS = {"PNG": "png", "JPEG": "jpg", "MPO": "jpg", "TGA": "tga", "BMP": "bmp", "TIFF": "tif",
                   "WEBP": "webp", "OPENEXR": "exr", "HDR": "hdr"}
KEEP = "the material keeps its plain colour"


class Rejected(Exception):
    """A file that must not be read; the text says why (it follows the file's name)."""


def describe_mode(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "is a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "is a device file"
    if stat.S_ISFIFO(mode):
        return "is a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "is a socket"
    return "is not a regular file"


def inside(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def open_contained(path: str | Path, root: str | Path, limit: int) -> tuple[int, os.stat_result]:
    """An open read-only descriptor of ``path``, which must resolve inside ``root`` to a regular
    file of at most ``limit`` bytes; :class:`Rejected` otherwise. Never blocks on a FIFO."""
    root = os.path.realpath(root)
    try:
        real = os.path.realpath(path)
    except (OSError, ValueError) as exc:
        raise Rejected(f"is not a usable path ({exc})") from None
    if not inside(real, root):
        where = "" if real == os.path.normpath(os.path.abspath(path)) else f" (it resolves to {real})"
        raise Rejected(f"lies outside the model folder {root}{where}")
    try:
        st = os.stat(real)
    except FileNotFoundError:
        raise Rejected("is missing" + (" (a broken link)" if os.path.islink(path) else "")) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise Rejected("is a symlink loop") from None
        raise Rejected(f"cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise Rejected(describe_mode(st.st_mode))
    if st.st_size > limit:
        raise Rejected(f"is {st.st_size / 2**20:.0f} MiB, over the {limit >> 20} MiB limit")
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(real, flags)
    except OSError as exc:
        raise Rejected(f"cannot be opened ({exc.strerror})") from None
    now = os.fstat(fd)
    if not stat.S_ISREG(now.st_mode) or (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
        os.close(fd)
        raise Rejected("changed while it was checked")
    return fd, now


def read_contained(path: str | Path, root: str | Path, limit: int) -> bytes:
    """The bytes of ``path`` under the rules of :func:`open_contained` (at most ``limit``)."""
    fd, _ = open_contained(path, root, limit)
    with os.fdopen(fd, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise Rejected(f"is over the {limit >> 20} MiB limit")
    return data


def inspect_image(path: Path) -> tuple[str, int, int]:
    """(format, width, height) from the header only: Pillow's format name, or OPENEXR / HDR
    (:func:`images.inspect`); :class:`Rejected` where Pillow refuses it as over the budget."""
    try:
        return images.inspect(path, MAX_TEXTURE_PIXELS)
    except images.OverBudget as exc:
        raise Rejected(str(exc)) from None


class Dropped(str):
    """The warning line about one dropped texture (a ``str``, as recorded), with its parts:
    ``label`` (the name as written), ``problem``, ``where`` (the material) and ``advice``, so
    that :func:`group_warnings` can fold the lines of one problem into one."""

    label: str
    problem: str
    where: str
    advice: str

    def __new__(cls, label: str, problem: str, where: str, advice: str) -> "Dropped":
        line = super().__new__(cls, f"texture {label!r} {problem} ({where}); dropped, {KEEP}: {advice}")
        line.label, line.problem, line.where, line.advice = label, problem, where, advice
        return line

    def __reduce__(self):
        return Dropped, (self.label, self.problem, self.where, self.advice)


def group_warnings(lines, examples: int = GROUP_EXAMPLES) -> list[str]:
    """``lines`` (a mesh's warnings) for the terminal: the :class:`Dropped` lines of one problem
    and advice (27 missing textures) become one line, in the place of the first, with the count
    and the first ``examples`` of them; every other line is kept as it is. The record (the
    manifest line) keeps ``lines`` whole; the grouped line says so."""
    groups: dict[tuple[str, str], list[Dropped]] = {}
    for line in lines:
        if isinstance(line, Dropped):
            groups.setdefault((line.problem, line.advice), []).append(line)
    out = []
    for line in lines:
        group = groups.get((line.problem, line.advice)) if isinstance(line, Dropped) else None
        if group is None or len(group) == 1:
            out.append(line)
        elif group[0] is line:
            named = ", ".join(f"{d.label!r} ({d.where})" for d in group[:examples])
            more = f" and {len(group) - examples} more" if len(group) > examples else ""
            out.append(f"{len(group)} textures dropped, each {line.problem}: {named}{more} (the manifest line "
                       f"names each); the materials keep their plain colour: {line.advice}")
    return out


class TextureStage:
    """Checks textures and copies the good ones into ``out`` as ``tex_NNN.<ext>``.

    ``warnings`` collects one line per dropped texture (a :class:`Dropped`: which one, why,
    and what to do) and the callers' other lines; :func:`group_warnings` folds them for the
    terminal. The same file (or the same embedded bytes) is checked and copied once.
    """

    def __init__(self, root: Path, out: Path):
        self.root = os.path.realpath(root)
        self.out = Path(out)
        self.warnings: list[str] = []
        self._done: dict[object, str | None] = {}
        self._count = 0
        self._written: set[Path] = set()  # every file this stage made: the only ones it removes

    def _new_file(self, name: str):
        """Create ``out/name`` for writing; it must not exist (nothing of anyone else's is
        overwritten) and is recorded as this stage's."""
        path = self.out / name
        handle = open(path, "xb")
        self._written.add(path)
        return handle

    def _discard(self, path: Path) -> None:
        """Remove ``path`` if this stage made it."""
        if path in self._written:
            path.unlink(missing_ok=True)
            self._written.discard(path)

    def warn(self, text: str) -> None:
        if text not in self.warnings:
            self.warnings.append(text)

    def drop(self, label: str, problem: str, where: str, advice: str) -> None:
        self.warn(Dropped(label, problem, where, advice))

    def from_file(self, label: str, path: str | Path, where: str) -> str | None:
        """The staged name of the texture file ``path`` (``label``: its name as written)."""
        try:
            fd, st = open_contained(path, self.root, MAX_TEXTURE_BYTES)
        except Rejected as exc:
            text = str(exc)
            advice = ("copy the image into the model folder" if "outside" in text else
                      "put the image in the model folder or fix the reference" if "missing" in text else
                      "replace it with an image file")
            self.drop(label, text, where, advice)
            return None
        key = (st.st_dev, st.st_ino)
        if key in self._done:
            os.close(fd)
            return self._done[key]
        incoming = self.out / f".incoming_{self._count:03d}"
        self.out.mkdir(parents=True, exist_ok=True)
        with os.fdopen(fd, "rb") as src, self._new_file(incoming.name) as dst:
            copied = 0
            while chunk := src.read(1 << 20):
                copied += len(chunk)
                if copied > MAX_TEXTURE_BYTES:
                    break
                dst.write(chunk)
        if copied > MAX_TEXTURE_BYTES:
            self._discard(incoming)
            self.drop(label, f"grew over {MAX_TEXTURE_BYTES >> 20} MiB while read", where, "replace it")
            result = None
        else:
            result = self._admit(incoming, label, where)
        self._done[key] = result
        return result

    def from_bytes(self, label: str, data: bytes, where: str) -> str | None:
        """The staged name of an embedded image (a GLB buffer view, a data URI, a file read)."""
        key = hashlib.sha256(data).hexdigest()
        if key in self._done:
            return self._done[key]
        if len(data) > MAX_TEXTURE_BYTES:
            self.drop(label, f"is {len(data) >> 20} MiB, over the {MAX_TEXTURE_BYTES >> 20} MiB limit", where,
                      "store a smaller image")
            self._done[key] = None
            return None
        self.out.mkdir(parents=True, exist_ok=True)
        incoming = self.out / f".incoming_{self._count:03d}"
        with self._new_file(incoming.name) as dst:
            dst.write(data)
        self._done[key] = result = self._admit(incoming, label, where)
        return result

    def _admit(self, incoming: Path, label: str, where: str) -> str | None:
        """Check the copy ``incoming``; rename it (or its PNG conversion) to its final name."""
        fmt = None
        try:
            fmt, w, h = inspect_image(incoming)
            if w <= 0 or h <= 0:
                raise ValueError(f"size {w}x{h}")
            if w * h > MAX_TEXTURE_PIXELS:
                raise Rejected(f"is {w}x{h} ({w * h / 1e6:.0f} MP), over the {MAX_TEXTURE_PIXELS // 10**6} MP "
                               "budget")
            images.decode_check(incoming, fmt, MAX_TEXTURE_PIXELS, MAX_EXR_SAMPLES)
        except (Rejected, images.OverBudget) as exc:
            self._discard(incoming)
            self.drop(label, str(exc), where, f"downscale it to at most {MAX_TEXTURE_PIXELS // 10**6} MP")
            return None
        except Exception as exc:  # Pillow raises many types on bad files
            self._discard(incoming)
            detail = (str(exc) if isinstance(exc, images.Undecodable) else f"{type(exc).__name__}: {exc}")[:160]
            linear = fmt in ("OPENEXR", "HDR")
            self.drop(label, f"is unreadable ({detail})", where,
                      "re-save it as OpenEXR" if linear else "re-save it as PNG or JPEG")
            return None
        name = f"tex_{self._count:03d}.{BLENDER_FORMATS.get(fmt, 'png')}"
        self._count += 1
        if (self.out / name).exists() or (self.out / name).is_symlink():
            raise FileExistsError(f"{self.out / name} exists: the stage's folder must start empty")
        if fmt in BLENDER_FORMATS:
            os.replace(incoming, self.out / name)
            self._written.discard(incoming)
            self._written.add(self.out / name)
            return name
        try:
            with self._new_file(name) as dst:
                images.convert_to_png(incoming, dst)
        except Exception as exc:
            self._discard(self.out / name)
            self.drop(label, f"is {fmt}, which Blender does not read, and could not be converted to PNG "
                      f"({type(exc).__name__})", where, "re-save it as PNG")
            return None
        finally:
            self._discard(incoming)
        return name


def tint(stage: TextureStage, name: str, factor) -> str | None:
    """A PNG copy of the staged texture ``name`` multiplied by the linear RGB ``factor``
    (glTF's base colour factor times texture: the texture is sRGB-encoded, the product is
    formed in linear light and encoded again; alpha kept). None where it cannot be read
    (HDR and EXR textures are linear already and are not tinted).

    Memory: the decoded texture and its product, one byte a sample each (Pillow keeps RGB as
    4 bytes a pixel): at most twice 256 MB at the 64 MP budget."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(stage.out / name) as im:
                im.load()
                product = images.tinted(im, images.tint_tables(factor))
    except Exception:
        return None
    out = f"tex_{stage._count:03d}.png"
    stage._count += 1
    with stage._new_file(out) as dst:
        product.save(dst, format="PNG", compress_level=1)
    return out
