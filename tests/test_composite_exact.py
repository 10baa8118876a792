"""The driver's faster compositing writes the same bytes as the computation it replaces:
the 8-bit sRGB tables, the background projected only where the object leaves it uncovered,
the projection of chosen pixels and the block-wise resampling (benchmarks/README.md,
"Throughput"). Each is compared bit for bit with the direct computation."""

from __future__ import annotations

import numpy as np
import pytest

from shapenetcoco.geometry import colour
from shapenetcoco.pipeline import composite
from shapenetcoco.sources.backgrounds import BundledPanoramas, panoramas, projection, resample
from shapenetcoco.sources.backgrounds.base import DeferredBackground


def direct_srgb8(x: np.ndarray) -> np.ndarray:
    """What the writers computed before the tables: round(255 * sRGB(clip(x))) as uint8."""
    with np.errstate(invalid="ignore"):
        return composite.to_uint8(colour.linear_to_srgb(np.clip(x, 0.0, 1.0)))


def test_srgb8_tables_equal_the_computation_at_every_step():
    """Around each of the 255 steps of the code (64 float32 values either side), at random values
    over and beyond [0, 1], and at the odd ones (NaN, infinities, -0.0, denormals)."""
    _, threshold = colour._srgb8_tables()
    steps = threshold[np.isfinite(threshold)]
    assert steps.size == 255  # one step per code 1..255, each in a bucket of its own
    near = (steps.view(np.uint32)[:, None].astype(np.int64) + np.arange(-64, 65)).ravel()
    near = near[(near >= 0) & (near <= 0x3F800000)].astype(np.uint32).view(np.float32)
    rng = np.random.default_rng(0)
    odd = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1.0, 1e-45, 1e-38, -1e-30, 2.0, 0.0031308],
                   dtype=np.float32)
    for x in (near, rng.random(1_000_000, dtype=np.float32) * 1.4 - 0.2, odd,
              rng.random((48, 64, 3), dtype=np.float32)):
        fast = colour.linear_to_srgb8(x)
        assert fast.dtype == np.uint8 and fast.shape == x.shape
        assert np.array_equal(fast[~np.isnan(x)], direct_srgb8(x)[~np.isnan(x)])
    # NaN takes the computed path: whatever the platform's cast gives, the same
    assert np.array_equal(colour.linear_to_srgb8(odd), direct_srgb8(odd))
    # other dtypes are computed as before
    x64 = rng.random(1000) * 1.2 - 0.1
    assert np.array_equal(colour.linear_to_srgb8(x64), direct_srgb8(x64))


@pytest.fixture(scope="module")
def panorama_spec():
    source = BundledPanoramas()
    return source, source.choose(np.random.default_rng(3), 160, 120)


def test_deferred_background_composites_the_same_bytes(panorama_spec):
    """The panorama projected only where alpha < 1 gives the composite of the whole background,
    byte for byte: alpha 0, 1 and in between, and an rgb that is not zero under alpha 1."""
    source, spec = panorama_spec
    h, w = 120, 160
    rng = np.random.default_rng(1)
    alpha = np.zeros((h, w), np.float32)
    alpha[30:90, 40:120] = 1.0
    alpha[28:92, 38:40] = rng.random((64, 2), dtype=np.float32)  # a soft edge
    alpha[10:20, 10:20] = 1.0 + 1e-3  # above 1 is clipped
    rgb = (rng.random((h, w, 3), dtype=np.float32) * alpha[..., None]).astype(np.float32)
    whole = source.load(spec, w, h)
    deferred = source.deferred(spec, w, h)
    assert isinstance(deferred, DeferredBackground)
    assert np.array_equal(composite.composite(rgb, alpha, deferred), composite.composite(rgb, alpha, whole))
    assert np.array_equal(deferred.full(), whole)
    # a photo (an image made whole) through the same interface
    assert np.array_equal(composite.composite(rgb, alpha, DeferredBackground.of(whole)),
                          composite.composite(rgb, alpha, whole))


@pytest.mark.parametrize("size,f", [((640, 480), 617.1), ((64, 48), 20.0)])  # magnified; minified (supersampled)
def test_projection_of_chosen_pixels_is_the_whole_image_there(panorama_spec, size, f):
    source, spec = panorama_spec
    w, h = size
    spec = dict(spec, camera=[f, f, (w - 1) / 2, (h - 1) / 2])
    whole = source.load(spec, w, h)
    rng = np.random.default_rng(2)
    rows, cols = rng.integers(0, h, 5000), rng.integers(0, w, 5000)
    assert np.array_equal(source.load_at(spec, w, h, rows, cols), whole[rows, cols])


def test_resampling_does_not_depend_on_its_block_size(monkeypatch):
    pano = panoramas._read_panorama(str(BundledPanoramas()._path({"path": BundledPanoramas().files[0]})))
    rng = np.random.default_rng(4)
    x, y = rng.random(3_000) * pano.shape[1], rng.random(3_000) * pano.shape[0]
    default = resample.sample_clamped(pano, x, y, wrap_x=True)
    for block in (1, 7, 1000, 1 << 20):
        monkeypatch.setattr(resample, "_BLOCK", block)
        assert np.array_equal(resample.sample_clamped(pano, x, y, wrap_x=True), default)
    assert projection.project_pixels(pano, 100.0, 100.0, 50.0, 40.0, np.arange(3), np.arange(3),
                                     np.eye(3)).shape == (3, 3)


def test_projection_is_the_same_from_call_to_call(panorama_spec):
    """The same spec gives the same background bits whatever else the process allocated in
    between (numpy 1.x's float32 arctan2 depends on where its arrays lie in memory; the
    projection computes it in float64): supersampled and magnified views, 40 calls each."""
    source, spec = panorama_spec
    rng = np.random.default_rng(5)
    for w, h, f in [(64, 48, 20.0), (160, 120, 150.0)]:
        sp = dict(spec, camera=[f, f, (w - 1) / 2, (h - 1) / 2])
        first = source.load(sp, w, h)
        rows, cols = rng.integers(0, h, 700), rng.integers(0, w, 700)
        at = source.load_at(sp, w, h, rows, cols)
        for _ in range(40):
            junk = [np.ones(int(n), np.float32) for n in rng.integers(1, 5000, 5)]  # move the heap about
            assert np.array_equal(source.load(sp, w, h), first)
            assert np.array_equal(source.load_at(sp, w, h, rows, cols), at)
            del junk
