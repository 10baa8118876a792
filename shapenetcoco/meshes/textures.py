"""Texture files for Blender: checked, copied into the instance's work folder, or dropped with
a warning.

Every texture of every mesh format (an MTL's maps, a PLY's ``TextureFile``, a GLB's or
GLTF's images) goes through one :class:`TextureStage`. A file is used only when

- its path, after every symlink, lies inside the model folder (``MeshItem.asset_root``, or
  the mesh's folder) and is a regular file (not a FIFO, device, folder or link loop) of at
  most :data:`MAX_TEXTURE_BYTES`;
- its header says at most :data:`MAX_TEXTURE_PIXELS` pixels (read before anything is
  decoded; Pillow, or this module for OpenEXR and Radiance HDR, which Pillow cannot read);
- it decodes (PNG: chunk checksums; others: a full decode, JPEG at 1/8 scale).

Formats Blender reads (:data:`BLENDER_FORMATS`) are used byte for byte; any other format
Pillow reads (GIF, PPM, PCX, JPEG 2000, ...) is converted to PNG (the first frame of an
animation). The copy is made first and checked afterwards, so the bytes Blender reads are
the bytes that were checked. It is named ``tex_NNN.<ext>`` beside the canonical MTL
(``meshes/canonical.py``). A texture over the budget is dropped, not downscaled: the material keeps
its plain colour and the warning says so.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import stat
import struct
import warnings
from pathlib import Path

MAX_TEXTURE_PIXELS = 64_000_000
MAX_TEXTURE_BYTES = 512 << 20
MAX_MTL_BYTES = 16 << 20
# Pillow format -> extension of the copy; Blender reads these itself
BLENDER_FORMATS = {"PNG": "png", "JPEG": "jpg", "MPO": "jpg", "TGA": "tga", "BMP": "bmp", "TIFF": "tif",
                   "WEBP": "webp", "OPENEXR": "exr", "HDR": "hdr"}
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_HDR_SIZE = re.compile(rb"^([-+])([XY])\s+(\d+)\s+([-+])([XY])\s+(\d+)\s*$")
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


# ------------------------------------------------------------------------------------ images


def _exr_size(path: Path) -> tuple[int, int]:
    with open(path, "rb") as f:
        head = f.read(1 << 20)
    pos = 8
    while pos < len(head):
        end = head.index(b"\0", pos)
        name = head[pos:end]
        if not name:
            break
        tend = head.index(b"\0", end + 1)
        kind = head[end + 1:tend]
        (size,) = struct.unpack_from("<i", head, tend + 1)
        value = tend + 5
        if name == b"dataWindow" and kind == b"box2i":
            x0, y0, x1, y1 = struct.unpack_from("<4i", head, value)
            return x1 - x0 + 1, y1 - y0 + 1
        pos = value + size
    raise ValueError("no dataWindow in the OpenEXR header")


def _hdr_size(path: Path) -> tuple[int, int]:
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    lines = head.split(b"\n")
    for i, line in enumerate(lines):
        if not line.strip() and i + 1 < len(lines):
            m = _HDR_SIZE.match(lines[i + 1])
            if not m:
                break
            sizes = {m.group(2): int(m.group(3)), m.group(5): int(m.group(6))}
            return sizes[b"X"], sizes[b"Y"]
    raise ValueError("no resolution line in the Radiance header")


def inspect_image(path: Path) -> tuple[str, int, int]:
    """(format, width, height) from the header only: Pillow's format name, or OPENEXR / HDR."""
    from PIL import Image

    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(_EXR_MAGIC):
        return ("OPENEXR", *_exr_size(path))
    if head.startswith(b"#?RADIANCE") or head.startswith(b"#?RGBE"):
        return ("HDR", *_hdr_size(path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(path) as im:
                return str(im.format), im.size[0], im.size[1]
        except Image.DecompressionBombError as exc:
            found = re.search(r"\((\d+) pixels\)", str(exc))
            pixels = f"{int(found.group(1)) / 1e6:.0f} MP" if found else "too many pixels"
            raise Rejected(f"has {pixels}, over the {MAX_TEXTURE_PIXELS // 10**6} MP budget") from None


def _decode_check(path: Path, fmt: str) -> None:
    """Raise if the image data (not only its header) is broken."""
    from PIL import Image

    if fmt in ("OPENEXR", "HDR"):
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        with Image.open(path) as im:
            if fmt == "PNG":
                im.verify()
            else:
                if fmt in ("JPEG", "MPO"):
                    im.draft("RGB", (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))
                im.load()


def _convert_to_png(src: Path, dst) -> None:
    """Re-save the image ``src`` as PNG into ``dst`` (a path or a binary file)."""
    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        with Image.open(src) as im:
            im.load()
            if im.mode in ("P", "PA"):
                im = im.convert("RGBA" if im.mode == "PA" or "transparency" in im.info else "RGB")
            elif im.mode not in ("1", "L", "LA", "RGB", "RGBA", "I;16"):
                im = im.convert("RGBA" if "A" in im.getbands() else "RGB")
            im.save(dst, format="PNG")


class TextureStage:
    """Checks textures and copies the good ones into ``out`` as ``tex_NNN.<ext>``.

    ``warnings`` collects one line per dropped texture: which one, why, and what to do.
    The same file (or the same embedded bytes) is checked and copied once.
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
        self.warn(f"texture {label!r} {problem} ({where}); dropped, {KEEP}: {advice}")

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
        try:
            fmt, w, h = inspect_image(incoming)
            if w <= 0 or h <= 0:
                raise ValueError(f"size {w}x{h}")
            if w * h > MAX_TEXTURE_PIXELS:
                raise Rejected(f"is {w}x{h} ({w * h / 1e6:.0f} MP), over the {MAX_TEXTURE_PIXELS // 10**6} MP "
                               "budget")
            _decode_check(incoming, fmt)
        except Rejected as exc:
            self._discard(incoming)
            self.drop(label, str(exc), where, f"downscale it to at most {MAX_TEXTURE_PIXELS // 10**6} MP")
            return None
        except Exception as exc:  # Pillow raises many types on bad files
            self._discard(incoming)
            detail = f"{type(exc).__name__}: {exc}"[:120]
            self.drop(label, f"is unreadable ({detail})", where, "re-save it as PNG or JPEG")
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
                _convert_to_png(incoming, dst)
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
    (HDR and EXR textures are linear already and are not tinted)."""
    import numpy as np
    from PIL import Image

    from ..geometry.colour import linear_to_srgb, srgb_to_linear

    src = stage.out / name
    try:
        with Image.open(src) as im:
            im.load()
            rgba = np.asarray(im.convert("RGBA"), dtype=np.float64) / 255.0
    except Exception:
        return None
    rgba[..., :3] = linear_to_srgb(srgb_to_linear(rgba[..., :3]) * np.asarray(factor, dtype=np.float64)[:3])
    out = f"tex_{stage._count:03d}.png"
    stage._count += 1
    Image.fromarray(np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8), "RGBA").save(stage.out / out, format="PNG")
    return out
