"""Image files checked for Blender: their size from the header, and a full decode.

:func:`inspect` reads a file's format and size from its header alone (Pillow's, or this
module's for OpenEXR and Radiance HDR, which Pillow cannot read); :func:`decode_check`
decodes all of its data, every format alike: Pillow decodes the pixels (PNG: also its chunk
checksums; JPEG at 1/8 scale, which still reads every coefficient); an OpenEXR file is read by
the OpenEXR library in a child process (every part and channel must come back whole; its
budget over all parts and channels is read from the header first, and the library's faults,
which it prints, and its memory stay in the child); a Radiance HDR's scanlines are decoded
here as Blender's reader decodes them, one scanline's bytes at a time. :func:`tint_tables`
and :func:`tinted` multiply an 8-bit image by a linear colour through one 256-entry table a
channel. ``meshes/textures.py`` applies them to every texture.
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import warnings
from pathlib import Path

#: Seconds the child process that decodes an OpenEXR texture may take
EXR_CHECK_SECONDS = 120
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_HDR_SIZE = re.compile(rb"^([-+])([XY])\s+(\d+)\s+([-+])([XY])\s+(\d+)\s*$")


def _exr_size(path: Path) -> tuple[int, int]:
    """(width, height) of the first part's ``dataWindow``, read from the OpenEXR header's bytes."""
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


def _hdr_layout(path: Path) -> tuple[int, int, int, int, int]:
    """A Radiance HDR's ``(width, height, scanlines, scanline length, data offset)`` from its
    header, found as Blender finds it: the header ends at the first empty line (``\n\n``),
    the resolution line (``-Y 512 +X 1024``: 512 scanlines of 1024 pixels) follows."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"\n\n")
    if end < 0:
        raise ValueError("no end of the Radiance header (an empty line) in its first 64 KiB")
    stop = head.find(b"\n", end + 2)
    line = head[end + 2:stop if stop >= 0 else None]
    m = _HDR_SIZE.match(line)
    if stop < 0 or not m or m.group(2) == m.group(5):
        raise ValueError(f"the Radiance resolution line {line[:40]!r} is not like '-Y 512 +X 1024'")
    sizes = {m.group(2): int(m.group(3)), m.group(5): int(m.group(6))}
    return sizes[b"X"], sizes[b"Y"], int(m.group(3)), int(m.group(6)), stop + 1


def _hdr_scanline(buf: bytes, pos: int, length: int, rle: bool) -> int:
    """Decode the scanline of ``length`` RGBE pixels at ``buf[pos:]``; its end. Run-length
    encoded (``2 2 <length>``, then each of the 4 components as runs: a count over 128 repeats
    the next byte count - 128 times, else count bytes follow) where ``rle``, else 4 bytes a
    pixel. IndexError where ``buf`` ends first, ValueError where the data contradicts itself."""
    if rle and buf[pos] == 2 and buf[pos + 1] == 2 and not buf[pos + 2] & 128:
        declared = buf[pos + 2] << 8 | buf[pos + 3]
        if declared != length:
            raise ValueError(f"declares {declared} pixels, not {length}")
        pos += 4
        for component in "RGBE":
            filled = 0
            while filled < length:
                code = buf[pos]
                if code > 128:
                    filled += code - 128
                    pos += 2
                else:
                    filled += code
                    pos += code + 1
            if filled != length:
                raise ValueError(f"its {component} runs overrun the {length} pixels")
        return pos
    import numpy as np

    end = pos + 4 * length
    if end > len(buf):
        raise IndexError(end)
    rgbe = np.frombuffer(buf, np.uint8, 4 * length, pos).reshape(length, 4)
    if ((rgbe[:, 0] == 1) & (rgbe[:, 1] == 1) & (rgbe[:, 2] == 1)).any():
        raise ValueError("uses Radiance's old run-length encoding (pixels 1 1 1 n), which is not checked")
    return end


def _hdr_decode_check(path: Path) -> None:
    """Decode every scanline of a Radiance HDR as Blender's reader does (run-length encoded
    scanlines of 8 to 32767 pixels, flat ones otherwise); :class:`Undecodable` at the first
    one that is truncated or broken. Holds one scanline's bytes at a time (at most 8 bytes a pixel)."""
    _, _, lines, length, offset = _hdr_layout(path)
    rle = 8 <= length <= 0x7FFF
    need = 4 + 8 * length  # the most a scanline may take: a run of one costs two bytes
    with open(path, "rb") as f:
        f.seek(offset)
        buf, pos, ended = b"", 0, False
        for line in range(lines):
            if len(buf) - pos < need and not ended:
                more = f.read(max(need, 1 << 20))
                ended = len(more) < max(need, 1 << 20)
                buf, pos = buf[pos:] + more, 0
            try:
                pos = _hdr_scanline(buf, pos, length, rle)
            except IndexError:
                pos = len(buf) + 1
            except ValueError as exc:
                raise Undecodable(f"scanline {line + 1} of {lines}: {exc}") from None
            if pos > len(buf):
                raise Undecodable(f"the data ends in scanline {line + 1} of {lines} (a truncated file?)")


def _hdr_size(path: Path) -> tuple[int, int]:
    """(width, height) of a Radiance HDR, from its header."""
    return _hdr_layout(path)[:2]


def inspect(path: Path, max_pixels: int) -> tuple[str, int, int]:
    """(format, width, height) from the header only: Pillow's format name, or OPENEXR / HDR.
    :class:`OverBudget` where Pillow refuses the header as a decompression bomb."""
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
            raise OverBudget(f"has {pixels}, over the {max_pixels // 10**6} MP budget") from None


class Undecodable(ValueError):
    """An image whose pixel data cannot be decoded; the text says where it breaks."""


class OverBudget(ValueError):
    """An image whose header declares more than the budget; the text says how much."""


_EXR_MARK = "shapenetcoco-exr-check: "
# Run by _exr_decode_check in a child process (argv: file, pixel budget, sample budget): the
# OpenEXR library reads every part's header, then, within the budgets, all the pixels. The
# answer is one marked JSON line on stdout: null, or [kind, text] with kind "budget" or "broken".
_EXR_CHECK = r"""
import json, sys
import OpenEXR

MARK = %r
path, max_pixels, max_samples = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])


def check():
    parts = OpenEXR.File(path, header_only=True).parts
    if not parts:
        return ["broken", "has no image parts"]
    samples, wanted = 0, []
    for i, part in enumerate(parts):
        header = part.header
        if "deep" in str(header.get("type", "")):
            return ["broken", f"part {i} holds deep data, which Blender does not read"]
        (x0, y0), (x1, y1) = header["dataWindow"]
        w, h = int(x1) - int(x0) + 1, int(y1) - int(y0) + 1
        if w < 1 or h < 1 or w * h > max_pixels:
            return ["budget", f"part {i} is {w}x{h}, over the {max_pixels // 10**6} MP budget"]
        channels = header["channels"]
        samples += sum(-(-w // max(1, c.xSampling)) * -(-h // max(1, c.ySampling)) for c in channels)
        wanted.append({c.name: (h, w) if (c.xSampling, c.ySampling) == (1, 1) else None for c in channels})
    if samples > max_samples:
        return ["budget", f"holds {samples / 1e6:.0f} M samples in its parts and channels, over the "
                f"{max_samples // 10**6} M budget"]
    read = OpenEXR.File(path, separate_channels=True, num_threads=1).parts
    if len(read) != len(parts):
        return ["broken", "its pixel data cannot be read"]
    for i, (part, want) in enumerate(zip(read, wanted)):
        got = {name: channel.pixels.shape for name, channel in part.channels.items()}
        bad = sorted(n for n, shape in want.items() if n not in got or shape not in (None, got[n]))
        if bad:
            return ["broken", f"channels {', '.join(bad)} of part {i} cannot be read"]
    return None


try:
    answer = check()
except Exception as exc:
    answer = ["broken", f"{type(exc).__name__}: {exc}"]
sys.stdout.write("\n" + MARK + json.dumps(answer) + "\n")
""" % _EXR_MARK


def _exr_decode_check(path: Path, max_pixels: int, max_samples: int) -> None:
    """Decode every part and channel of the OpenEXR file ``path`` in a child process (the
    library prints its faults and may hold a GiB while it decodes: neither reaches the
    driver): at most ``max_pixels`` a part and ``max_samples`` over all parts and channels,
    read from the header first (:class:`OverBudget`); :class:`Undecodable` where it is broken."""
    try:
        done = subprocess.run([sys.executable, "-c", _EXR_CHECK, path.name, str(max_pixels), str(max_samples)],
                              cwd=path.parent, capture_output=True, text=True, errors="replace",
                              timeout=EXR_CHECK_SECONDS)
    except subprocess.TimeoutExpired:
        raise Undecodable(f"its OpenEXR data took over {EXR_CHECK_SECONDS} s to decode") from None
    except OSError as exc:  # no interpreter to run it: said, and the texture is not used unchecked
        raise Undecodable(f"the OpenEXR check could not start ({exc.strerror or exc})") from None
    marked = [line for line in done.stdout.splitlines() if line.startswith(_EXR_MARK)]
    said = [line.removeprefix(f"{path.name}: ").strip() for line in done.stderr.splitlines() if line.strip()]
    if done.returncode != 0 or not marked:
        raise Undecodable(f"the OpenEXR check stopped (exit {done.returncode}"
                          + (f": {said[-1]}" if said else "") + ")")
    answer = json.loads(marked[-1][len(_EXR_MARK):])
    if answer is None:
        return
    kind, text = answer
    if kind == "budget":
        raise OverBudget(text)
    raise Undecodable(text + (f": {said[0]}" if said else ""))


def decode_check(path: Path, fmt: str, max_pixels: int, max_samples: int) -> None:
    """Decode all of the image's data (not only its header); raise where it is broken. Every
    format is decoded: OpenEXR in a child process (within ``max_pixels`` a part and
    ``max_samples`` in all), Radiance HDR here, the rest by Pillow (whose header the caller
    checked against the budget: :func:`inspect`)."""
    from PIL import Image

    if fmt == "OPENEXR":
        return _exr_decode_check(path, max_pixels, max_samples)
    if fmt == "HDR":
        return _hdr_decode_check(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        if fmt == "PNG":
            with Image.open(path) as im:
                im.verify()  # the chunks' checksums, which load() does not read
        with Image.open(path) as im:
            if fmt in ("JPEG", "MPO"):
                im.draft("RGB", (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))
            im.load()


def convert_to_png(src: Path, dst) -> None:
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


def tint_tables(factor) -> list[list[int]]:
    """Per channel R, G, B: the 256 8-bit sRGB codes a code becomes when multiplied by the
    linear ``factor`` (3 numbers): decoded to linear light, multiplied, encoded, rounded. A
    texture's product is its pixels looked up in these, exact to the 8-bit result of the same
    sum in floats, in one byte a sample."""
    import numpy as np

    from ..geometry.colour import linear_to_srgb, srgb_to_linear

    codes = srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0)
    return [np.round(np.clip(linear_to_srgb(codes * float(f)), 0.0, 1.0) * 255.0).astype(np.uint8).tolist()
            for f in list(factor)[:3]]


def tinted(im, tables: list[list[int]]):
    """The Pillow image ``im`` times the factor of ``tables`` (:func:`tint_tables`): mode RGB,
    or RGBA with the alpha kept where ``im`` has one; 8 bits a sample throughout."""
    from PIL import Image

    alpha = im.mode in ("LA", "RGBA", "PA") or "transparency" in im.info
    if im.mode not in (("LA", "RGBA") if alpha else ("L", "RGB")):
        im = im.convert("RGBA" if alpha else "RGB")
    if im.mode in ("RGB", "RGBA"):
        return im.point([v for table in tables for v in table] + (list(range(256)) if alpha else []))
    bands = [im.getchannel("L").point(table) for table in tables]
    return Image.merge("RGBA" if alpha else "RGB", bands + ([im.getchannel("A")] if alpha else []))
