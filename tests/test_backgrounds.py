"""Tests of shapenetcoco.sources.backgrounds (background images behind views)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from shapenetcoco.sources import backgrounds as bg
from shapenetcoco.sources.backgrounds import (
    BackgroundError,
    BundledPanoramas,
    PhotoFolder,
    SkimagePhotos,
    White,
    linear_to_srgb,
    open_source,
    srgb_to_linear,
)

W, H = 64, 48


def check_image(img, width=W, height=H):
    assert isinstance(img, np.ndarray)
    assert img.shape == (height, width, 3)
    assert img.dtype == np.float32
    assert np.isfinite(img).all()
    assert img.min() >= 0.0 and img.max() <= 1.0


def save_png16(path: Path, a: np.ndarray) -> None:
    """Minimal 16-bit PNG writer (grey / RGB / RGBA), a: (h, w, c) uint16."""
    h, w, c = a.shape
    raw = b"".join(b"\x00" + a[y].astype(">u2").tobytes() for y in range(h))

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    ctype = {1: 0, 3: 2, 4: 6}[c]
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def noise_rgb(seed, w=120, h=90):
    return Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8))


@pytest.fixture()
def photo_dir(tmp_path):
    d = tmp_path / "photos"
    (d / "sub" / "deeper").mkdir(parents=True)
    noise_rgb(1).save(d / "a.jpg", quality=90)
    noise_rgb(2).save(d / "sub" / "B.PNG")
    noise_rgb(3).save(d / "sub" / "deeper" / "c.webp")
    noise_rgb(4).save(d / "d.bmp")
    noise_rgb(5).save(d / "e.JPEG")
    (d / "notes.txt").write_text("not a photo")
    (d / ".hidden.jpg").write_bytes(b"junk")
    return d


# ---------------------------------------------------------------- sRGB


def test_srgb_roundtrip_and_known_values():
    x = np.linspace(0.0, 1.0, 100_001)
    assert np.max(np.abs(linear_to_srgb(srgb_to_linear(x)) - x)) < 1e-6
    assert np.max(np.abs(srgb_to_linear(linear_to_srgb(x)) - x)) < 1e-6
    x32 = x.astype(np.float32)
    assert srgb_to_linear(x32).dtype == np.float32 and linear_to_srgb(x32).dtype == np.float32
    assert np.max(np.abs(linear_to_srgb(srgb_to_linear(x32)) - x32)) < 1e-6
    assert srgb_to_linear(0.0) == 0.0 and abs(srgb_to_linear(1.0) - 1.0) < 1e-12
    assert abs(srgb_to_linear(0.5) - 0.21404114048223255) < 1e-12
    assert abs(srgb_to_linear(0.04) - 0.04 / 12.92) < 1e-15
    assert abs(linear_to_srgb(0.18) - 0.4613561295004) < 1e-9
    assert np.all(np.diff(srgb_to_linear(x)) >= 0)  # monotone
    assert srgb_to_linear(np.array([0, 255]) / 255).dtype == np.float64


# ---------------------------------------------------------------- factory


def test_factory(photo_dir):
    assert isinstance(open_source(None), BundledPanoramas)
    assert isinstance(open_source("panoramas"), BundledPanoramas)
    assert isinstance(open_source("white"), White)
    assert isinstance(open_source("skimage"), SkimagePhotos)
    src = open_source(str(photo_dir))
    assert isinstance(src, PhotoFolder) and src.kind == "photos"
    assert isinstance(open_source(photo_dir), PhotoFolder)
    for bad in ("nope-not-a-kind", str(photo_dir / "missing")):
        with pytest.raises(BackgroundError, match="unknown background source"):
            open_source(bad)
    with pytest.raises(BackgroundError):
        open_source("white", coco_annotations="x.json")
    # describe() is JSON-able and reopens the source
    for s in (open_source(None), open_source("white"), open_source("skimage"), src):
        d = json.loads(json.dumps(s.describe()))
        assert d["kind"] == s.kind and d["n_images"] == len(s) >= 1
        again = open_source(d)
        assert type(again) is type(s) and again.kind == s.kind
        spec = json.loads(json.dumps(s.choose(np.random.default_rng(0), W, H)))
        np.testing.assert_array_equal(again.load(spec, W, H), s.load(spec, W, H))


def test_photo_folder_listing(photo_dir, tmp_path):
    src = PhotoFolder(photo_dir)
    assert src.files == sorted(["a.jpg", "d.bmp", "e.JPEG", "sub/B.PNG", "sub/deeper/c.webp"])
    assert src.describe() == {"kind": "photos", "root": str(photo_dir.absolute()), "n_images": 5}
    empty = tmp_path / "empty"
    (empty / "x").mkdir(parents=True)
    (empty / "x" / "readme.txt").write_text("hi")
    with pytest.raises(BackgroundError, match="no images found in"):
        PhotoFolder(empty)
    with pytest.raises(BackgroundError, match="does not exist"):
        PhotoFolder(tmp_path / "absent")


def test_listing_does_not_open_files(tmp_path):
    d = tmp_path / "many"
    for i in range(20):
        (d / f"{i:02d}").mkdir(parents=True)
        for j in range(100):
            (d / f"{i:02d}" / f"{j:03d}.jpg").write_bytes(b"")  # empty: unreadable if opened
    src = PhotoFolder(d)
    assert len(src) == 2000 and src.files[0] == "00/000.jpg" and src.files == sorted(src.files)
    spec = src.choose(np.random.default_rng(0), W, H)  # header unreadable: no crop, no error
    assert "crop" not in spec
    with pytest.raises(BackgroundError, match=spec["path"].split("/")[-1]):
        src.load(spec, W, H)


# ---------------------------------------------------------------- determinism


@pytest.mark.parametrize("kind", ["panoramas", "skimage", "photos", "white"])
def test_choose_deterministic(kind, photo_dir):
    src = open_source(photo_dir if kind == "photos" else kind)

    def specs(seed, sized=True):
        rng = np.random.default_rng(seed)
        return [src.choose(rng, W, H) if sized else src.choose(rng) for _ in range(6)]

    a, b = specs(7), specs(7)
    assert a == b
    json.dumps(a)
    if kind != "white":
        assert specs(8) != a
        # the draws do not depend on the output size being known
        keep = {"panoramas": ("path", "yaw_deg", "pitch_deg", "roll_deg", "exposure"),
                "skimage": ("path", "scale", "u", "v", "flip"), "photos": ("path", "scale", "u", "v", "flip")}[kind]
        assert [{k: s[k] for k in keep} for s in specs(7, sized=False)] == [{k: s[k] for k in keep} for s in a]
        resolved = "camera" if kind == "panoramas" else "crop"
        assert all(resolved in s for s in a)
    else:
        assert a == [{"kind": "white"}] * 6


# ---------------------------------------------------------------- loading


def test_load_white():
    src = White()
    img = src.load(src.choose(np.random.default_rng(0)), W, H)
    check_image(img)
    assert (img == 1.0).all()
    with pytest.raises(BackgroundError):
        src.load({"kind": "photos", "path": "x.jpg"}, W, H)


def test_load_skimage():
    src = SkimagePhotos()
    assert len(src) == len(bg.SKIMAGE_PHOTO_NAMES)
    assert src.describe()["kind"] == "skimage"
    rng = np.random.default_rng(1)
    for _ in range(6):
        spec = src.choose(rng, W, H)
        assert spec["kind"] == "skimage" and spec["path"] in bg.SKIMAGE_PHOTO_NAMES
        img = src.load(spec, W, H)
        check_image(img)
        assert img.std() > 0.01
    # unresolved spec (no size at choose time) loads for any size
    spec = src.choose(np.random.default_rng(2))
    check_image(src.load(spec, 33, 71), 33, 71)


def test_load_panoramas():
    from shapenetcoco.sources.backgrounds.projection import default_camera

    src = BundledPanoramas()
    d = src.describe()
    assert d["n_images"] == 8 and "city.exr" in d["names"]
    assert d["root"] == "bpy:datafiles/studiolights/world"  # portable: no path of this machine
    assert src.root.parts[-3:] == ("datafiles", "studiolights", "world")
    rng = np.random.default_rng(3)
    lum = []
    for _ in range(8):
        spec = src.choose(rng, W, H)
        assert set(spec) == {"kind", "path", "yaw_deg", "pitch_deg", "roll_deg", "exposure", "camera"}
        assert -10 <= spec["pitch_deg"] <= 15 and abs(spec["roll_deg"]) <= 5 and 0 <= spec["yaw_deg"] < 360
        assert spec["camera"] == list(default_camera(W, H, 55.0))  # no intrinsics given: 55 degrees
        assert spec["exposure"] == src.exposure(spec["path"]) > 0
        img = src.load(spec, W, H)
        check_image(img)
        assert img.max() < 1.0  # the highlight shoulder stays below 1
        lum.append(np.median(img @ np.array([0.2126, 0.7152, 0.0722], np.float32)))
    # one exposure per panorama, bounded by its highlights: darker than a median of 0.18 for bright skies
    assert 0.05 < np.median(lum) < 0.3, lum
    check_image(src.load(src.choose(rng), 40, 90), 40, 90)  # tall output, unresolved spec


def test_panorama_wrap_exposure_and_shoulder(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    from shapenetcoco.sources.backgrounds.panoramas import exposure_of

    pw, ph = 64, 32
    cols = np.broadcast_to(np.arange(pw, dtype=np.float32)[None, :] / 200.0, (ph, pw))  # below the knee
    pano = np.stack([cols, np.full((ph, pw), 0.05, np.float32), np.full((ph, pw), 0.1, np.float32)], -1)
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": np.ascontiguousarray(pano)}).write(str(tmp_path / "p.exr"))
    hot = np.zeros((ph, pw, 3), np.float32)
    hot[..., 2] = 100.0
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": hot}).write(str(tmp_path / "hot.exr"))
    src = BundledPanoramas(root=tmp_path)
    # looking along -X (yaw 180): the seam between columns 63 and 0 is the image's centre column
    spec = {"kind": "panoramas", "path": "p.exr", "yaw_deg": 180.0, "pitch_deg": 0.0, "roll_deg": 0.0,
            "exposure": 1.0, "camera": [20.0, 20.0, 19.5, 9.5]}
    img = src.load(spec, 40, 20)
    assert (img[:, :17, 0] > 0.25).all() and (img[:, 23:, 0] < 0.05).all()  # left of the seam: columns ~60
    assert img[..., 0].min() >= 0.0 and img[..., 0].max() <= 0.315 + 1e-6  # no overshoot at the seam
    np.testing.assert_allclose(img[..., 1], 0.05, atol=1e-6)  # below the knee: untouched
    np.testing.assert_allclose(img[..., 2], 0.1, atol=1e-6)
    # exposure is a plain multiplier
    np.testing.assert_allclose(src.load(dict(spec, exposure=1.5), 40, 20), 1.5 * img, atol=1e-6)
    # HDR values are compressed into [0, 1) by the shoulder, hue kept (R = G = 0)
    out = src.load(dict(spec, path="hot.exr"), 40, 20)
    t = (100.0 - 0.6) / 0.4
    np.testing.assert_allclose(out[..., 2], 0.6 + 0.4 * t / (1 + t), atol=1e-5)
    assert out.max() < 1.0 and (out[..., :2] == 0).all()
    # the exposure rule, recorded at choose time
    spec2 = src.choose(np.random.default_rng(0), 16, 8)
    assert spec2["exposure"] == exposure_of(pano if spec2["path"] == "p.exr" else hot) > 0
    with pytest.raises(BackgroundError, match="does not exist"):
        src.load({"kind": "panoramas", "path": "none.exr"}, 8, 8)
    with pytest.raises(BackgroundError):
        src.load({"kind": "panoramas", "path": "../p.exr"}, 8, 8)
    with pytest.raises(BackgroundError, match="older generator"):  # raw crops cannot be reproduced
        src.load({"kind": "panoramas", "path": "p.exr", "crop": [0, 0, 16, 8], "exposure": 1.0, "flip": False}, 8, 8)
    with pytest.raises(BackgroundError, match="camera"):
        src.load(dict(spec, camera=[0, 20, 10, 10]), 8, 8)


def test_load_photo_folder(photo_dir):
    src = PhotoFolder(photo_dir)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(15):
        spec = src.choose(rng, W, H)
        x0, y0, x1, y1 = spec["crop"]
        iw, ih = spec["image_size"]
        assert 0 <= x0 < x1 <= iw and 0 <= y0 < y1 <= ih
        assert abs((x1 - x0) / (y1 - y0) - W / H) < 1e-9
        max_w = min(iw, ih * W / H)
        assert 0.6 - 1e-9 <= (x1 - x0) / max_w <= 1.0 + 1e-9
        check_image(src.load(spec, W, H))
        seen.add(spec["path"])
    assert len(seen) >= 3


def test_photo_colour_and_flip(tmp_path):
    d = tmp_path / "p"
    d.mkdir()
    a = np.zeros((40, 60, 3), np.uint8)
    a[:, :30] = (128, 128, 128)
    a[:, 30:] = (255, 0, 0)
    Image.fromarray(a).save(d / "half.png")
    src = PhotoFolder(d)
    spec = {"kind": "photos", "path": "half.png", "crop": [0, 0, 60, 40], "flip": False}
    img = src.load(spec, 30, 20)
    np.testing.assert_allclose(img[10, 3], srgb_to_linear(128 / 255), atol=1e-4)
    np.testing.assert_allclose(img[10, -3], [1.0, 0.0, 0.0], atol=1e-4)
    np.testing.assert_array_equal(src.load(dict(spec, flip=True), 30, 20), img[:, ::-1])


def test_downsampling_in_linear_light(tmp_path):
    d = tmp_path / "p"
    d.mkdir()
    a = np.zeros((400, 600, 3), np.uint8)
    a[:, ::2] = 255  # 1-pixel black / white stripes: linear mean 0.5 (sRGB-space mean would give 0.21)
    Image.fromarray(a).save(d / "stripes.png")
    src = PhotoFolder(d)
    img = src.load({"kind": "photos", "path": "stripes.png", "crop": [0, 0, 600, 400]}, 60, 40)  # 10x: pre-reduced
    np.testing.assert_allclose(img[5:-5, 5:-5], 0.5, atol=2e-3)
    img = src.load({"kind": "photos", "path": "stripes.png", "crop": [0, 0, 600, 400]}, 300, 200)  # 2x: Lanczos only
    np.testing.assert_allclose(img[5:-5, 5:-5].mean(), 0.5, atol=2e-3)


def test_exif_rotated(tmp_path):
    d = tmp_path / "p"
    d.mkdir()
    a = np.zeros((40, 80, 3), np.uint8)  # stored 80 wide x 40 high: top red, bottom blue
    a[:20] = (255, 0, 0)
    a[20:] = (0, 0, 255)
    exif = Image.Exif()
    exif[0x0112] = 6  # display rotated 90 degrees clockwise: top -> right
    Image.fromarray(a).save(d / "rot.jpg", exif=exif.tobytes(), quality=95)
    src = PhotoFolder(d)
    spec = src.choose(np.random.default_rng(0), 40, 80)
    assert spec["image_size"] == [40, 80]
    img = src.load({"kind": "photos", "path": "rot.jpg", "crop": [0, 0, 40, 80], "flip": False}, 40, 80)
    check_image(img, 40, 80)
    assert img[40, 35, 0] > 0.8 and img[40, 35, 2] < 0.1  # right: red
    assert img[40, 4, 2] > 0.8 and img[40, 4, 0] < 0.1  # left: blue


def make_hostile(d: Path) -> dict[str, bool]:
    """Hostile files; value: True if they must load, False if they must be refused."""
    d.mkdir(parents=True, exist_ok=True)
    buf = d / "full.jpg"
    noise_rgb(9, 200, 150).save(buf, quality=90)
    data = buf.read_bytes()
    buf.unlink()
    (d / "truncated.jpg").write_bytes(data[: len(data) // 2])
    (d / "text.jpg").write_text("this is not a JPEG\n" * 20)
    (d / "empty.png").write_bytes(b"")
    Image.new("CMYK", (64, 48), (0, 255, 255, 0)).save(d / "cmyk.jpg")  # red
    save_png16(d / "rgb16.png", np.full((48, 64, 3), (65535, 32768, 0), np.uint16))
    save_png16(d / "grey16.png", np.full((48, 64, 1), 30000, np.uint16))
    Image.new("L", (64, 48), 200).save(d / "grey.png")
    Image.new("1", (64, 48), 1).save(d / "bilevel.png")
    Image.new("LA", (64, 48), (10, 0)).save(d / "grey_alpha.png")  # fully transparent -> white
    pal = Image.new("P", (64, 48), 1)
    pal.putpalette([0, 0, 0, 255, 0, 0] + [0] * (256 * 3 - 6))
    pal.paste(0, (0, 0, 32, 48))
    pal.save(d / "palette.png", transparency=0)  # left half transparent, right half red
    rgba = np.zeros((48, 64, 4), np.uint8)
    rgba[..., 1] = 255
    rgba[..., 3] = 255
    rgba[:, :32, 3] = 0
    Image.fromarray(rgba, "RGBA").save(d / "rgba.png")
    Image.new("RGB", (8, 8), (1, 2, 3)).save(d / "tiny.png")
    Image.new("RGB", (300, 300), (9, 9, 9)).save(d / "huge.png")  # over the patched budget
    return {
        "truncated.jpg": False, "text.jpg": False, "empty.png": False, "cmyk.jpg": True,
        "rgb16.png": True, "grey16.png": True, "grey.png": True, "bilevel.png": True,
        "grey_alpha.png": True, "palette.png": True, "rgba.png": True, "tiny.png": False, "huge.png": False,
    }


def test_hostile_files(tmp_path, monkeypatch):
    monkeypatch.setattr(bg.base, "MAX_PIXELS", 50_000)
    d = tmp_path / "hostile"
    expected = make_hostile(d)
    src = PhotoFolder(d)
    assert set(src.files) == set(expected)
    out = {}
    for name, ok in expected.items():
        spec = {"kind": "photos", "path": name, "scale": 1.0, "u": 0.5, "v": 0.5, "flip": False}
        if ok:
            out[name] = img = src.load(spec, 32, 24)
            check_image(img, 32, 24)
        else:
            with pytest.raises(BackgroundError, match=name.replace(".", r"\.")):
                src.load(spec, 32, 24)
    np.testing.assert_allclose(out["cmyk.jpg"][12, 16], [1, 0, 0], atol=0.02)
    np.testing.assert_allclose(out["rgb16.png"][12, 16], [1, srgb_to_linear(128 / 255), 0], atol=2e-3)
    np.testing.assert_allclose(out["grey16.png"], srgb_to_linear(30000 / 65535), atol=1e-4)
    np.testing.assert_allclose(out["grey.png"], srgb_to_linear(200 / 255), atol=1e-4)
    np.testing.assert_allclose(out["bilevel.png"], 1.0, atol=1e-4)
    np.testing.assert_allclose(out["grey_alpha.png"], 1.0, atol=1e-4)
    np.testing.assert_allclose(out["palette.png"][12, 2], [1, 1, 1], atol=1e-3)  # transparent over white
    np.testing.assert_allclose(out["palette.png"][12, -2], [1, 0, 0], atol=1e-3)
    np.testing.assert_allclose(out["rgba.png"][12, 2], [1, 1, 1], atol=1e-3)
    np.testing.assert_allclose(out["rgba.png"][12, -2], [0, 1, 0], atol=1e-3)

    # choose_loaded skips the bad files with warnings, deterministically
    all_warnings = []
    for seed in range(12):
        spec, img, warns = src.choose_loaded(np.random.default_rng(seed), 32, 24)
        assert expected[spec["path"]] and "crop" in spec
        check_image(img, 32, 24)
        assert all(any(n in w for n, ok in expected.items() if not ok) for w in warns)
        spec2, img2, warns2 = src.choose_loaded(np.random.default_rng(seed), 32, 24)
        assert spec2 == spec and warns2 == warns
        np.testing.assert_array_equal(img2, img)
        all_warnings += warns
    assert all_warnings

    bad_only = tmp_path / "bad_only"
    bad_only.mkdir()
    (bad_only / "x.jpg").write_text("nope")
    Image.new("RGB", (4, 4)).save(bad_only / "y.png")
    with pytest.raises(BackgroundError, match="no usable background"):
        PhotoFolder(bad_only).choose_loaded(np.random.default_rng(0), 32, 24, max_tries=5)


# ---------------------------------------------------------------- COCO filtering


def write_coco(path: Path, images, annotations, categories=None):
    categories = categories or [{"id": 3, "name": "car"}, {"id": 1, "name": "person"}, {"id": 8, "name": "truck"}]
    path.write_text(json.dumps({
        "images": [{"id": i, "file_name": f, "width": 120, "height": 90} for i, f in images],
        "annotations": [{"id": k, "image_id": i, "category_id": c} for k, (i, c) in enumerate(annotations)],
        "categories": categories,
    }))


@pytest.fixture()
def coco_dir(tmp_path):
    d = tmp_path / "train2017"
    d.mkdir()
    names = ["000001.jpg", "000002.jpg", "000003.jpg", "000004.jpg", "000005.jpg", "unlisted.jpg"]
    for k, n in enumerate(names):
        noise_rgb(k).save(d / n)
    ann = tmp_path / "instances_train2017.json"
    write_coco(ann, [(1, names[0]), (2, names[1]), (3, names[2]), (4, names[3]), (5, names[4])],
               [(1, 1), (2, 3), (2, 1), (3, 8), (4, 1), (4, 1)])  # 5: no annotations
    return d, ann


def test_coco_filtering(coco_dir):
    d, ann = coco_dir
    src = PhotoFolder(d, coco_annotations=ann, exclude_names=("car", "truck"))
    assert src.files == ["000001.jpg", "000004.jpg", "000005.jpg"]
    desc = src.describe()
    assert desc["n_images"] == 3 and desc["n_excluded"] == 2 and desc["n_unlisted"] == 1
    assert desc["exclude_names"] == ["car", "truck"]
    src2 = open_source(str(d), coco_annotations=ann, exclude_names=["person"])
    assert src2.files == ["000003.jpg", "000005.jpg"]  # 1, 2 and 4 show a person
    # a parent folder: matched by base name
    assert PhotoFolder(d.parent, coco_annotations=ann, exclude_names=["car"]).files == [
        "train2017/000001.jpg", "train2017/000003.jpg", "train2017/000004.jpg", "train2017/000005.jpg"]
    # reopening from the description filters the same way (lazily)
    assert open_source(desc).files == src.files


def test_coco_errors(coco_dir, tmp_path):
    d, ann = coco_dir
    with pytest.raises(BackgroundError, match="no categories named.*'lorry'"):
        PhotoFolder(d, coco_annotations=ann, exclude_names=["lorry"])
    with pytest.raises(BackgroundError, match="need coco_annotations"):
        PhotoFolder(d, exclude_names=["car"])
    everything = tmp_path / "all_cars.json"
    write_coco(everything, [(i, f"00000{i}.jpg") for i in range(1, 6)], [(i, 3) for i in range(1, 6)])
    with pytest.raises(BackgroundError, match="no images found in"):
        PhotoFolder(d, coco_annotations=everything, exclude_names=["car"])
    other_split = tmp_path / "instances_val2017.json"
    write_coco(other_split, [(1, "999.jpg")], [])
    with pytest.raises(BackgroundError, match="none of the 6 images"):
        PhotoFolder(d, coco_annotations=other_split)

    cases = {
        "not_json.json": "{ this is not json",
        "list_top.json": "[1, 2, 3]",
        "no_images.json": json.dumps({"annotations": [], "categories": []}),
        "images_dict.json": json.dumps({"images": {}, "annotations": [], "categories": []}),
        "bad_image.json": json.dumps({"images": [{"id": 1}], "annotations": [], "categories": []}),
        "bad_category.json": json.dumps({"images": [], "annotations": [], "categories": [{"id": 1}]}),
        "bad_annotation.json": json.dumps({"images": [{"id": 1, "file_name": "000001.jpg"}],
                                           "annotations": [{"image_id": 1}],
                                           "categories": [{"id": 3, "name": "car"}]}),
        "dangling.json": json.dumps({"images": [{"id": 1, "file_name": "000001.jpg"}],
                                     "annotations": [{"image_id": 7, "category_id": 3}],
                                     "categories": [{"id": 3, "name": "car"}]}),
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(BackgroundError) as info:
            PhotoFolder(d, coco_annotations=p, exclude_names=["car"])
        msg = str(info.value)
        assert str(p) in msg and ("malformed" in msg or "JSON" in msg), msg
    with pytest.raises(BackgroundError, match="does not exist"):
        PhotoFolder(d, coco_annotations=tmp_path / "missing.json")


# ---------------------------------------------------------------- no bpy import


def test_never_imports_bpy_or_skimage():
    code = (
        "import sys, numpy as np\n"
        "from shapenetcoco.sources.backgrounds import open_source\n"
        "for k in (None, 'skimage', 'white'):\n"
        "    s = open_source(k); s.load(s.choose(np.random.default_rng(0), 16, 16), 16, 16)\n"
        "bad = [m for m in ('bpy', 'skimage') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
