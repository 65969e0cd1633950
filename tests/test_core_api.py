"""The Python API contract: shapes, conventions, persistence, bad input, concurrency."""

import threading

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection


@pytest.fixture(scope="module")
def vol():
    return phantoms.smooth_blobs((20, 22, 24), seed=5)


@pytest.fixture(scope="module")
def spec(vol):
    return fvr.prepare(vol)


def test_spectrum_attributes(spec, vol):
    assert spec.shape == vol.shape
    assert spec.nbytes == spec.data.nbytes
    assert spec.storage == "float16" and spec.data.dtype == np.uint16
    # float16 in x-rows with the filter's halo (w - 1) and a vector's tail: on this shape
    # (padded 28 x 28 x 30 at balanced) 2 * 28 * 28 * 34 bytes, 5.05 per voxel
    Nz, Ny, Nx = spec.padded
    assert spec.nbytes == 2 * (Nz * Ny * (Nx + spec.filter.width - 1) + 8)
    assert spec.bytes_per_voxel < 5.1


def test_view_equality_is_the_rotation():
    """Views are equal when their rotations are: a view rebuilt from its matrix equals it (and
    hashes alike); the stored matrix is no constructor argument and not in the repr."""
    v = fvr.View(30, 15, 10)
    w = fvr.View.from_matrix(v.matrix)
    assert w == v and hash(w) == hash(v) and len({v, w}) == 1
    assert fvr.View(0, 0, 0) != fvr.View(0, 0, 1e-3)
    assert fvr.View(360, 0, 0) == fvr.View(0, 0, 0)  # the same rotation
    assert "_matrix" not in repr(w) and repr(fvr.View(1, 2, 3)) == "View(azimuth=1.0, elevation=2.0, roll=3.0)"
    with pytest.raises(TypeError):
        fvr.View(1, 2, 3, v.matrix)  # the angles would have been ignored


def test_view_convention_and_from_matrix():
    v = fvr.View(30, 15, 10)
    R = v.matrix
    assert np.allclose(R.T @ R, np.eye(3))
    w = fvr.View.from_matrix(R)
    assert np.allclose(w.matrix, R)
    assert abs(w.azimuth - 30) < 1e-9 and abs(w.elevation - 15) < 1e-9 and abs(w.roll - 10) < 1e-9
    # View(0,0,0): U = x, W = y, V = z
    assert np.allclose(fvr.View().matrix, np.eye(3))


def test_default_size_is_diagonal(spec, vol):
    img = fvr.render(spec, fvr.View(10, 20, 30))
    d = int(np.ceil(np.sqrt(sum(n * n for n in vol.shape))))
    assert img.shape == (d, d) and img.dtype == np.float32


def test_render_many_matches_render(spec):
    views = [fvr.View(a, 10, 0) for a in (0, 45, 90)]
    batch = fvr.render_many(spec, views, size=(30, 32))
    assert batch.shape == (3, 30, 32)
    for k, v in enumerate(views):
        assert np.array_equal(batch[k], fvr.render(spec, v, size=(30, 32)))


def test_preview_is_small_and_close(spec, vol):
    v = fvr.View(20, 30, 40)
    small = fvr.render(spec, v, size=(40, 40), preview=True)
    assert small.shape == (20, 20)
    ref = reference_projection(vol, v.matrix, (20, 20), pixel_size=2.0)
    assert db(small, ref) <= -40


def test_stats(spec):
    img, st = fvr.Renderer(spec).render_with_stats(fvr.View(5, 5, 5))
    assert st["large_samples"] + st["small_samples"] > 0
    assert st["taps"] >= st["large_samples"] * spec.filter.width**3
    assert np.array_equal(img, fvr.render(spec, fvr.View(5, 5, 5)))
    with pytest.warns(DeprecationWarning, match="render_with_stats"):
        img2, st2 = fvr.render(spec, fvr.View(5, 5, 5), stats=True)  # the old spelling still works
    assert np.array_equal(img2, img) and st2 == st


def test_save_load_roundtrip(tmp_path, spec):
    p = spec.save(tmp_path / "v.fvr")
    for mmap in (True, False):
        s2 = fvr.Spectrum.load(p, mmap=mmap)
        assert s2.shape == spec.shape and s2.padded == spec.padded and s2.quality == spec.quality
        v = fvr.View(33, -12, 7)
        assert np.array_equal(fvr.render(s2, v), fvr.render(spec, v))


def test_load_detects_corruption(tmp_path, spec):
    p = spec.save(tmp_path / "v.fvr")
    raw = bytearray(p.read_bytes())
    raw[4096 + 100] ^= 0xFF  # inside the first array (data starts at the first 4 KiB boundary)
    p.write_bytes(bytes(raw))
    with pytest.raises(fvr.SpectrumFileError, match="checksum"):
        fvr.Spectrum.load(p)
    p.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(fvr.SpectrumFileError, match="truncated"):
        fvr.Spectrum.load(p)
    (tmp_path / "junk").write_bytes(b"hello")
    with pytest.raises(fvr.SpectrumFileError):
        fvr.Spectrum.load(tmp_path / "junk")


def test_float32_storage(vol):
    s = fvr.prepare(vol, storage="float32")
    assert s.data.dtype == np.uint32 and s.nbytes == 2 * fvr.prepare(vol).nbytes


@pytest.mark.parametrize(
    "bad, exc, msg",
    [
        (np.zeros((4, 4)), ValueError, "3D"),
        (np.zeros((4, 4, 4, 4)), ValueError, "3D"),
        (np.zeros((1, 4, 4)), ValueError, "at least 2"),
        (np.zeros((0, 4, 4)), ValueError, "empty"),
        (np.zeros((4, 4, 4), dtype=complex), TypeError, "complex"),
        (np.zeros((4, 4, 4), dtype=object), TypeError, "object"),
        (np.full((4, 4, 4), np.nan), ValueError, "NaN"),
        (np.full((4, 4, 4), np.inf), ValueError, "Inf"),
        (np.array([["a"]]), TypeError, "non-numeric"),
    ],
)
def test_prepare_bad_volume(bad, exc, msg):
    with pytest.raises(exc, match=msg):
        fvr.prepare(bad)


@pytest.mark.parametrize(
    "kw, exc",
    [
        (dict(quality="ultra"), ValueError),
        (dict(quality=3), TypeError),
        (dict(storage="float64"), ValueError),
        (dict(storage="float32", dtype="float32"), TypeError),  # the new name and its old spelling
        (dict(info={"storage": 1}), ValueError),  # one of prepare's own keys
        (dict(info=[1]), TypeError),
        (dict(budgets={"slab_bytes": 1}), TypeError),
        (dict(background="air"), ValueError),
        (dict(adaptive_db=float("nan")), ValueError),
        (dict(adaptive_db=10.0), ValueError),
        (dict(shading="yes"), TypeError),
    ],
)
def test_prepare_bad_options(kw, exc):
    with pytest.raises(exc):
        fvr.prepare(np.ones((4, 4, 4)), **kw)


@pytest.mark.parametrize(
    "call, exc",
    [
        (lambda s: fvr.render(s, fvr.View(float("nan"), 0, 0)), ValueError),
        (lambda s: fvr.render(s, fvr.View(0, float("inf"), 0)), ValueError),
        (lambda s: fvr.render(s, fvr.View("a", 0, 0)), TypeError),
        (lambda s: fvr.render(s, "front"), TypeError),
        (lambda s: fvr.render(s, fvr.View(), size=0), ValueError),
        (lambda s: fvr.render(s, fvr.View(), size=(10, 100000)), ValueError),
        (lambda s: fvr.render(s, fvr.View(), size=(10.5, 3)), TypeError),
        (lambda s: fvr.render(s, fvr.View(), pixel_size=0), ValueError),
        (lambda s: fvr.render(s, fvr.View(), pixel_size=float("nan")), ValueError),
        (lambda s: fvr.render(np.ones((3, 3, 3)), fvr.View()), TypeError),
        (lambda s: fvr.View.from_matrix(np.ones((3, 3))), ValueError),
        (lambda s: fvr.render_many(s, []), ValueError),
        (lambda s: fvr.render(s, fvr.View(), clip="yes"), TypeError),
    ],
)
def test_render_bad_input(spec, call, exc):
    with pytest.raises(exc):
        call(spec)


@pytest.mark.parametrize("preview", [False, True])
def test_clip_keeps_exactly_the_volume_footprint(preview):
    """clip=True zeroes the pixels outside the box's projection (dilated by a voxel or a pixel)
    and nothing else: every pixel a uniform box really covers is kept, and the kept area is the
    projected area plus at most that margin around it."""
    shape, spacing = (17, 22, 28), (1.0, 1.5, 0.8)
    spec = fvr.prepare(np.ones(shape, np.float32), quality="fast", spacing=spacing, shading=True)
    rng = np.random.default_rng(3)
    ext = np.array([shape[2] * spacing[2], shape[1] * spacing[1], shape[0] * spacing[0]])
    for _ in range(4):
        view = fvr.View(*rng.uniform([-180, -90, -180], [180, 90, 180]))
        p = float(rng.uniform(0.6, 1.6))
        center = tuple(rng.uniform(-5, 5, 2))
        kw = dict(size=(70, 90), pixel_size=p, center=center, preview=preview)
        a = fvr.render(spec, view, **kw)
        b = fvr.render(spec, view, clip=True, **kw)
        m = fvr.footprint_mask(spec, view, **kw)
        assert m.shape == a.shape and b.dtype == a.dtype
        assert np.array_equal(b, np.where(m, a, 0))
        assert m[a > 0.05 * a.max()].all()  # nothing the volume covers is cut
        q = 2 * p if preview else p
        g = ext[:, None] * view.matrix[:, :2]  # the box's edges projected
        area = sum(abs(g[k, 0] * g[l, 1] - g[k, 1] * g[l, 0]) for k, l in ((0, 1), (0, 2), (1, 2)))
        perimeter = 2 * sum(np.hypot(*g[k]) for k in range(3))
        r = max(q, min(spacing)) + q  # the margin plus a pixel's rounding
        assert area * 0.97 <= m.sum() * q * q <= area + perimeter * r + np.pi * r * r, (m.sum() * q * q, area)
        rgb = fvr.render(spec, view, clip=True, ambient=0.5, lights=fvr.Light(), **kw)
        assert rgb.ndim == 3 and not rgb[~m].any() and rgb[m].any()


def test_failed_prepare_leaves_nothing(tmp_path):
    with pytest.raises(ValueError):
        fvr.prepare(np.full((4, 4, 4), np.nan))
    assert list(tmp_path.iterdir()) == []


def test_concurrent_renders_are_identical(spec):
    """Kernels called from many threads at once: no crash, results bit-identical."""
    views = [fvr.View(a, a / 3, -a) for a in np.linspace(0, 300, 8)]
    expected = [fvr.render(spec, v) for v in views]
    results = {}
    errors = []

    def work(k):
        try:
            for _ in range(3):
                img = fvr.render(spec, views[k])
                if not np.array_equal(img, expected[k]):
                    errors.append(f"view {k} differs")
            results[k] = True
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(repr(exc))

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(views))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == len(views)


def test_stored_spectrum_is_the_hartley_transform_of_the_premultiplied_volume():
    """The storage layout, scale and mark bits decode to the Hartley transform of pm(x) f(x),
    zero-padded with voxel n//2 at index 0, fftshifted (checked against numpy's FFT)."""
    from fvr_numba import filters

    vol = phantoms.smooth_blobs((10, 12, 14), seed=8)
    for dtype, tol in (("float32", 1e-6), ("float16", 2e-3)):
        spec = fvr.prepare(vol, storage=dtype)
        N = spec.padded
        g = np.zeros(N)
        pm = [filters.premultiplier(n, Nn, spec.filter) for n, Nn in zip(vol.shape, N)]
        w = pm[0][:, None, None] * pm[1][None, :, None] * pm[2][None, None, :]
        idx = [(np.arange(n) - n // 2) % Nn for n, Nn in zip(vol.shape, N)]
        g[np.ix_(*idx)] = vol * w
        G = np.fft.fftshift(np.fft.fftn(g))
        H = G.real - G.imag
        got = spec.hartley()
        assert got.shape == N
        assert np.abs(got - H).max() <= tol * np.abs(H).max()


def test_prepare_reports_progress():
    seen = []
    vol = np.random.default_rng(0).random((12, 12, 12))
    fvr.prepare(vol, shading=True, progress=lambda done, total, stage: seen.append((done, total, stage)))
    fr = [d for d, _, _ in seen]
    assert fr == sorted(fr) and fr[0] == 0.0 and fr[-1] == 1.0 and seen[-1][2] == "done"
    assert {t for _, t, _ in seen} == {1.0}
    assert {"transform", "marks", "gradient", "encode"} <= {s for _, _, s in seen}
    old = []
    with pytest.warns(DeprecationWarning, match="progress"):  # the old (fraction, stage) callable
        fvr.prepare(vol, shading=True, progress=lambda f, s: old.append((f, s)))
    assert old == [(d, s) for d, _, s in seen]
    with pytest.raises(TypeError):
        fvr.prepare(np.ones((4, 4, 4)), progress=3)
