"""preview: contact sheets, dataset grids, PLY and HTML exports of real renders; bad input.

Two tiny datasets are rendered once per session with the real pipeline (coco
preset with 20 views, plain preset with its 5), at 96x72. Panels are checked
pixel by pixel against the source maps at the boxes the layout names; the HTML
viewer is opened in headless Chromium (Debian's package, installed if missing).
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from PIL import Image

from shapenetcoco.cli import main
from shapenetcoco.dataset.exr import read_channels

ROOT = Path(__file__).resolve().parent.parent
W, H = 96, 72
SMALL = ["--width", str(W), "--height", str(H), "--samples", "4", "--no-progress"]
PREFIX = "shapenetcoco preview: error: "


def generate(out: Path, *args) -> Path:
    proc = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "generate", str(out), *args, *SMALL],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="session")
def coco(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("pv") / "coco", "--categories", "cars,chairs", "--limit", "1",
                    "--views", "20", "--seed", "1")


@pytest.fixture(scope="session")
def plain(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("pv") / "plain", "--variant", "plain", "--categories",
                    "cars,airplanes", "--limit", "1", "--seed", "2")


def records(ds: Path) -> list[dict]:
    return [json.loads(line) for line in (ds / "manifest.jsonl").read_text().splitlines() if line.strip()]


def instance(ds: Path, category: str = "cars") -> Path:
    r = next(r for r in records(ds) if r["category"] == category)
    return ds / r["split"] / r["synset"] / r["model_id"]


def preview(*args):
    """Run ``shapenetcoco preview`` in-process; returns click's Result (stdout / stderr apart)."""
    return CliRunner().invoke(main, ["preview", *map(str, args)], catch_exceptions=False)


def ok(*args):
    result = preview(*args)
    assert result.exit_code == 0, result.stderr
    return result


def png(path: Path) -> np.ndarray:
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


def crop(image: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    return image[y0:y1, x0:x1]


def nearest(array: np.ndarray, size) -> np.ndarray:
    """What a map panel must hold: Pillow's NEAREST resampling of the source."""
    if array.dtype == np.float32:
        return np.asarray(Image.fromarray(array, mode="F").resize(size, Image.Resampling.NEAREST))
    return np.asarray(Image.fromarray(array).resize(size, Image.Resampling.NEAREST))


def sheet(folder: Path, tmp_path: Path, name: str, *args) -> tuple[np.ndarray, dict]:
    out, lay = tmp_path / f"{name}.png", tmp_path / f"{name}.json"
    ok(folder, "-o", out, "--layout", lay, *args)
    return png(out), json.loads(lay.read_text())


def panel(layout: dict, view: int, name: str) -> dict:
    found = [p for p in layout["panels"] if p["view"] == view and p["name"] == name]
    assert len(found) == 1, (view, name)
    return found[0]


def has_text(image: np.ndarray, box) -> bool:
    """Dark glyph pixels inside ``box`` on the white sheet."""
    region = crop(image, box)
    return region.size > 0 and (region.min(axis=-1) < 110).sum() >= 10


# ---------------------------------------------------------------- contact sheets


COLUMNS = ["rgb", "nocs_00", "nocs_01", "peel_01", "mask_00", "mask_01", "depth_00", "depth_01", "hits"]


def test_contact_sheet_coco_20_views(coco, tmp_path):
    folder = instance(coco)
    image, lay = sheet(folder, tmp_path, "coco")
    assert image.shape[:2] == (lay["size"][1], lay["size"][0])
    tw, th = lay["tile"]
    assert (tw, th) == (192, 144) and tw * H == th * W  # default width, native aspect
    assert lay["rows"] == list(range(20)) and len(lay["panels"]) == 20 * len(COLUMNS)

    # one row per view, one column per map, in order, none overlapping, header labels above
    xs = {c: {panel(lay, v, c)["box"][0] for v in range(20)} for c in COLUMNS}
    assert all(len(s) == 1 for s in xs.values())
    lefts = [xs[c].pop() for c in COLUMNS]
    assert all(b - a >= tw for a, b in zip(lefts, lefts[1:]))
    tops = [panel(lay, v, "rgb")["box"][1] for v in range(20)]
    assert all(b - a >= th for a, b in zip(tops, tops[1:]))
    assert len(lay["headers"]) == 2  # the column header repeats after 10 rows
    for label in lay["labels"]:
        col = COLUMNS.index(label["column"])
        assert label["box"][0] == lefts[col] and has_text(image, label["box"])
    first_header = [l for l in lay["labels"] if l["box"][1] < tops[0]]
    assert [l["text"] for l in first_header] == ["RGB", "NOCS 00", "X-NOCS 01", "peeled colour", "mask 00",
                                                 "mask 01", "depth 00", "depth 01", "hits"]
    for row in lay["row_labels"]:
        assert row["text"] == f"view {row['view']}" and has_text(image, row["box"])
        assert row["box"][2] <= lefts[0] and row["box"][1] == panel(lay, row["view"], "rgb")["box"][1]
    assert has_text(image, lay["title"]["box"]) and "cars" in lay["title"]["text"]

    for v in (0, 7, 19):
        f = lambda kind: folder / f"frame_{v:08d}_{kind}"
        ch = read_channels(f("Layers.exr"))
        size = (tw, th)
        got = {c: crop(image, panel(lay, v, c)["box"]) for c in COLUMNS}
        assert np.array_equal(got["nocs_00"], nearest(png(f("NOXRayTL_00.png")), size))
        assert np.array_equal(got["nocs_01"], nearest(png(f("NOXRayTL_01.png")), size))
        assert not np.array_equal(got["nocs_00"], nearest(png(f("NOXRayTL_01.png")), size))
        rgb = np.asarray(Image.fromarray(png(f("Color_00.png"))).resize(size, Image.Resampling.LANCZOS))
        assert np.array_equal(got["rgb"], rgb)
        peel = np.asarray(Image.fromarray(png(f("Color_01.png"))).resize(size, Image.Resampling.LANCZOS))
        assert np.array_equal(got["peel_01"], peel)
        for layer in ("00", "01"):
            mask = nearest(ch[f"mask_{layer}.Y"], size) > 0.5
            assert np.array_equal(got[f"mask_{layer}"], np.repeat((255 * mask).astype(np.uint8)[..., None], 3, -1))
            # depth: white off the object, colours ordered by depth within the view's range (the bar's labels)
            bar = next(b for b in lay["scale_bars"] if b["view"] == v)
            m0, m1 = ch["mask_00.Y"] > 0.5, ch["mask_01.Y"] > 0.5
            values = np.concatenate([ch["depth_00.Z"][m0], ch["depth_01.Z"][m1]])
            assert bar["near"] == pytest.approx(values.min(), rel=1e-6)
            assert bar["far"] == pytest.approx(values.max(), rel=1e-6)
            depth = got[f"depth_{layer}"]
            assert (depth[~mask] == 255).all() and not (depth[mask] == 255).all(axis=-1).any()
            t = (nearest(ch[f"depth_{layer}.Z"], size)[mask] - bar["near"]) / (bar["far"] - bar["near"])
            # viridis: blue falls then rises, red and green rise; green is monotonic
            green = depth[mask][:, 1].astype(float)
            assert np.corrcoef(t, green)[0, 1] > 0.97
        hits = np.rint(nearest(ch["hits.Y"], size)).astype(int)
        colours = got["hits"]
        assert (colours[hits == 0] == 255).all()
        for k in np.unique(hits[hits > 0]):  # one colour per count, different counts apart
            assert len(np.unique(colours[hits == k], axis=0)) == 1
        assert len(np.unique(colours[hits > 0], axis=0)) == len(np.unique(hits[hits > 0]))

    # union point cloud of the first n views: 1, 2, 3, 5, all 20; three viewpoints each
    assert [c["n"] for c in lay["cloud_columns"]] == [1, 2, 3, 5, 20]
    assert len(lay["clouds"]) == 15 and len(lay["cloud_labels"]) == 3
    counts = [int(((ch := read_channels(folder / f"frame_{v:08d}_Layers.exr"))["mask_00.Y"] > 0.5).sum()
                  + (ch["mask_01.Y"] > 0.5).sum()) for v in range(20)]
    for column in lay["cloud_columns"]:
        assert column["points"] == sum(counts[:column["n"]]) and has_text(image, column["box"])
    assert lay["cloud_columns"][-1]["voxel_share"] == 1.0
    for key in ("voxel_share", "complete"):  # more views cover more of the shape
        values = [c[key] for c in lay["cloud_columns"]]
        assert values == sorted(values) and values[0] < 0.99 and values[-1] == 1.0, (key, values)
    for vp in {c["viewpoint"] for c in lay["clouds"]}:
        boxes = sorted((c for c in lay["clouds"] if c["viewpoint"] == vp), key=lambda c: c["n"])
        covered = [(crop(image, c["box"]) != (32, 32, 32)).any(axis=-1) for c in boxes]
        assert all(c["box"][2] - c["box"][0] == c["box"][3] - c["box"][1] for c in boxes)
        assert covered[0].mean() > 0.02
        for small, large in zip(covered, covered[1:]):  # more views never uncover a pixel
            assert not (small & ~large).any()
        assert covered[-1].sum() > covered[0].sum()


def test_sheet_size_follows_the_number_of_views(coco, tmp_path):
    folder = instance(coco, "chairs")
    sizes = {}
    for rows in ("0", "0-4", "0-11", "0-19"):
        image, lay = sheet(folder, tmp_path, f"rows{rows}", "--views", rows)
        sizes[len(lay["rows"])] = lay["size"]
        assert image.shape[:2] == (lay["size"][1], lay["size"][0])
    widths = {w for w, _ in sizes.values()}
    assert len(widths) == 1
    pitch = 144 + 8  # tile height + row gap
    assert sizes[5][1] - sizes[1][1] == 4 * pitch
    assert sizes[20][1] - sizes[12][1] == 8 * pitch
    header = sizes[12][1] - sizes[5][1] - 7 * pitch  # the repeated column header
    assert 30 < header < 100
    # selected views in the given order
    _, lay = sheet(folder, tmp_path, "pick", "--views", "7,3,0")
    assert lay["rows"] == [7, 3, 0]
    assert [r["view"] for r in lay["row_labels"]] == [7, 3, 0]
    ys = [panel(lay, v, "rgb")["box"][1] for v in (7, 3, 0)]
    assert ys == sorted(ys)


def test_contact_sheet_plain_native_size(plain, tmp_path):
    """At --tile-width equal to the image width, panels are the source maps pixel for pixel."""
    folder = instance(plain, "airplanes")
    image, lay = sheet(folder, tmp_path, "plain", "--tile-width", str(W))
    assert lay["tile"] == [W, H] and lay["rows"] == [0, 1, 2, 3, 4]
    assert [c["n"] for c in lay["cloud_columns"]] == [1, 2, 3, 5]
    for v in range(5):
        f = lambda kind: folder / f"frame_{v:08d}_{kind}"
        ch = read_channels(f("Layers.exr"))
        assert np.array_equal(crop(image, panel(lay, v, "rgb")["box"]), png(f("Color_00.png")))
        assert np.array_equal(crop(image, panel(lay, v, "peel_01")["box"]), png(f("Color_01.png")))
        assert np.array_equal(crop(image, panel(lay, v, "nocs_00")["box"]), png(f("NOXRayTL_00.png")))
        assert np.array_equal(crop(image, panel(lay, v, "nocs_01")["box"]), png(f("NOXRayTL_01.png")))
        mask = crop(image, panel(lay, v, "mask_01")["box"])[..., 0]
        assert np.array_equal(mask, np.round(255 * ch["mask_01.Y"]).astype(np.uint8))
        # the sheet sits on white; the background of the NOCS maps is white too, the panels are framed
        x0, y0, x1, y1 = panel(lay, v, "nocs_00")["box"]
        assert (image[y0 - 1, x0:x1] != 255).all(axis=-1).all()
    assert "variant plain" in lay["header"][1] and "5 views" in lay["header"][1]
    assert "camera distance 2.00 to 2.00" in lay["header"][2]  # plain: fixed distance
    assert has_text(image, lay["title"]["box"]) and lay["title"]["text"].startswith("airplanes")


# ---------------------------------------------------------------- dataset grids


@pytest.mark.parametrize("which", ["coco", "plain"])
def test_dataset_grid(which, coco, plain, tmp_path):
    ds = {"coco": coco, "plain": plain}[which]
    out, lay_path = tmp_path / "grid.png", tmp_path / "grid.json"
    ok(ds, "-o", out, "--layout", lay_path, "--n", "16", "--seed", "4")
    image, lay = png(out), json.loads(lay_path.read_text())
    assert image.shape[:2] == (lay["size"][1], lay["size"][0])
    recs = records(ds)
    assert len(lay["cells"]) == len(recs) == 2 and lay["instances"] == 2
    table = lay["counts"]["table"]
    assert table[0] == ["category", "synset", "train", "val", "test", "all"]
    for row in table[1:-1]:
        mine = [r for r in recs if r["category"] == row[0]]
        assert row[1] == mine[0]["synset"]
        assert [int(x) for x in row[2:5]] == [sum(r["split"] == s for r in mine) for s in ("train", "val", "test")]
    assert table[-1][-1] == "2" and has_text(image, lay["counts"]["box"])
    views = 20 if which == "coco" else 5
    cover = []
    for r in recs:
        folder = ds / r["split"] / r["synset"] / r["model_id"]
        cover += [(png(folder / f"frame_{v:08d}_NOXRayTL_00.png") != 255).any(axis=-1).mean() for v in range(views)]
    assert lay["coverage"]["views"] == 2 * views
    assert lay["coverage"]["median"] == pytest.approx(np.median(cover))
    assert lay["coverage"]["max"] == pytest.approx(max(cover))
    hist = crop(image, lay["coverage"]["box"])
    assert ((hist == (49, 104, 142)).all(axis=-1)).sum() > 200  # bars drawn
    tw, th = lay["tile"]
    assert (tw, th) == (128, 96)
    for cell in lay["cells"]:
        folder = ds / cell["path"]
        assert has_text(image, cell["caption"]["box"])
        assert cell["caption"]["text"].startswith(cell["category"])
        for p in cell["panels"]:
            source = png(folder / p["source"])
            expect = (np.asarray(Image.fromarray(source).resize((tw, th), Image.Resampling.LANCZOS))
                      if p["name"] == "rgb" else nearest(source, (tw, th)))
            assert np.array_equal(crop(image, p["box"]), expect), p


def test_dataset_grid_sampling(tmp_path, plain):
    """--n picks that many instances; the same seed gives the same picture, seeds differ."""
    picks = set()
    for seed in range(6):
        out, lay_path = tmp_path / f"g{seed}.png", tmp_path / f"g{seed}.json"
        ok(plain, "-o", out, "--layout", lay_path, "--n", "1", "--seed", seed)
        cells = json.loads(lay_path.read_text())["cells"]
        assert len(cells) == 1
        picks.add((cells[0]["instance"], cells[0]["view"]))
    assert len(picks) > 1
    ok(plain, "-o", tmp_path / "again.png", "--n", "1", "--seed", "5")
    assert (tmp_path / "again.png").read_bytes() == (tmp_path / "g5.png").read_bytes()
    ok(plain, "-o", tmp_path / "two.png", "--layout", tmp_path / "two.json", "--n", "2")
    cells = json.loads((tmp_path / "two.json").read_text())["cells"]
    first, second = (c["panels"][0]["box"] for c in cells)
    assert len(cells) == 2 and second[1] == first[1]  # side by side
    assert second[0] - first[0] >= 3 * (first[2] - first[0])  # after the first cell's three panels


# ---------------------------------------------------------------- PLY and HTML


def expected_cloud(folder: Path, views: int):
    xyz, rgb, view, layer = [], [], [], []
    for v in range(views):
        ch = read_channels(folder / f"frame_{v:08d}_Layers.exr")
        for k, colour in (("00", "Color_00.png"), ("01", "Color_01.png")):
            mask = ch[f"mask_{k}.Y"] > 0.5
            xyz.append(np.stack([ch[f"nocs_{k}.{c}"][mask] for c in "RGB"], -1))
            rgb.append(png(folder / f"frame_{v:08d}_{colour}")[mask])
            view += [v] * int(mask.sum())
            layer += [int(k)] * int(mask.sum())
    return np.concatenate(xyz), np.concatenate(rgb), np.array(view), np.array(layer)


def test_ply_reads_back(coco, tmp_path):
    folder = instance(coco)
    out = tmp_path / "cloud.ply"
    result = ok(folder, "--ply", out)
    xyz, rgb, view, layer = expected_cloud(folder, 20)
    assert f"({len(xyz):,} points)" in result.stdout
    cloud = trimesh.load(str(out), process=False)
    assert isinstance(cloud, trimesh.PointCloud)
    assert len(cloud.vertices) == len(xyz) > 1000
    assert np.array_equal(np.asarray(cloud.vertices, dtype=np.float32), xyz)
    assert np.array_equal(np.asarray(cloud.colors)[:, :3], rgb)
    assert not np.array_equal(rgb, np.round(255 * np.clip(xyz, 0, 1)))  # RGB of the views, not NOCS
    header = out.read_bytes().split(b"end_header")[0].decode()
    assert "property ushort view" in header and "property uchar layer" in header
    raw = np.frombuffer(out.read_bytes()[len(header) + len("end_header\n"):],
                        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                               ("b", "u1"), ("layer", "u1"), ("view", "<u2")])
    assert np.array_equal(raw["view"], view) and np.array_equal(raw["layer"], layer)


def chromium() -> str:
    """A headless Chromium for the HTML viewer test; the tests never install one."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if not found:
        pytest.fail("the HTML viewer test needs Chromium: apt-get install chromium (README, Two commands)",
                    pytrace=False)
    return found


@pytest.fixture(scope="session")
def browser() -> str:
    return chromium()


def screenshot(browser: str, page: Path, tmp_path: Path, name: str, fragment: str = "") -> tuple[np.ndarray, str]:
    shot = tmp_path / f"{name}.png"
    proc = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={tmp_path / ('profile-' + name)}", f"--screenshot={shot}", "--dump-dom",
         "--window-size=800,600", "--virtual-time-budget=3000", page.resolve().as_uri() + fragment],
        capture_output=True, text=True, timeout=90)
    assert shot.is_file(), proc.stderr[-2000:]
    body = re.search(r"<body[^>]*>", proc.stdout)
    assert body, proc.stdout[-2000:]
    return png(shot), body.group(0)


def drawn_pixels(image: np.ndarray) -> np.ndarray:
    """Pixels below the info text that differ from the page background (#1b1d22)."""
    below = image[90:].astype(int)
    return (np.abs(below - (0x1b, 0x1d, 0x22)).sum(axis=-1) > 40)


def test_html_viewer_in_chromium(coco, tmp_path, browser):
    from shapenetcoco.viz.html import write_html
    from shapenetcoco.viz.points import Cloud

    folder = instance(coco)
    page = tmp_path / "cloud.html"
    ok(folder, "--html", page)
    text = page.read_text()
    assert not re.search(r"""(src|href)\s*=|https?://|@import|url\(""", text)  # nothing fetched
    xyz, rgb, _, _ = expected_cloud(folder, 20)
    n = int(re.search(r'data-n="(\d+)"', text).group(1))
    assert n == len(xyz)  # under --max-points: every point
    blob = re.search(r'type="application/octet-stream" data-n="\d+">([^<]*)</script>', text).group(1)
    data = base64.b64decode("".join(blob.split()))
    assert len(data) == 9 * n
    assert np.abs(np.frombuffer(data[:6 * n], "<u2").reshape(-1, 3) / 65535 - xyz).max() < 1e-4
    assert np.array_equal(np.frombuffer(data[6 * n:], np.uint8).reshape(-1, 3), rgb)

    empty = tmp_path / "empty.html"
    write_html(empty, Cloud.concat([]), "no points")
    for fragment, renderer in (("", None), ("#2d", "canvas2d")):
        image, body = screenshot(browser, page, tmp_path, f"shot{fragment[1:]}", fragment)
        assert f'data-points="{n}"' in body
        got = re.search(r'data-renderer="(\w+)"', body).group(1)
        assert got in ("webgl", "canvas2d") and (renderer is None or got == renderer)
        drawn = drawn_pixels(image)
        assert drawn.mean() > 0.03, (fragment, drawn.mean())
        ys, xs = np.nonzero(drawn)
        assert 250 < xs.mean() < 550 and 100 < ys.mean() + 90 < 500  # the object, centred
        colourful = image[90:][drawn].astype(int)
        assert (colourful.max(axis=-1) - colourful.min(axis=-1) > 40).mean() > 0.5  # NOCS colours, not grey
    image, body = screenshot(browser, empty, tmp_path, "empty")
    assert 'data-points="0"' in body and drawn_pixels(image).sum() == 0


def test_html_subsamples_to_max_points(coco, tmp_path):
    page = tmp_path / "few.html"
    result = ok(instance(coco), "--html", page, "--max-points", "500", "--seed", "3")
    assert "(500 of " in result.stdout
    assert 'data-n="500"' in page.read_text()


# ---------------------------------------------------------------- bad input


def error_line(result, code: int) -> str:
    assert result.exit_code == code, (result.exit_code, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), result.stderr
    return lines[0]


def test_not_an_instance_or_dataset(coco, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("x")
    for path, words in ((tmp_path / "empty", "neither an instance"), (tmp_path / "nothing", "does not exist"),
                        (tmp_path / "file.txt", "is a file"),
                        (next((coco / "sources").glob("*/*")), "neither an instance")):
        line = error_line(preview(path, "-o", tmp_path / "x.png"), 2)
        assert words in line and str(path) in line
    assert not (tmp_path / "x.png").exists()
    # through the installed entry point: one line on stderr, exit 2
    proc = subprocess.run([sys.executable, "-m", "shapenetcoco.cli", "preview", str(tmp_path / "empty"), "-o",
                           str(tmp_path / "x.png")], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith(PREFIX) and proc.stderr.count("\n") == 1


def test_bad_usage(coco, tmp_path):
    folder = instance(coco)
    cases = [
        ((folder,), "nothing to write"),
        ((folder, "-o", tmp_path / "a.gif"), "should end in"),
        ((folder, "-o", tmp_path / "a.png", "--views", "0,25"), "no view 25"),
        ((folder, "-o", tmp_path / "a.png", "--views", "one"), "--views"),
        ((folder, "--ply", tmp_path / "a.txt"), "--ply"),
        ((folder, "-o", tmp_path / "a.png", "--tile-width", "3"), "--tile-width"),
        ((coco, "-o", tmp_path / "a.png", "--ply", tmp_path / "a.ply"), "only for an instance"),
        ((coco, "-o", tmp_path / "a.png", "--n", "0"), "--n"),
        ((coco,), "nothing to write"),
    ]
    for args, words in cases:
        assert words in error_line(preview(*args), 2), args
    assert not list(tmp_path.iterdir())


def broken_copy(folder: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "inst" / folder.name
    shutil.copytree(folder, copy)
    return copy


@pytest.mark.parametrize("damage", ["missing_exr", "truncated_png", "garbage_exr", "bad_json", "missing_channel"])
def test_missing_or_corrupt_file(damage, plain, tmp_path):
    folder = broken_copy(instance(plain), tmp_path)
    victim = {
        "missing_exr": "frame_00000003_Layers.exr", "truncated_png": "frame_00000002_NOXRayTL_01.png",
        "garbage_exr": "frame_00000001_Layers.exr", "bad_json": "frame_00000004_Camera.json",
        "missing_channel": "frame_00000000_Layers.exr",
    }[damage]
    path = folder / victim
    if damage == "missing_exr":
        path.unlink()
    elif damage == "truncated_png":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "garbage_exr":
        path.write_bytes(b"\x76\x2f\x31\x01" + bytes(range(256)) * 4)
    elif damage == "bad_json":
        path.write_text('{"K": [[1, 0')
    else:
        from shapenetcoco.dataset.exr import write_channels

        ch = read_channels(path)
        del ch["hits.Y"]
        write_channels(path, ch)
    for args in (("-o", tmp_path / "s.png"), ("--ply", tmp_path / "s.ply"), ("--html", tmp_path / "s.html")):
        line = error_line(preview(folder, *args), 1)
        assert str(path) in line, line
        if damage == "missing_channel":
            assert "hits.Y" in line
    assert not (tmp_path / "s.png").exists() and not (tmp_path / "s.ply").exists()


def test_broken_dataset(plain, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(plain, ds, ignore=shutil.ignore_patterns(".lock"))
    lines = (ds / "manifest.jsonl").read_text().splitlines()
    (ds / "manifest.jsonl").write_text(lines[0] + "\n{not json\n" + "\n".join(lines[1:]) + "\n")
    line = error_line(preview(ds, "-o", tmp_path / "g.png"), 1)
    assert str(ds / "manifest.jsonl") in line and "line 2" in line
    # a torn last line (a killed run) is not an error
    (ds / "manifest.jsonl").write_text("\n".join(lines) + '\n{"split": "tr')
    ok(ds, "-o", tmp_path / "g.png")
    # an instance the manifest lists but whose folder is gone
    (ds / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    gone = ds / json.loads(lines[0])["split"] / json.loads(lines[0])["synset"] / json.loads(lines[0])["model_id"]
    shutil.rmtree(gone)
    line = error_line(preview(ds, "-o", tmp_path / "g2.png"), 1)
    assert str(gone) in line
    (ds / "dataset.json").write_text("{")
    line = error_line(preview(ds, "-o", tmp_path / "g3.png"), 1)
    assert str(ds / "dataset.json") in line


def test_point_renderer_nearest_wins_and_is_not_mirrored():
    from shapenetcoco.viz.points import VIEWPOINTS, camera_axes, render

    for _, direction, up in VIEWPOINTS:
        assert np.linalg.det(camera_axes(direction, up)) == pytest.approx(1.0)  # a rotation: no mirror image
    size = 64
    front = np.array([0.0, 0.0, -1.0])  # camera on the -z side (ShapeNet v2's front), +y up
    up = np.array([0.0, 1.0, 0.0])
    xyz = np.array([[0.5, 0.5, 0.2], [0.5, 0.5, 0.8]])
    colours = np.array([[255, 0, 0], [0, 0, 255]], np.uint8)
    centre = (slice(size // 2 - 1, size // 2 + 1), slice(size // 2 - 1, size // 2 + 1))
    seen = render(xyz, colours, size, front, up, shade=0.0)[centre].reshape(-1, 3)
    assert (seen == (255, 0, 0)).all(axis=-1).any() and not (seen == (0, 0, 255)).all(axis=-1).any()
    seen = render(xyz[::-1], colours[::-1], size, front, up, shade=0.0)[centre].reshape(-1, 3)
    assert (seen == (255, 0, 0)).all(axis=-1).any()  # whatever the order of the points
    seen = render(xyz, colours, size, -front, up, shade=0.0)[centre].reshape(-1, 3)
    assert (seen == (0, 0, 255)).all(axis=-1).any() and not (seen == (255, 0, 0)).all(axis=-1).any()
    # seen from the front, +y is up and +x is on the viewer's left (right-handed, looking along +z)
    image = render(np.array([[0.5, 0.95, 0.5], [0.95, 0.5, 0.5]]), colours, size, front, up, shade=0.0)
    ys, xs = np.nonzero((image == (255, 0, 0)).all(axis=-1))
    assert ys.max() < size // 4 and abs(xs.mean() - size / 2) < 2
    ys, xs = np.nonzero((image == (0, 0, 255)).all(axis=-1))
    assert xs.max() < size // 4 and abs(ys.mean() - size / 2) < 2
    assert render(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), size, front, up).max() == 32
