"""The Renderer plan: one validation, the same images as render, a cost known before anything is
allocated, and views magnified beyond the volume's resolution on the window path (the slice's
block inside the spectrum's box, the image's pixels by chirp-z) -- equal to the FFT path and
to the exact reference, at a cost bounded by the image, not the zoom."""

import tracemalloc

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import chirpz, rendering
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection

VIEWS = [fvr.View(0, 0, 0), fvr.View(30, 15, 10), fvr.View(-70, 40, 25), fvr.View(90, 0, 90)]
LIGHTS = [fvr.Light(direction=(0.3, 1.0, 0.5), color=(1.0, 0.5, 0.2))]


@pytest.fixture(scope="module")
def vol():
    return phantoms.smooth_blobs((23, 30, 27), seed=3)


@pytest.fixture(scope="module")
def spec(vol):
    return fvr.prepare(vol, shading=True, spacing=(1.2, 0.9, 1.0))


def test_renderer_is_render(spec):
    r = fvr.Renderer(spec, (40, 44), depth_cue=0.3, lights=LIGHTS, ambient=0.2)
    assert r.shape == (40, 44, 3) and r.channels == 3 and r.size == (40, 44)
    imgs = r.many(VIEWS)
    for v, img in zip(VIEWS, imgs):
        ref = fvr.render(spec, v, (40, 44), depth_cue=0.3, lights=LIGHTS, ambient=0.2)
        assert np.array_equal(r(v), ref) and np.array_equal(img, ref)
    assert fvr.Renderer(spec).size == fvr.default_size(spec) == fvr.render(spec).shape
    p = fvr.Renderer(spec, 31, preview=True)
    assert p.size == (16, 16) and p.pixel_size == 2 * min(spec.spacing)


def test_a_preview_takes_at_most_the_preview_tail():
    """A spectrum whose full views take a wide FFT tail (high on content cut by the corners: 8)
    previews on a grid of at most rendering.PREVIEW_TAIL: the same plan and image as the spectrum
    with that tail, under a tenth of the full view's grid pixels, and within -40 dB of the exact
    projection at the preview's pixel."""
    from fvr_numba.testing import worst_views as W

    vol = W.content_at((17, 26, 21), "corners", d=3.0, s=2.5, seed=19)
    with pytest.warns(fvr.AccuracyWarning):
        spec = fvr.prepare(vol, quality="high")
    assert spec.encoding.tail > rendering.PREVIEW_TAIL
    one = W.one_tail(spec, rendering.PREVIEW_TAIL)
    v = fvr.View(30, 15, 10)
    p, q = fvr.Renderer(spec, preview=True), fvr.Renderer(one, preview=True)
    assert p.cost(v) == q.cost(v) and np.array_equal(p(v), q(v))
    full = fvr.Renderer(spec).cost(v).grid
    assert 10 * p.cost(v).grid[0] * p.cost(v).grid[1] < full[0] * full[1]
    ref = reference_projection(vol, v.matrix, p.size, pixel_size=p.pixel_size)
    assert db(p(v), ref) <= -40


@pytest.mark.parametrize(
    "kw, exc, match",
    [
        ({"colour": 1}, TypeError, "unknown render options: colour"),
        ({"depth_cue": 2.0}, ValueError, "depth_cue"),
        ({"pixel_size": 0.0}, ValueError, "pixel_size"),
        ({"center": (1.0,)}, ValueError, "center"),
        ({"clip": "yes"}, TypeError, "clip"),
        ({"drr": True}, ValueError, "CT numbers"),
        ({"mu_water": 0.02}, ValueError, "drr=True"),
    ],
)
def test_renderer_checks_once(spec, kw, exc, match):
    with pytest.raises(exc, match=match):
        fvr.Renderer(spec, 32, **kw)
    with pytest.raises(exc, match=match):
        fvr.render(spec, fvr.View(), 32, **kw)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"depth_cue": 0.5, "depth_cue_mode": "sine"},
        {"lights": LIGHTS, "ambient": 0.2, "depth_cue": 0.4},
        {"center": (2.0, -1.5), "clip": True},
        {"preview": True},
    ],
)
@pytest.mark.parametrize("size", [(61, 64), (50, 47)])
def test_window_path_equals_fft_path(spec, kw, size):
    """Both ways to the image's pixels agree to float rounding (odd and even sizes, non-cubic
    volume, anisotropic spacing, lights, both depth cues, pan and clip, preview)."""
    r = fvr.Renderer(spec, size, pixel_size=0.12, **kw)
    for v in VIEWS[1:3]:
        a, sa = r._render(v, method="fft")
        b, sb = r._render(v, method="window")
        assert sa["method"] == "fft" and sb["method"] == "window"
        assert a.shape == b.shape == r.shape
        assert db(b, a) <= -100


def test_window_path_against_the_exact_reference(vol):
    """A magnified view (8 pixels per voxel) through the window path meets balanced's bound
    against the exact band-limited projection."""
    spec = fvr.prepare(vol)
    for v, center in [(VIEWS[1], (3.0, -2.0)), (VIEWS[2], None)]:
        r = fvr.Renderer(spec, (48, 52), pixel_size=0.125, center=center)
        img, st = r._render(v, method="window")
        assert st["method"] == "window"
        ref = reference_projection(vol, v.matrix, (48, 52), pixel_size=0.125, center=center)
        assert db(img, ref) <= -40


def test_magnified_views_cost_no_more_than_their_image(spec):
    """The grid grows as (zoom x size)^2 but the window path's bytes and slice do not: from
    zoom 8 to zoom 400 the predicted cost stays within the same bound."""
    base = min(spec.spacing) * fvr.default_size(spec)[0]
    costs = {}
    for zoom in (8, 50, 400):
        r = fvr.Renderer(spec, 256, pixel_size=base / 256 / zoom, lights=LIGHTS)
        costs[zoom] = r.cost(VIEWS[1])
        assert costs[zoom].method == "window"
    assert costs[400].grid[0] > 40 * costs[8].grid[0]  # the periodic grid that is never allocated
    assert costs[400].nbytes <= 1.05 * costs[8].nbytes
    assert costs[400].slice[0] <= costs[8].slice[0] + 2
    img = fvr.Renderer(spec, 256, pixel_size=base / 256 / 400)(VIEWS[1])
    assert img.shape == (256, 256) and np.isfinite(img).all()


@pytest.mark.parametrize(
    "size, kw",
    [
        (64, {}),
        ((80, 72), {"lights": LIGHTS, "ambient": 0.1}),
        (64, {"depth_cue": 0.5, "depth_cue_mode": "sine"}),
        (128, {"pixel_size": 0.05}),
        ((96, 100), {"pixel_size": 0.05, "lights": LIGHTS}),
    ],
)
def test_predicted_bytes_bound_what_numpy_allocates(spec, size, kw):
    """The plan's byte prediction is an upper bound of the arrays a render allocates (traced by
    tracemalloc: numpy and scipy.fft's outputs), and not a loose one."""
    r = fvr.Renderer(spec, size, **kw)
    v = VIEWS[2]
    r(v)  # compiled and the FFT plans cached
    cost = r.cost(v)
    tracemalloc.start()
    try:
        r(v)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak <= cost.nbytes * 1.05 + (256 << 10), (cost, peak)
    assert peak >= 0.4 * cost.nbytes, (cost, peak)


def test_refused_before_allocating(spec, monkeypatch):
    monkeypatch.setattr(rendering, "_available_bytes", lambda: 1 << 20)
    r = fvr.Renderer(spec, 512)
    with pytest.raises(MemoryError, match="GiB available"):
        r(VIEWS[1])


def test_cancelled_render_stops(spec):
    r = fvr.Renderer(spec, 32)
    with pytest.raises(rendering.RenderCancelled):
        r(VIEWS[1], cancelled=lambda: True)
    with pytest.raises(rendering.RenderCancelled):
        r.many(VIEWS, cancelled=lambda: True, threads=2)
    assert r(VIEWS[1], cancelled=lambda: False).shape == (32, 32)


def test_many_progress_and_deprecated_spellings(spec):
    seen = []
    r = fvr.Renderer(spec, 16)
    r.many(VIEWS, threads=2, progress=lambda d, n, stage: seen.append((d, n, stage)))
    assert sorted(seen) == [(k, 4, "views") for k in range(1, 5)]
    with pytest.warns(DeprecationWarning, match="progress"):
        fvr.render_many(spec, VIEWS, 16, progress=lambda d, n: None)


def test_chirpz_window_is_the_dft():
    rng = np.random.default_rng(1)
    for K, L, first, M in [(7, 100, -3, 20), (11, 91125, -5, 300), (1, 50, 0, 5), (30, 64, 0, 64)]:
        s = rng.standard_normal((K, 3)) + 1j * rng.standard_normal((K, 3))
        ref = np.exp(2j * np.pi * np.outer(np.arange(M), np.arange(K) + first) / L) @ s
        assert np.abs(chirpz.window_idft(s, L, first, M, axis=0) - ref).max() <= 1e-12 * np.abs(ref).max()
        assert np.abs(chirpz.window_idft(s.T, L, first, M, axis=1) - ref.T).max() <= 1e-12 * np.abs(ref).max()


def test_submodules_are_attributes():
    import importlib

    for name in ("io", "batch", "poses", "drr", "imaging", "geometry", "planning"):
        assert getattr(fvr, name) is importlib.import_module(f"fvr_numba.{name}")
        assert name in dir(fvr)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        fvr.nope  # noqa: B018
