"""Textures and background photos held to one standard: bounded, used or refused, and said.

1. Every texture format is decoded in full before it is used: an OpenEXR or Radiance HDR
   file that is truncated, scrambled, or declares more pixels than it holds is dropped with
   one warning naming the file and the material (the pixel budget read from the header first).
2. Multiplying a texture by a glTF base colour factor is an 8-bit table lookup: a texture at
   the 64 MP budget costs the driver a bounded amount of memory (measured in a child process).
3. ``--backgrounds DIR`` follows no symlinked folder and skips photo links that resolve
   outside DIR, each kind in one warning line.
4. A bad photo is printed once per run (each view's Camera.json still records its own); the
   dropped textures of one problem are printed as one line per model (the manifest names each).

Everything but the last test is pure Python; that one renders a tiny generate with Blender.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
import struct
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import run_cli
from test_json_inputs import invoke, tree_digest
from shapenetcoco.dataset import exr
from shapenetcoco.geometry.colour import linear_to_srgb, srgb_to_linear
from shapenetcoco.meshes import images, textures
from shapenetcoco.meshes.textures import Dropped, TextureStage, group_warnings, tint
from shapenetcoco.sources.backgrounds import BackgroundError, PhotoFolder
from shapenetcoco.sources.backgrounds.base import PhotoNote

ROOT = Path(__file__).resolve().parents[2]
WHERE = "material 'skin'"


# ------------------------------------------------------------------ inputs written here


def grey_exr(path: Path, channels: str = "RGB", side: int = 64) -> Path:
    """A ``side`` x ``side`` ZIP-compressed float32 EXR of a horizontal ramp in ``channels``."""
    ramp = np.tile(np.linspace(0.0, 1.0, side, dtype=np.float32), (side, 1))
    exr.write_channels(path, {c: ramp for c in channels}, compression="zip")
    return path


def declare_window(data: bytes, width: int, height: int) -> bytes:
    """``data`` (an EXR) with its data and display windows rewritten to ``width`` x ``height``."""
    out = bytearray(data)
    for name in (b"dataWindow\0box2i\0", b"displayWindow\0box2i\0"):
        at = data.index(name) + len(name) + 4
        out[at:at + 16] = struct.pack("<4i", 0, 0, width - 1, height - 1)
    return bytes(out)


def rle_runs(values: bytes) -> bytes:
    """One RGBE component of a scanline as Radiance runs (runs of 4 or more repeat a byte)."""
    out, i, n = bytearray(), 0, len(values)
    while i < n:
        j = i
        while j < n and j - i < 127 and values[j] == values[i]:
            j += 1
        if j - i >= 4:
            out += bytes([128 + j - i, values[i]])
            i = j
            continue
        j = i
        while j < n and j - i < 128 and not (j + 3 < n and len(set(values[j:j + 4])) == 1):
            j += 1
        out += bytes([j - i]) + values[i:j]
        i = j
    return bytes(out)


def radiance(rgbe: np.ndarray, rle: bool = True) -> bytes:
    """A Radiance HDR file of the ``(h, w, 4)`` uint8 RGBE pixels, run-length encoded or flat."""
    h, w, _ = rgbe.shape
    body = bytearray(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode())
    for row in rgbe:
        if rle:
            body += bytes([2, 2, w >> 8, w & 255]) + b"".join(rle_runs(row[:, c].tobytes()) for c in range(4))
        else:
            body += row.tobytes()
    return bytes(body)


def rgbe_pixels(h: int = 40, w: int = 64) -> np.ndarray:
    """Noise with a flat band (long runs) on the left, no byte 1 (no old-style run markers)."""
    pixels = np.random.default_rng(7).integers(2, 256, (h, w, 4), dtype=np.uint8)
    pixels[:, :24] = (120, 90, 60, 128)
    return pixels


def stage_one(tmp_path: Path, name: str, data: bytes) -> tuple[str | None, list[str], list[str]]:
    """Stage the texture file ``name`` holding ``data``: (staged name, warnings, staged files)."""
    model = tmp_path / "model"
    model.mkdir(exist_ok=True)
    (model / name).write_bytes(data)
    work = tmp_path / f"work_{name}"
    stage = TextureStage(model, work)
    staged = stage.from_file(name, model / name, WHERE)
    return staged, list(stage.warnings), sorted(p.name for p in work.glob("*")) if work.exists() else []


def assert_dropped(result, name: str, *needles: str) -> str:
    staged, warned, files = result
    assert staged is None and files == [], (staged, files)  # nothing left for Blender
    assert len(warned) == 1, warned
    line = warned[0]
    assert line.startswith(f"texture {name!r} ") and f"({WHERE})" in line and "dropped" in line, line
    for needle in needles:
        assert needle in line, line
    return line


# ------------------------------------------------------------------ 1. EXR and HDR decoded in full


def test_good_exr_and_hdr_textures_are_used_byte_for_byte(tmp_path):
    data = grey_exr(tmp_path / "ramp.exr").read_bytes()
    staged, warned, files = stage_one(tmp_path, "ramp.exr", data)
    assert staged == "tex_000.exr" and not warned and files == ["tex_000.exr"]
    assert (tmp_path / "work_ramp.exr" / staged).read_bytes() == data
    for name, hdr in (("runs.hdr", radiance(rgbe_pixels())), ("flat.hdr", radiance(rgbe_pixels(9, 6), rle=False))):
        staged, warned, files = stage_one(tmp_path, name, hdr)
        assert staged == "tex_000.hdr" and not warned, warned
        assert (tmp_path / f"work_{name}" / staged).read_bytes() == hdr


@pytest.mark.parametrize("variant", ["truncated", "scrambled", "declares_7000", "second_part_lost"])
def test_broken_exr_textures_are_dropped_with_one_line(tmp_path, variant):
    data = grey_exr(tmp_path / "src.exr").read_bytes()
    if variant == "truncated":
        data = data[: len(data) * 2 // 3]
    elif variant == "scrambled":  # the compressed pixels, not the header
        data = data[:-80] + bytes(b ^ 0x5A for b in data[-80:-20]) + data[-20:]
    elif variant == "declares_7000":  # 49 MP declared (inside the budget) over 64x64 of data
        data = declare_window(data, 7000, 7000)
    else:
        import OpenEXR

        window = (np.array([0, 0], np.int32), np.array([63, 63], np.int32))
        header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION, "dataWindow": window,
                  "displayWindow": window}
        ramp = np.tile(np.linspace(0, 1, 64, dtype=np.float32), (64, 1))
        parts = [OpenEXR.Part(dict(header), {"R": ramp}, name="colour"), OpenEXR.Part(dict(header), {"Y": ramp}, name="grey")]
        with OpenEXR.File(parts) as f:
            f.write(str(tmp_path / "two.exr"))
        data = (tmp_path / "two.exr").read_bytes()[:-100]  # the end of the second part is lost
    line = assert_dropped(stage_one(tmp_path, "bad.exr", data), "bad.exr", "is unreadable (", "re-save it")
    assert "Traceback" not in line


@pytest.mark.parametrize("size, channels, says", [
    ((9000, 9000), "RGB", "is 9000x9000 (81 MP), over the 64 MP budget"),
    ((7000, 7000), "RGBAYZ", "holds 294 M samples in its parts and channels, over the 256 M budget"),
])
def test_exr_budgets_are_read_from_the_header(tmp_path, size, channels, says):
    """Nothing is decoded: the window says 81 MP (the parent's header read) or six channels of
    49 MP (the child's, before it reads a pixel)."""
    data = declare_window(grey_exr(tmp_path / "src.exr", channels).read_bytes(), *size)
    assert_dropped(stage_one(tmp_path, "big.exr", data), "big.exr", says, "downscale it")


def test_a_hung_or_dying_exr_check_is_a_dropped_texture(tmp_path, monkeypatch):
    data = grey_exr(tmp_path / "src.exr").read_bytes()
    monkeypatch.setattr(images, "_EXR_CHECK", "import os; os.abort()")
    assert_dropped(stage_one(tmp_path, "a.exr", data), "a.exr", "the OpenEXR check stopped (exit -6")
    monkeypatch.setattr(images, "_EXR_CHECK", "import time; time.sleep(30)")
    monkeypatch.setattr(images, "EXR_CHECK_SECONDS", 1)
    assert_dropped(stage_one(tmp_path, "b.exr", data), "b.exr", "took over 1 s to decode")


def hdr_variant(variant: str) -> bytes:
    good = radiance(rgbe_pixels())
    if variant == "truncated":
        return good[: len(good) // 2]
    if variant == "scrambled":  # the first run count of scanline 1's R becomes a run of 72 (> 64 pixels)
        at = good.index(bytes([2, 2, 0, 64])) + 4
        return good[:at] + bytes([200]) + good[at + 1:]
    if variant == "declares_7000_rle":
        return good.replace(b"-Y 40 +X 64", b"-Y 7000 +X 7000", 1)
    if variant == "declares_7000_flat":
        return radiance(rgbe_pixels(8, 8), rle=False).replace(b"-Y 8 +X 8", b"-Y 7000 +X 7000", 1)
    if variant == "old_runs":
        pixels = rgbe_pixels(9, 6)
        pixels[4, 2, :3] = 1  # 1 1 1 n: "repeat the last pixel n times", the old encoding
        return radiance(pixels, rle=False)
    raise ValueError(variant)


@pytest.mark.parametrize("variant, says", [
    ("truncated", "the data ends in scanline 20 of 40 (a truncated file?)"),
    ("scrambled", "scanline 1 of 40: its R runs overrun the 64 pixels"),
    ("declares_7000_rle", "scanline 1 of 7000: declares 64 pixels, not 7000"),
    ("declares_7000_flat", "the data ends in scanline 1 of 7000"),
    ("old_runs", "scanline 5 of 9: uses Radiance's old run-length encoding"),
])
def test_broken_hdr_textures_are_dropped_with_one_line(tmp_path, variant, says):
    assert_dropped(stage_one(tmp_path, "sky.hdr", hdr_variant(variant)), "sky.hdr", f"is unreadable ({says}",
                   "re-save it as OpenEXR")


def test_hdr_budget_is_read_from_the_header(tmp_path):
    data = radiance(rgbe_pixels()).replace(b"-Y 40 +X 64", b"-Y 8100 +X 8100", 1)
    assert_dropped(stage_one(tmp_path, "big.hdr", data), "big.hdr", "is 8100x8100 (66 MP), over the 64 MP budget")


def test_a_png_whose_pixels_are_cut_is_dropped(tmp_path):
    """PNG chunk checksums alone pass a PNG whose compressed pixels end early; the full decode
    does not."""
    import io
    import zlib

    rows = np.random.default_rng(3).integers(0, 256, (64, 1 + 64 * 3), dtype=np.uint8)
    rows[:, 0] = 0
    pixels = zlib.compress(rows.tobytes())[:400]  # a valid chunk around a cut stream

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 64, 64, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", pixels) + chunk(b"IEND", b""))
    Image.open(io.BytesIO(png)).verify()  # the checksums hold
    assert_dropped(stage_one(tmp_path, "cut.png", png), "cut.png", "is unreadable (", "re-save it as PNG or JPEG")


def cube_obj(folder: Path, maps: dict[str, str]) -> Path:
    """A cube OBJ with UVs whose 12 faces cycle through the materials of ``maps`` (material ->
    map_Kd file name) in ``cube.mtl``."""
    corners = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    faces = [(1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6), (1, 6, 2), (3, 4, 8), (3, 8, 7),
             (1, 3, 7), (1, 7, 5), (2, 6, 8), (2, 8, 4)]
    names = list(maps)
    lines = ["mtllib cube.mtl"] + [f"v {x} {y} {z}" for x, y, z in corners] + ["vt 0 0", "vt 1 0", "vt 0 1"]
    for i in range(max(len(faces), len(names))):
        a, b, c = faces[i % len(faces)]
        lines += [f"usemtl {names[i % len(names)]}", f"f {a}/1 {b}/2 {c}/3"]
    (folder / "cube.obj").write_text("\n".join(lines) + "\n")
    (folder / "cube.mtl").write_text("".join(f"newmtl {m}\nKd 0.6 0.5 0.4\nmap_Kd {f}\n" for m, f in maps.items()))
    return folder / "cube.obj"


def test_a_broken_exr_in_an_mtl_is_named_with_its_material(tmp_path):
    from shapenetcoco.meshes import prepare
    from shapenetcoco.sources.items import MeshItem

    model = tmp_path / "model"
    model.mkdir()
    (model / "wood.exr").write_bytes(declare_window(grey_exr(tmp_path / "w.exr").read_bytes(), 7000, 7000))
    (model / "sky.hdr").write_bytes(hdr_variant("truncated"))
    grey_exr(model / "fine.exr")
    obj = cube_obj(model, {"oak": "wood.exr", "dome": "sky.hdr", "ok": "fine.exr"})
    result = prepare.prepare(MeshItem("chairs", "03001627", "cube", path=obj, asset_root=model), tmp_path / "w", None)
    wood, sky = sorted(result.warnings)[::-1]
    assert wood.startswith("texture 'wood.exr' is unreadable (") and "(material 'oak')" in wood, wood
    assert sky.startswith("texture 'sky.hdr' is unreadable (the data ends") and "(material 'dome')" in sky, sky
    mtl = (tmp_path / "w" / "mesh" / "model.mtl").read_text()
    assert mtl.count("map_Kd") == 1 and "tex_000.exr" in mtl  # only the good one reaches Blender


# ------------------------------------------------------------------ 2. bounded memory of the tint


def benchmark():
    spec = importlib.util.spec_from_file_location("texture_memory", ROOT / "benchmarks" / "texture_memory.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("mode", ["L", "RGBA"])
def test_a_texture_at_the_budget_is_tinted_in_bounded_memory(tmp_path, mode):
    """An 8000x8000 (64 MP) texture with a non-white base colour factor, prepared in a fresh
    process: its peak resident memory above what the imports hold stays under 3 x the RGBA
    uint8 size of the texture (732 MB; the source and its product, one byte a sample; before
    the tables, float64 arrays took 9.6 GB and 39 s on the 2-core machine)."""
    bench = benchmark()
    side = 8000
    assert side * side == textures.MAX_TEXTURE_PIXELS
    mesh = bench.cube_glb(tmp_path / "cube.glb", bench.grey_png(side, mode, 128))
    report = bench.measure(mesh, tmp_path / "work")
    assert report["warnings"] == [] and report["staged"] == ["tex_000.png", "tex_001.png"], report
    rgba_mb = side * side * 4 / 2**20
    assert report["peak_rss_mb"] - report["after_imports_rss_mb"] < 3 * rgba_mb, report
    with Image.open(tmp_path / "work" / "mesh" / "tex_001.png") as im:
        corner = np.asarray(im.crop((0, 0, 4, 4)))[0, 0, :3]
    expected = np.round(linear_to_srgb(srgb_to_linear(128 / 255) * np.array([0.8, 0.5, 0.3])) * 255)
    assert (corner == expected).all(), (corner, expected)


@pytest.mark.parametrize("mode", ["L", "LA", "RGB", "RGBA", "P", "1", "L+tRNS", "P+tRNS"])
def test_the_tables_equal_the_float_product(tmp_path, mode):
    """The 8-bit lookup gives exactly what the float64 product gave, per mode (transparency
    kept as alpha)."""
    rng = np.random.default_rng(11)
    noise = rng.integers(0, 256, (23, 31, 4), dtype=np.uint8)
    image = {"L": Image.fromarray(noise[..., 0]), "LA": Image.fromarray(noise[..., :2], "LA"),
             "RGB": Image.fromarray(noise[..., :3]), "RGBA": Image.fromarray(noise),
             "P": Image.fromarray(noise[..., :3]).convert("P"), "1": Image.fromarray(noise[..., 0]).convert("1"),
             "L+tRNS": Image.fromarray(noise[..., 0]), "P+tRNS": Image.fromarray(noise[..., :3]).convert("P")}[mode]
    image.save(tmp_path / "t.png", **({"transparency": int(noise[0, 0, 0]) % 200} if "tRNS" in mode else {}))
    image = Image.open(tmp_path / "t.png")
    factor = [0.83, 1.4, -0.2]
    out = tint(TextureStage(tmp_path, tmp_path), "t.png", factor)
    with Image.open(tmp_path / out) as im:
        got = np.asarray(im.convert("RGBA"))
    rgba = np.asarray(image.convert("RGBA"), dtype=np.float64) / 255.0
    rgba[..., :3] = linear_to_srgb(srgb_to_linear(rgba[..., :3]) * np.asarray(factor))
    assert np.array_equal(got, np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8))


# ------------------------------------------------------------------ 3. links in --backgrounds


def photo(path: Path, shade: int = 120, size=(64, 48)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size[1], size[0], 3), shade, np.uint8)).save(path)
    return path


def linked_photo_folder(base: Path) -> Path:
    """base/photos: two photos, a link to one of them, a link to the parent folder (which holds
    20 photos of its own), a folder link out, and three photo links out of the folder."""
    photos = base / "photos"
    photo(photos / "a.png", 100)
    photo(photos / "sub" / "b.jpg", 140)
    (photos / "again.png").symlink_to("a.png")
    (photos / "up").symlink_to("..")
    for i in range(20):
        photo(base / "elsewhere" / f"e{i:02d}.png", 10 + i)
    (photos / "sub" / "away").symlink_to(base / "elsewhere")
    for i in range(3):
        (photos / f"out{i}.png").symlink_to(base / "elsewhere" / f"e{i:02d}.png")
    return photos


def test_links_out_of_the_photo_folder_are_not_followed(tmp_path):
    photos = linked_photo_folder(tmp_path)
    with pytest.warns(UserWarning) as caught:
        source = PhotoFolder(photos)
    assert source.files == ["a.png", "again.png", "sub/b.jpg"]
    lines = [str(w.message) for w in caught]
    assert len(lines) == 2, lines
    folders, files = sorted(lines)
    assert "not following 2 symlinked folder(s) (e.g. 'sub/away')" in folders, folders
    assert f"skipped 3 photo link(s) that resolve outside it (e.g. 'out0.png' -> '{tmp_path}/elsewhere/e00.png')" \
        in files, files


def test_a_photo_swapped_for_a_link_out_after_the_scan_is_refused(tmp_path):
    photos = tmp_path / "photos"
    photo(photos / "a.png")
    source = PhotoFolder(photos)
    spec = source.choose(np.random.default_rng(0), 32, 24)
    assert source.load(spec, 32, 24).shape == (24, 32, 3)
    (photos / "a.png").unlink()
    (photos / "a.png").symlink_to(photo(tmp_path / "private.png", 7))
    with pytest.raises(BackgroundError, match=r"a.png resolves to .*private.png, outside the photo folder"):
        source.load(spec, 32, 24)


def test_generate_says_each_kind_of_link_once_and_changes_nothing(tmp_path):
    """CLI: the discovery warnings come first, one line per kind; a refusal after them (OUT
    inside the photo folder) exits 2 with one error line and writes nothing."""
    photos = linked_photo_folder(tmp_path)
    before = tree_digest(tmp_path)
    result = invoke("generate", photos / "out", "--backgrounds", photos, "--limit", "1", "--no-progress")
    assert result.exit_code == 2 and "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 3, lines
    assert "not following 2 symlinked folder(s)" in lines[0] and "skipped 3 photo link(s)" in lines[1], lines
    assert "lies inside the --backgrounds folder" in lines[2], lines
    assert tree_digest(tmp_path) == before


# ------------------------------------------------------------------ 4. said once, recorded always


def bad_photo_folder(base: Path) -> Path:
    photos = base / "photos"
    photo(photos / "good.png", 90, size=(200, 150))
    (photos / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a JPEG")
    photo(photos / "small.png", 60, size=(40, 32))  # upscaled to 96x72: a note, not a skip
    return photos


def test_a_bad_photo_is_printed_once_per_run_and_recorded_per_view(tmp_path):
    source = PhotoFolder(bad_photo_folder(tmp_path))
    rng = np.random.default_rng(5)
    recorded, printed = [], []
    for _ in range(8):  # eight views
        _, _, warned = source.choose_loaded(rng, 96, 72)
        recorded += warned
        printed += source.unreported(warned)
    photos_recorded = {w.photo for w in recorded}
    assert photos_recorded == {"broken.jpg", "small.png"}
    assert len(recorded) > len(photos_recorded)  # the same photos, several views
    assert sorted(p.split("'")[1] for p in printed) == ["broken.jpg", "small.png"], printed
    assert all("said once per image" in p for p in printed)
    assert source.unreported(recorded) == []  # the rest of the run: silent
    assert [w for w in recorded if not isinstance(w, PhotoNote)] == []
    # a new run (a new source) says them again; JSON records the same text
    assert len(PhotoFolder(tmp_path / "photos").unreported(recorded)) == 2
    assert json.loads(json.dumps(recorded)) == [str(w) for w in recorded]


def test_threads_of_one_run_print_a_photo_once(tmp_path):
    source = PhotoFolder(bad_photo_folder(tmp_path))
    note = PhotoNote("skipped background 'broken.jpg': not an image", "broken.jpg")
    printed, start = [], threading.Barrier(8)

    def build():
        start.wait()
        printed.extend(source.unreported([note] * 50))

    threads = [threading.Thread(target=build) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(printed) == 1
    copy = pickle.loads(pickle.dumps(source))  # a source still pickles (its lock does not travel)
    assert copy.unreported([note]) == [] and isinstance(pickle.loads(pickle.dumps(note)), PhotoNote)


def missing(n: int, problem: str = "is missing", advice: str = "put the image in the model folder or fix the MTL"):
    return [Dropped(f"t{i:02d}.png", problem, f"material 'm{i}'", advice) for i in range(n)]


def test_27_missing_textures_print_as_one_line():
    lines = missing(27)
    printed = group_warnings(lines)
    assert printed == ["27 textures dropped, each is missing: 't00.png' (material 'm0'), 't01.png' (material "
                       "'m1'), 't02.png' (material 'm2') and 24 more (the manifest line names each); the materials "
                       "keep their plain colour: put the image in the model folder or fix the MTL"]
    assert group_warnings(missing(1)) == missing(1)  # one is said as it was


def test_grouping_keeps_other_problems_and_their_order():
    outside = Dropped("../x.png", "lies outside the model folder /m", "material 'a'", "copy it in")
    lines = ["2 face line(s) could not be read", *missing(2), outside, *missing(3)[2:]]
    printed = group_warnings(lines)
    assert printed[0] == lines[0] and printed[2] == outside and len(printed) == 3, printed
    assert printed[1].startswith("3 textures dropped, each is missing: 't00.png' (material 'm0'), 't01.png' "
                                 "(material 'm1'), 't02.png' (material 'm2') (the manifest"), printed[1]
    assert pickle.loads(pickle.dumps(outside)).where == "material 'a'"


# ------------------------------------------------------------------ all four through a real generate


@pytest.mark.blender
def test_a_tiny_generate_says_each_problem_once_and_records_every_one(tmp_path):
    base = tmp_path / "inputs"
    meshes = base / "meshes"
    meshes.mkdir(parents=True)
    maps = {f"m{i:02d}": f"gone_{i:02d}.png" for i in range(27)}
    maps["lava"] = "lava.exr"
    cube_obj(meshes, maps)
    (meshes / "lava.exr").write_bytes(declare_window(grey_exr(tmp_path / "l.exr").read_bytes(), 7000, 7000))
    photos = bad_photo_folder(base)
    (photos / "up").symlink_to("..")
    (photos / "away.png").symlink_to(base / "outside.png")
    photo(base / "outside.png", 200)
    before = tree_digest(base)
    out = tmp_path / "out"
    result = run_cli("generate", out, "--meshes", meshes, "--category", "chairs", "--backgrounds", photos,
                     "--views", "8", "--seed", "4", "--width", "96", "--height", "72", "--samples", "1",
                     "--workers", "1", "--no-progress")
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    warned = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len([w for w in warned if "symlinked folder" in w]) == 1
    assert len([w for w in warned if "resolve outside it (e.g. 'away.png'" in w]) == 1
    gone = [w for w in warned if "gone_" in w]
    assert len(gone) == 1 and "27 textures dropped, each is missing" in gone[0], gone
    lava = [w for w in warned if "lava.exr" in w]
    assert len(lava) == 1 and "is unreadable (" in lava[0] and "(material 'lava')" in lava[0], lava
    record = json.loads((out / "manifest.jsonl").read_text())
    assert len([w for w in record["warnings"] if "is missing" in w]) == 27  # the record names each
    cameras = [json.loads(p.read_text()) for p in sorted(out.rglob("*_Camera.json"))]
    notes = [w for c in cameras for w in c["warnings"]]
    for name in ("broken.jpg", "small.png"):
        said = [w for w in warned if f"'{name}'" in w]
        kept = [w for w in notes if f"'{name}'" in w]
        assert len(said) == (1 if kept else 0) and len(kept) >= len(said), (name, said, kept)
    assert len(notes) > len([w for w in warned if "said once" in w])  # some views repeat a photo
    discovery = [w for w in warned if "background photo folder" in w]
    assert f"{len(warned) - len(discovery)} warning(s) above" in result.stderr, result.stderr
    assert tree_digest(base) == before
    assert {c["background"]["path"] for c in cameras} <= {"good.png", "small.png"}
