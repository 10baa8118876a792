"""Panorama backgrounds as a pinhole camera sees them; the ringing-free filter; exposure.

Every check here is against an independent computation (Blender's
equirectangular formulas and the camera written out again, scipy's
``map_coordinates``, neighbourhood ranges computed per pixel), so a wrong
convention, a curved projection, an overshooting filter or a blown-out
exposure fails.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from shapenetcoco.geometry.cameras import Intrinsics
from shapenetcoco.geometry.colour import LUMA, linear_to_srgb, srgb_to_linear
from shapenetcoco.sources.backgrounds import BundledPanoramas, PhotoFolder
from shapenetcoco.sources.backgrounds.projection import camera_to_panorama, project_panorama
from shapenetcoco.sources.backgrounds.resample import resize_box

# the original camera (640x480, f = 617.1, principal point (315, 242)) scaled to 160x120
SMALL = Intrinsics(160, 120, 617.1 / 4, 617.1 / 4, (315 + 0.5) / 4 - 0.5, (242 + 0.5) / 4 - 0.5)


# ---------------------------------------------------------------- independent geometry


def pano_directions(w: int, h: int, sub: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """(h, w, 3) unit directions of the panorama's pixels (Blender: col = (0.5 - atan2(y, x) / 2pi) W,
    row from the top = (0.5 - asin(z) / pi) H, pixel edges at integers)."""
    j = np.arange(w) + sub[0]
    i = np.arange(h) + sub[1]
    azimuth = (0.5 - j / w) * 2 * np.pi
    elevation = (0.5 - i / h) * np.pi
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def camera_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Columns right, down, forward in the panorama frame, built from the documented angles."""
    y, p, r = map(math.radians, (yaw, pitch, roll))
    forward = np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), math.sin(p)])
    right0 = np.array([math.sin(y), -math.cos(y), 0.0])  # level: yaw 0 looks along +X, right is -Y
    down0 = np.cross(forward, right0)
    right = math.cos(r) * right0 - math.sin(r) * down0  # positive roll raises the right side
    return np.stack([right, np.cross(forward, right), forward], axis=1)


def source_coords(w_out, h_out, fx, fy, cx, cy, R, pw, ph, du=0.0, dv=0.0):
    """Panorama centre coordinates (col, row) seen by each output pixel (h_out, w_out)."""
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    v, u = np.mgrid[0:h_out, 0:w_out].astype(np.float64)
    pix = np.stack([u + du, v + dv, np.ones_like(u)], axis=-1)
    d = (pix @ np.linalg.inv(K).T) @ R.T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    col = (0.5 - np.arctan2(d[..., 1], d[..., 0]) / (2 * np.pi)) * pw - 0.5
    row = (0.5 - np.arcsin(d[..., 2]) / np.pi) * ph - 0.5
    return np.mod(col, pw), row


def test_camera_to_panorama_convention():
    R = camera_to_panorama(0, 0, 0)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # forward: +X, the centre column
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 0, 1], atol=1e-12)  # camera up: +Z
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # right: -Y
    np.testing.assert_allclose(camera_to_panorama(90, 0, 0) @ [0, 0, 1], [0, 1, 0], atol=1e-12)  # left turn: +Y
    assert (camera_to_panorama(0, 30, 0) @ [0, 0, 1])[2] == pytest.approx(0.5)  # looks up
    assert (camera_to_panorama(0, 0, 10) @ [1, 0, 0])[2] == pytest.approx(math.sin(math.radians(10)))
    for angles in [(0, 0, 0), (37, 12, 4), (-150, -9, -5), (300, 15, 2)]:
        R = camera_to_panorama(*angles)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R, camera_matrix(*angles), atol=1e-12)


# ---------------------------------------------------------------- projection


def test_matches_independent_pinhole_sampling():
    from scipy.ndimage import map_coordinates

    pw, ph = 1024, 512
    d = pano_directions(pw, ph)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    smooth = np.stack([0.4 + 0.25 * x + 0.15 * y, 0.5 + 0.2 * z - 0.1 * x * y, 0.3 + 0.2 * y * z + 0.1 * x], -1)
    pano = smooth.astype(np.float32)
    padded = np.concatenate([pano[:, -2:], pano, pano[:, :2]], axis=1)  # wrap by hand
    for (w, h, f, cx, cy), angles in [((640, 480, 617.1, 315.0, 242.0), (37.0, 12.0, 4.0)),
                                      ((640, 480, 617.1, 315.0, 242.0), (-120.0, -8.0, -3.0)),
                                      ((160, 120, SMALL.fx, SMALL.cx, SMALL.cy), (200.0, 14.0, 0.0)),  # supersampled
                                      ((96, 64, 30.0, 47.5, 31.5), (10.0, 5.0, 1.0))]:  # 116 degrees wide
        R = camera_matrix(*angles)
        col, row = source_coords(w, h, f, f, cx, cy, R, pw, ph)
        ref = np.stack([map_coordinates(padded[..., c], [row, col + 2], order=1, mode="nearest")
                        for c in range(3)], -1)
        out = project_panorama(pano, f, f, cx, cy, w, h, camera_to_panorama(*angles))
        assert out.shape == (h, w, 3) and out.dtype == np.float32
        assert np.abs(out - ref).max() < 1 / 255, (angles, np.abs(out - ref).max())


def test_great_circle_stays_straight():
    """A sharp edge along a tilted great circle projects to a straight line, where the pinhole says."""
    pw, ph = 2048, 1024
    w, h, f, cx, cy = 640, 480, 617.1, 315.0, 242.0
    R = camera_matrix(20.0, 5.0, 3.0)
    right, down = R[:, 0], R[:, 1]
    along = math.cos(math.radians(30)) * -down + math.sin(math.radians(30)) * right  # 30 degrees off vertical
    normal = np.cross(R[:, 2], along)
    normal /= np.linalg.norm(normal)
    # the edge rendered analytically: a linear ramp 3 panorama pixels wide across the great circle
    angle = np.arcsin(np.clip(pano_directions(pw, ph) @ normal, -1, 1))
    ramp = np.clip(0.5 + angle / (3 * np.pi / ph), 0.0, 1.0).astype(np.float32)
    pano = np.repeat(ramp[..., None], 3, axis=2)
    img = project_panorama(pano, f, f, cx, cy, w, h, camera_to_panorama(20.0, 5.0, 3.0))[..., 0]
    # sub-pixel crossing of 0.5 along every row
    us, vs = [], []
    for v in range(h):
        s = img[v] - 0.5
        k = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
        assert k.size == 1, (v, k)
        k = int(k[0])
        us.append(k + s[k] / (s[k] - s[k + 1]))
        vs.append(v)
    us, vs = np.array(us), np.array(vs, dtype=np.float64)
    a, b = np.polyfit(vs, us, 1)
    print("great circle: max distance from the fitted line %.4f px" % np.abs(us - (a * vs + b)).max())
    assert np.abs(us - (a * vs + b)).max() < 0.5
    # and it is the pinhole image of the plane: n_cam . [(u - cx) / f, (v - cy) / f, 1] = 0
    n = R.T @ normal
    predicted = cx - f * (n[1] * (vs - cy) / f + n[2]) / n[0]
    assert np.abs(us - predicted).max() < 0.5
    # the right tilt (up and to the right, 30 degrees: the test sees a slanted line, curved in the panorama)
    assert abs(math.degrees(math.atan(-a)) - 30.0) < 0.5


def hard_panorama(pw=256, ph=128, seed=0) -> np.ndarray:
    """Random colour blocks (hard edges) with an HDR spot of 80 and a dark line."""
    rng = np.random.default_rng(seed)
    blocks = rng.random((ph // 8, pw // 8, 3)).astype(np.float32)
    pano = np.repeat(np.repeat(blocks, 8, axis=0), 8, axis=1)
    pano[60:63, 126:129] = 80.0
    pano[:, 140] = 0.0
    return pano


def neighbourhood_range(pano, cols, rows):
    """Per-pixel min and max over the source pixels bracketing the sample points (lists of arrays of the
    same shape): columns floor(c), floor(c)+1 (wrapping), rows floor(r), floor(r)+1 (clamped)."""
    ph, pw = pano.shape[:2]
    lo = hi = None
    for col, row in zip(cols, rows):
        for dc in (0, 1):
            for dr in (0, 1):
                v = pano[np.clip(np.floor(row).astype(int) + dr, 0, ph - 1), (np.floor(col).astype(int) + dc) % pw]
                lo = v if lo is None else np.minimum(lo, v)
                hi = v if hi is None else np.maximum(hi, v)
    return lo, hi


def test_panorama_projection_does_not_ring():
    pano = hard_panorama()
    ph, pw = pano.shape[:2]
    # magnified (1 output pixel ~ 0.2 panorama pixel): the 2x2 neighbourhood of each pixel's centre ray
    w, h, f = 200, 150, 200.0
    for angles in [(0.0, 0.0, 0.0), (-10.0, 3.0, 4.0), (175.0, -6.0, -2.0)]:
        out = project_panorama(pano, f, f, 99.5, 74.5, w, h, camera_to_panorama(*angles))
        col, row = source_coords(w, h, f, f, 99.5, 74.5, camera_matrix(*angles), pw, ph)
        lo, hi = neighbourhood_range(pano, [col], [row])
        assert (out >= lo - 1e-5).all() and (out <= hi + 1e-5 * np.maximum(1, hi)).all()
    assert out.max() < 80 + 1e-3
    spot = project_panorama(pano, f, f, 99.5, 74.5, w, h, camera_to_panorama(0.0, 0.0, 0.0))
    assert spot.max() > 50  # the HDR spot is in view (so a filter that rings around it would fail)
    # minified (wide and small: supersampled): the union of the neighbourhoods over the pixel's area
    w, h, f = 48, 36, 20.0
    out = project_panorama(pano, f, f, 23.5, 17.5, w, h, camera_to_panorama(0.0, 4.0, 2.0))
    R = camera_matrix(0.0, 4.0, 2.0)
    grid = np.linspace(-0.5, 0.5, 9)
    coords = [source_coords(w, h, f, f, 23.5, 17.5, R, pw, ph, du, dv) for du in grid for dv in grid]
    lo, hi = neighbourhood_range(pano, [c for c, _ in coords], [r for _, r in coords])
    assert (out >= lo - 1e-5).all() and (out <= hi + 1e-5 * np.maximum(1, hi)).all()


def test_photo_resampling_does_not_ring():
    rng = np.random.default_rng(1)
    src = np.repeat(np.repeat(rng.random((12, 16, 3)).astype(np.float32), 5, axis=0), 5, axis=1)  # 60x80
    src[20:22, 30:33] = 80.0  # HDR spot: nothing is clipped before filtering
    src[:, 47] = 0.0
    h, w = src.shape[:2]
    cases = [((0, 0, 80, 60), 240, 180), ((10.3, 5.7, 50.1, 35.7), 173, 131),  # magnified
             ((0, 0, 80, 60), 24, 18), ((3.2, 1.1, 77.9, 57.2), 31, 23), ((0, 0, 80, 60), 80, 60)]  # minified, 1:1
    for (x0, y0, x1, y1), ow, oh in cases:
        out = resize_box(src, (x0, y0, x1, y1), ow, oh)
        assert out.shape == (oh, ow, 3) and out.dtype == np.float32
        lo = np.full_like(out, np.inf)
        hi = np.full_like(out, -np.inf)
        sx, sy = (x1 - x0) / ow, (y1 - y0) / oh
        for j in range(ow):
            xs = neighbours(x0 + (j + 0.5) * sx - 0.5, sx, w)
            for i in range(oh):
                ys = neighbours(y0 + (i + 0.5) * sy - 0.5, sy, h)
                block = src[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1].reshape(-1, 3)
                lo[i, j], hi[i, j] = block.min(0), block.max(0)
        assert (out >= lo - 1e-5).all() and (out <= hi + 1e-5 * np.maximum(1, hi)).all(), (x0, ow)
        if sx < 1:
            assert out.max() > 50  # the spot survives magnification
    np.testing.assert_allclose(resize_box(src, (0, 0, 80, 60), 80, 60), src, atol=1e-6)  # 1:1 is the identity


def neighbours(c: float, s: float, n: int) -> list[int]:
    """Source indices in the neighbourhood of an output pixel centred at c (centre coordinates) covering
    s source pixels: magnified, the two bracketing pixels; minified, the pixels its area overlaps."""
    if s <= 1:
        idx = [math.floor(c), math.floor(c) + 1]
    else:
        idx = [i for i in range(math.floor(c - s / 2 - 1), math.ceil(c + s / 2 + 2))
               if i + 0.5 > c - s / 2 and i - 0.5 < c + s / 2]
    return sorted({min(max(i, 0), n - 1) for i in idx})


def test_photo_folder_upscale_is_ringing_free_and_warned(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    grid = (np.indices((40, 54)).sum(0) // 6 % 2).astype(bool)  # 6-px checkerboard of two greys
    a = np.where(grid[..., None], 192, 64).astype(np.uint8).repeat(3, axis=2)
    Image.fromarray(a).save(d / "checker.png")
    src = PhotoFolder(d)
    spec, img, warnings = src.choose_loaded(np.random.default_rng(0), 160, 120)
    lo, hi = float(srgb_to_linear(64 / 255)), float(srgb_to_linear(192 / 255))
    assert img.min() >= lo - 1e-6 and img.max() <= hi + 1e-6  # Lanczos would overshoot both greys
    assert len(warnings) == 1 and "upscaled by" in warnings[0] and "checker.png" in warnings[0]
    assert "54x40" in warnings[0] and "to 160x120" in warnings[0]
    np.testing.assert_array_equal(src.load(spec, 160, 120), img)
    # no warning when the crop is larger than the output
    assert src.choose_loaded(np.random.default_rng(0), 24, 18)[2] == []


# ---------------------------------------------------------------- exposure


def test_exposure_keeps_highlights_in_range():
    src = BundledPanoramas()
    rng = np.random.default_rng(2024)
    clipped: dict[str, list[float]] = {}
    medians: dict[str, list[float]] = {}
    deep: dict[str, list[float]] = {}  # pixels deep in the highlight shoulder (radiance > ~5 after exposure)
    for _ in range(96):
        spec, img, warnings = src.choose_loaded(rng, SMALL.width, SMALL.height, intrinsics=SMALL)
        assert warnings == []
        code = np.round(linear_to_srgb(img) * 255)
        clipped.setdefault(spec["path"], []).append(float(np.mean((code == 255).all(axis=-1))))
        medians.setdefault(spec["path"], []).append(float(np.median(img @ LUMA)))
        deep.setdefault(spec["path"], []).append(float(np.mean(img.max(axis=-1) > 0.95)))
    assert sorted(clipped) == sorted(src.files)  # all eight panoramas seen
    report = {name: (round(float(np.mean(c)), 5), round(float(np.median(medians[name])), 3))
              for name, c in sorted(clipped.items())}
    print("panorama: (clipped fraction, median luminance)", report)
    for name, fractions in clipped.items():
        assert np.mean(fractions) < 0.02, (name, report)
    all_medians = [m for ms in medians.values() for m in ms]
    assert 0.05 < np.median(all_medians) < 0.3, report
    for name in src.files:  # dark panoramas are not brightened until their sky blows out
        assert np.median(medians[name]) < 0.3, report
        assert np.mean(deep[name]) < 0.15, (name, np.mean(deep[name]))  # a median-only rule: 0.18-0.25


# ---------------------------------------------------------------- determinism and the driver's view


def test_determinism_and_recorded_spec():
    src = BundledPanoramas()
    a = src.choose_loaded(np.random.default_rng(5), SMALL.width, SMALL.height, intrinsics=SMALL)
    b = src.choose_loaded(np.random.default_rng(5), SMALL.width, SMALL.height, intrinsics=SMALL)
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    spec = json.loads(json.dumps(a[0]))  # as recorded in Camera.json
    assert spec["camera"] == [SMALL.fx, SMALL.fy, SMALL.cx, SMALL.cy]
    np.testing.assert_array_equal(src.load(spec, SMALL.width, SMALL.height), a[1])
    # the draws depend on neither the intrinsics nor the size
    plain = src.choose(np.random.default_rng(5))
    assert {k: v for k, v in a[0].items() if k != "camera"} == plain
    # the driver's environment: the world direction the camera looks along maps to the spec's forward
    w2c = np.eye(4)
    w2c[:3, :3] = camera_matrix(30.0, 0.0, 0.0).T  # any rotation will do
    env = src.environment(spec, w2c)
    assert env["strength"] == spec["exposure"] and env["path"].endswith(spec["path"])
    forward_world = w2c[:3, :3].T @ [0, 0, 1]
    np.testing.assert_allclose(np.array(env["rotation"]) @ forward_world,
                               camera_matrix(spec["yaw_deg"], spec["pitch_deg"], spec["roll_deg"])[:, 2], atol=1e-12)
    np.testing.assert_allclose(src.camera_to_panorama(spec),
                               camera_matrix(spec["yaw_deg"], spec["pitch_deg"], spec["roll_deg"]), atol=1e-12)
