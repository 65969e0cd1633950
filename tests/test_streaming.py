"""The streaming ``prepare`` (issue 14): the same spectra as the in-memory path it replaced
(tests/legacy_prepare.py) with slabs forced down to one plane, every kind of input read slab by
slab, ``path=`` files, failures that leave nothing behind, refusals before allocating, the cost
model, and every finite input rendered right or refused."""

import os

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import aliasing, filters, prep_passes, prep_plan
from fvr_numba import preparation as P
from fvr_numba.kernels import prep as K
from fvr_numba.testing import legacy_prepare as legacy
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection

VIEWS = [fvr.View(30, 20, 10), fvr.View(-100, -40, 70)]
BOUND = {"fast": -25.0, "balanced": -40.0, "high": -60.0}


def _same(a, b):
    """Bit-identical spectra: the same arrays, scales and encoding (``a`` the reference)."""
    assert (a.grad is None) == (b.grad is None)
    assert np.array_equal(a.data, b.data) and (a.grad is None or np.array_equal(a.grad, b.grad))
    assert a.scale == b.scale and a.grad_scale == b.grad_scale
    # the render threshold is the middle of the marks' guard band, the old one was its top
    assert b.encoding.threshold_stored * prep_passes._GUARD == pytest.approx(a.encoding.threshold_stored, rel=1e-12)
    assert a.encoding.exponent == b.encoding.exponent
    return True


def _prep(vol, slab=None, marks="auto", **kw):
    """prepare through its internal entry point, with the tests' knobs: the slab budget and the
    marks computed even where render would not use them (``marks="always"``)."""
    budgets = P.Budgets() if slab is None else P.Budgets(slab_bytes=slab)
    return P.run(vol, P.configure(budgets=budgets, marks=marks, **kw))


def _legacy(got, vol, **kw):
    """legacy.prepare with the filter the streaming prepare chose: the preset's own, or the
    stronger one of filters.UPGRADE."""
    kw["dtype"] = kw.pop("storage", "float16")
    want = legacy.prepare(vol, filter=got.filter, **kw)
    assert want.filter == got.filter
    return want


@pytest.mark.parametrize("shape", [(10, 12, 14), (11, 9, 13), (7, 16, 9)])
@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_tiny_slabs_give_the_in_memory_spectra(shape, quality):
    """One-plane slabs and one-column bands: bit-identical to today's in-memory prepare for every
    preset, shading on and off, float16 / float32 storage, background edge / number / None."""
    for shading, dtype, bg in [
        (False, "float16", None),
        (True, "float16", "edge"),
        (False, "float32", -3.0),
        (True, "float32", None),
    ]:
        vol = phantoms.ct_box(shape) if bg == "edge" else phantoms.corner_content(shape) * 100
        vol = vol.astype(np.float32)  # float64 input with b != 0 is now subtracted before float32
        # one-plane slabs and one-column bands; and the default, which transforms a small grid whole
        wants = {}  # the in-memory spectrum by filter: computed once for both slab budgets
        for slab in (1, None):
            got = _prep(vol, slab, "always", quality=quality, shading=shading, storage=dtype, background=bg)
            if got.filter not in wants:
                wants[got.filter] = _legacy(got, vol, quality=quality, shading=shading, storage=dtype, background=bg)
            want = wants[got.filter]
            assert got.padded == want.padded and got.background == want.background
            assert _same(want, got), (shape, quality, shading, dtype, bg, slab)
            assert got.info["threshold"] == pytest.approx(want.info["threshold"], rel=1e-12)
            assert got.info["small_weight"] == pytest.approx(want.info["small_weight"], rel=1e-6)
            assert got.info["marked_fraction"] == pytest.approx(want.info["marked_fraction"], abs=1e-12)
        flt = filters.make_filter(quality)
        assert prep_plan._Plan(shape, flt, shading, dtype, True, P.Budgets(), False).whole
        assert not prep_plan._Plan(shape, flt, shading, dtype, True, P.Budgets(slab_bytes=1), False).whole


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
@pytest.mark.parametrize("shading", [False, True])
def test_marks_render_would_not_use_are_not_computed(quality, shading):
    """render uses the adaptive marks only where more than filters.MIN_MARKED_FRACTION of the
    spectrum is marked; pass 3 bounds their number, and where the bound is below it, pass 4
    computes none (the spectrum is encoded as without adaptive filtering): the images are the
    same to within float16 rounding, and no less accurate."""
    vols = [phantoms.smooth_blobs((26, 24, 22), seed=5), phantoms.ct_box((21, 24, 18)) + 1000.0]
    if phantoms.headsq() is not None:
        vols.append(phantoms.headsq())
    kw = dict(lights=fvr.Light(), ambient=0.3) if shading else {}
    skipped = 0
    for vol in vols:
        full = _prep(vol, marks="always", quality=quality, shading=shading)
        auto = fvr.prepare(vol, quality=quality, shading=shading)
        bound = auto.info["marks"]["at_most"]
        assert full.info["marked_fraction"] <= bound + 1e-12  # a true upper bound
        assert full.info["marks"]["at_most"] <= bound  # auto's may be the window bound (pass 3 not run)
        if bound > fvr.filters.MIN_MARKED_FRACTION:
            assert auto.info["marks"]["computed"]
            assert np.array_equal(auto.data, full.data)
            continue
        skipped += 1
        assert not auto.info["marks"]["computed"] and auto.info["marked_fraction"] == 0.0
        assert full.info["marked_fraction"] <= fvr.filters.MIN_MARKED_FRACTION  # render ignored them
        # the same spectrum but for the mark bits of weak samples (lowest float16 bit)
        assert np.abs(auto.data.view(np.int16).astype(int) - full.data.view(np.int16)).max() <= 1
        for v in VIEWS:
            a, f = fvr.render(auto, v, **kw), fvr.render(full, v, **kw)  # each rendered once
            if not shading:  # (kw is empty: the plain images)
                ref = reference_projection(vol - auto.background, v.matrix, a.shape)
                assert db(a, ref) <= db(f, ref) + 0.05
            assert db(a, f) <= -70  # (-inf: the same)
    if quality != "fast":
        assert skipped  # balanced and high mark few samples on these volumes


@pytest.mark.parametrize("adaptive_db", [None, -15.0])
def test_adaptive_options_and_real_ct(adaptive_db):
    vol = phantoms.headsq()
    if vol is None:
        vol = phantoms.ct_box((40, 36, 32))
    got = _prep(vol, 200_000, "always", quality="fast", adaptive_db=adaptive_db, shading=True)
    want = _legacy(got, vol, quality="fast", adaptive_db=adaptive_db, shading=True)
    assert _same(want, got)
    assert got.info["marked_fraction"] == pytest.approx(want.info["marked_fraction"], abs=1e-9)


def test_constant_volume_marks_as_before():
    vol = np.full((9, 10, 11), 7.0, np.float32)
    for shading in (False, True):
        want = legacy.prepare(vol, shading=shading)
        got = _prep(vol, 1, "always", shading=shading)
        assert _same(want, got)
        assert got.info["marked_fraction"] == want.info["marked_fraction"]


class Lazy:
    """A duck-typed lazy array (like zarr or dask): shape, dtype, slicing; records the reads."""

    def __init__(self, arr, fail_at=None):
        self._a = arr
        self.shape = arr.shape
        self.dtype = arr.dtype
        self.reads = []
        self.fail_at = fail_at

    def __getitem__(self, key):
        assert isinstance(key, slice), key
        z0, z1, _ = key.indices(self.shape[0])
        self.reads.append((z0, z1))
        if self.fail_at is not None and len(self.reads) >= self.fail_at:
            raise OSError("chunk store went away")
        return self._a[key]


def test_inputs_are_read_slab_by_slab(tmp_path):
    vol = (phantoms.smooth_blobs((20, 18, 16), seed=2) * 1000).astype(np.int16)
    want = fvr.prepare(vol, shading=True)
    lazy = Lazy(vol)
    got = fvr.prepare(lazy, shading=True, budgets=P.Budgets(slab_bytes=20_000))
    assert np.array_equal(got.data, want.data) and np.array_equal(got.grad, want.grad)
    assert max(b - a for a, b in lazy.reads) < vol.shape[0]  # never the whole volume
    np.save(tmp_path / "v.npy", vol)
    mm = np.load(tmp_path / "v.npy", mmap_mode="r")
    got = fvr.prepare(mm, shading=True, budgets=P.Budgets(slab_bytes=20_000))
    assert np.array_equal(got.data, want.data) and np.array_equal(got.grad, want.grad)
    # big-endian, read-only, bool and float16 inputs take the same path
    be = vol.astype(">i2")
    be.flags.writeable = False
    assert np.array_equal(fvr.prepare(be).data, fvr.prepare(vol).data)
    b = vol > 500
    assert np.array_equal(fvr.prepare(b).data, fvr.prepare(b.astype(np.uint8)).data)
    h = (vol / 1000).astype(np.float16)
    assert np.array_equal(fvr.prepare(h).data, fvr.prepare(h.astype(np.float32)).data)


def test_optional_zarr_and_dask(tmp_path):
    vol = phantoms.smooth_blobs((16, 14, 12), seed=3).astype(np.float32)
    want = fvr.prepare(vol)
    tried = 0
    try:
        import dask.array as da

        tried += 1
        assert np.array_equal(
            fvr.prepare(da.from_array(vol, chunks=(4, 14, 12)), budgets=P.Budgets(slab_bytes=10_000)).data, want.data
        )
    except ImportError:
        pass
    try:
        import zarr

        tried += 1
        z = zarr.open_array(str(tmp_path / "v.zarr"), mode="w", shape=vol.shape, chunks=(4, 14, 12), dtype="f4")
        z[:] = vol
        assert np.array_equal(fvr.prepare(z, budgets=P.Budgets(slab_bytes=10_000)).data, want.data)
    except ImportError:
        pass
    if not tried:
        pytest.skip("neither dask nor zarr installed (the duck-typed Lazy array stands in for them)")


def test_out_writes_the_spectrum_file(tmp_path):
    vol = phantoms.corner_content((18, 20, 22)) * 50
    want = fvr.prepare(vol, shading=True)
    p = tmp_path / "scan.fvr"
    got = fvr.prepare(vol, shading=True, path=p, budgets=P.Budgets(slab_bytes=30_000))
    assert isinstance(got.data, np.memmap) and isinstance(got.grad, np.memmap)
    assert np.array_equal(got.data, want.data) and np.array_equal(got.grad, want.grad)
    assert sorted(os.listdir(tmp_path)) == ["scan.fvr"]  # no temporary file left
    back = fvr.Spectrum.load(p, verify=True)  # the CRCs check out
    assert np.array_equal(back.data, want.data) and back.info["threshold"] == got.info["threshold"]
    for v in VIEWS:
        assert np.array_equal(fvr.render(back, v), fvr.render(want, v))
    # the same bytes as Spectrum.save's file, header aside
    q = want.save(tmp_path / "saved.fvr")
    a, b = fvr.Spectrum.load(q, mmap=False), fvr.Spectrum.load(p, mmap=False)
    assert np.array_equal(a.data, b.data) and np.array_equal(a.grad, b.grad)


def test_failures_leave_nothing_behind(tmp_path):
    vol = phantoms.smooth_blobs((16, 14, 12), seed=3).astype(np.float32)
    out = tmp_path / "x.fvr"
    with pytest.raises(OSError, match="went away"):
        fvr.prepare(Lazy(vol.astype(np.int16), fail_at=5), path=out, budgets=P.Budgets(slab_bytes=5_000))
    assert list(tmp_path.iterdir()) == []
    bad = vol.copy()
    bad[-1, 3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fvr.prepare(bad, path=out, budgets=P.Budgets(slab_bytes=5_000))
    bad[-1, 3, 3] = np.inf
    with pytest.raises(ValueError, match="Inf"):
        fvr.prepare(Lazy(bad), path=out, budgets=P.Budgets(slab_bytes=5_000))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="does not exist"):
        fvr.prepare(vol, path=tmp_path / "no" / "x.fvr")
    # an error in a late pass (encode) removes the partial file too
    orig = K._encode16_rows

    def boom(*a):
        raise RuntimeError("disk on fire")

    K._encode16_rows = boom
    try:
        with pytest.raises(RuntimeError, match="fire"):
            fvr.prepare(vol, path=out, budgets=P.Budgets(slab_bytes=5_000))
    finally:
        K._encode16_rows = orig
    assert list(tmp_path.iterdir()) == []


def test_sizes_that_cannot_fit_raise_before_allocating(monkeypatch, tmp_path):
    monkeypatch.setattr(prep_plan, "_available_bytes", lambda: 1 << 20)
    with pytest.raises(MemoryError, match="path=FILE"):
        fvr.prepare(np.zeros((64, 64, 64), np.uint8))
    # a 1024^3 lazy volume: refused from its shape alone, nothing read
    lazy = Lazy(np.zeros((2, 2, 2), np.uint16))
    lazy.shape = (1024, 1024, 1024)
    with pytest.raises(MemoryError):
        fvr.prepare(lazy)
    assert lazy.reads == []
    monkeypatch.setattr(prep_plan, "_available_bytes", lambda: 1 << 40)
    import shutil
    from collections import namedtuple

    du = namedtuple("du", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: du(1 << 30, 1 << 30, 1 << 10))
    with pytest.raises(MemoryError, match="disk"):
        fvr.prepare(np.zeros((64, 64, 64), np.uint8), path=tmp_path / "a.fvr")
    assert list(tmp_path.iterdir()) == []


def test_estimate_is_consistent():
    e = P.estimate((600, 512, 512), quality="balanced")
    for k in (
        "padded",
        "peak_bytes",
        "prepare_bytes_per_voxel",
        "spectrum_bytes",
        "spectrum_bytes_per_voxel",
        "file_bytes",
        "seconds",
        "temp_bytes",
        "temp_on_disk",
        "stages",
    ):
        assert k in e
    assert e["padded"] == [750, 640, 640]
    assert 3.8 < e["spectrum_bytes_per_voxel"] < 4.0  # float16 at balanced: <= 4 B/voxel
    ef = P.estimate((600, 512, 512), path=True)
    assert ef["peak_bytes"] < e["peak_bytes"] and ef["file_bytes"] >= ef["spectrum_bytes"]
    es = P.estimate((600, 512, 512), shading=True, storage="float32")
    assert es["spectrum_bytes"] == pytest.approx(4 * e["spectrum_bytes"], rel=1e-3)
    assert P.estimate((1024,) * 3, path=True)["peak_bytes"] < 8e9
    vol = phantoms.ct_box((30, 28, 26))
    spec = fvr.prepare(vol)
    assert spec.nbytes == P.estimate(vol.shape)["spectrum_bytes"]


def test_f16_rounding_is_numpys():
    rng = np.random.default_rng(0)
    bits = np.concatenate(
        [
            rng.integers(0, 2**32, 500_000, dtype=np.uint64).astype(np.uint32),  # random bit patterns
            np.arange(0x33000000, 0x33800000, 7, dtype=np.uint32),  # around 2^-25
            np.arange(0x387F0000, 0x38810000, dtype=np.uint32),  # normal/subnormal edge
            np.arange(0x477F0000, 0x47800100, dtype=np.uint32),
        ]
    )  # towards inf
    x = bits.view(np.float32)
    x = x[np.isfinite(x)]
    x = np.concatenate([x, -x])
    got = np.empty(x.size, np.uint16)
    K._f16_bits_array(x, got)
    with np.errstate(over="ignore"):
        want = x.astype(np.float16).view(np.uint16)
    assert np.array_equal(got, want)


# ----------------------------------------------------------------------------- every finite input
MAGNITUDES = [1e-44, 1e-40, 1e-30, 1e-8, 1.0, 1e8, 1e30, 1e36, 3e37, 3e38]


def _check_render(vol, quality, spacing=(1.0, 1.0, 1.0), **kw):
    spec = fvr.prepare(vol, quality=quality, spacing=spacing, **kw)
    ref_vol = np.asarray(vol, dtype=np.float64) - spec.background
    for v in VIEWS[:1]:
        try:
            img = fvr.render(spec, v)
        except ValueError as exc:
            assert "beyond float32" in str(exc)
            continue
        assert np.isfinite(img).all()
        ref = reference_projection(ref_vol, v.matrix, img.shape, pixel_size=min(spacing), spacing=spacing)
        floor = db(ref.astype(np.float32), ref) if np.any(ref.astype(np.float32) != ref) else -300.0
        assert db(img, ref) <= max(BOUND[quality], floor + 1.0), (vol.dtype, np.abs(vol).max(), db(img, ref), floor)
        lit = fvr.render(spec, v, ambient=0.5, lights=fvr.Light(), depth_cue=0.3) if spec.shading else None
        if lit is not None:
            assert np.isfinite(lit).all()
    return spec


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("mag", MAGNITUDES)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_every_magnitude_renders_right_or_is_refused(mag, dtype):
    base = phantoms.smooth_blobs((14, 12, 16), seed=1)
    vol = (base / base.max() * mag).astype(dtype)
    for storage in ("float16", "float32"):
        try:
            _check_render(vol, "high", storage=storage, shading=storage == "float16")
        except ValueError as exc:
            assert "beyond float32" in str(exc) and mag >= 3e37


@pytest.mark.filterwarnings("error")
def test_magnitudes_beyond_float32_and_integer_extremes():
    base = phantoms.smooth_blobs((12, 10, 14), seed=2)
    b = base / base.max()
    # float64 beyond float32: refused (or rendered) with a clear message, never NaN
    for mag in (1e39, 1e300):
        with pytest.raises(ValueError, match="beyond float32"):
            spec = fvr.prepare(b * mag)
            fvr.render(spec, VIEWS[0])
    with pytest.raises(ValueError, match="below"):  # far below float32: every pixel would be 0
        fvr.prepare(b * 1e-300)
    _check_render(b * 1e-43, "balanced")  # float64 just above: the image is what float32 holds
    for dt in (np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.int64, np.uint64, np.bool_):
        if dt == np.bool_:
            vol = b > 0.3
        else:
            info = np.iinfo(dt)
            vol = (info.min + b * (float(info.max) - info.min) * 0.999).astype(dt)
        _check_render(vol, "balanced", shading=True)
        _check_render(vol, "fast", background="edge")
    # constant backgrounds far from the values, tiny and huge spacings
    _check_render((b * 1e2 + 1e10), "balanced", background="edge")  # float64: b subtracted before float32
    _check_render((b * 1e2 + 2**40).astype(np.int64), "balanced", background=2**40)
    _check_render(b, "balanced", spacing=(1e-30, 2e-30, 1e-30))
    _check_render(b * 1e20, "balanced", spacing=(1e12, 1e12, 2e12))


# ----------------------------------------------------------------------------- storage "auto"
ACC_VIEWS = [
    fvr.View(*a) for a in np.random.default_rng(12345).uniform([-180, -90, -180], [180, 90, 180], size=(3, 3))
] + [fvr.View(0, 0, 0)]


def _worst(vol, spec):
    out = []
    for v in ACC_VIEWS:
        img = fvr.render(spec, v)
        out.append(db(img, reference_projection(vol - spec.background, v.matrix, img.shape)))
    return max(out)


CASES = {
    "corner blobs": lambda: phantoms.corner_content((40, 36, 44), seed=7),
    "corner blobs30": lambda: phantoms.corner_content((30, 30, 30), seed=3, s=1.5),
    "corner cube": lambda: phantoms.corner_cube((24, 24, 24)),
    "smooth": lambda: phantoms.smooth_blobs((28, 24, 30), seed=4),
    "ct box": lambda: phantoms.ct_box((30, 28, 26)),
}


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
@pytest.mark.parametrize("case", ["corner blobs", "corner cube", "smooth"])
def test_auto_storage_keeps_each_presets_bound(quality, case):
    """Content at the box's corners makes float16 rounding the dominant error (the premultiplier
    1/h is largest there): the default storage="auto" predicts it and stores float32 where float16
    would break the preset's bound; the predictions are recorded and an explicit storage honoured.
    The filter's own (aliasing) error there is predicted too, and fast upgrades its filter
    (filters.UPGRADE), so every preset keeps its bound on every case."""
    vol = CASES[case]()
    spec = fvr.prepare(vol, quality=quality)
    st = spec.info["storage"]
    assert st["requested"] == "auto" and st["stored"] == spec.storage and st["bound_db"] == BOUND[quality]
    # float16 where the summed predictions (aliasing, periodised tails, rounding) keep the bound
    # by the margin, or where float32 would not lower them (prep_passes._choose_encoding)
    pred32 = prep_passes._db_sum(st["aliasing_predicted_db"], st["tail_predicted_db"])
    pred16 = prep_passes._db_sum(pred32, st["float16_predicted_db"])
    target = BOUND[quality] - st["required_margin_db"]
    rescues = pred32 <= target or pred16 - pred32 >= prep_passes._F32_GAIN_DB
    assert (spec.storage == "float16") == (pred16 <= target or not rescues)
    assert st["predicted_db"] == pytest.approx(pred16 if spec.storage == "float16" else pred32, abs=0.02)
    assert _worst(vol, spec) <= BOUND[quality]
    s16 = fvr.prepare(vol, quality=quality, storage="float16")
    assert s16.storage == "float16" and s16.info["storage"]["requested"] == "float16"
    if case == "smooth":
        assert spec.storage == "float16"
    # the prediction bounds the measured float16-vs-float32 difference (it is an upper estimate)
    s32 = fvr.prepare(vol, quality=quality, storage="float32")
    diff = max(db(fvr.render(s16, v), fvr.render(s32, v)) for v in ACC_VIEWS)
    assert diff <= st["float16_predicted_db"] + 1.0


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_filter_choice_is_recorded(quality):
    """Every preset records the predicted aliasing error, its bound and the filter it used;
    the prediction is the same whether the profiles come from pass 0 (float input, or
    background="edge") or pass 1 (integer input, balanced and high), for every background."""
    vol = (phantoms.smooth_blobs((21, 18, 24), seed=5) * 1000 + 200).astype(np.int16)
    preds = []
    for v, bg in ((vol, None), (vol.astype(np.float32), None), (vol, "edge"), (vol, 200.0), (vol.astype(float), 200.0)):
        spec = fvr.prepare(v, quality=quality, background=bg)
        fc = spec.info["filter_choice"]
        assert fc["bound_db"] == BOUND[quality] and fc["filter"] == spec.filter.name
        assert fc["preset_filter"] == filters.make_filter(quality).name
        assert fc["upgraded"] is False and spec.filter == filters.make_filter(quality)
        assert isinstance(fc["predicted_db"], float) and fc["predicted_db"] < BOUND[quality]
        preds.append(fc["predicted_db"])
    assert preds[0] == pytest.approx(preds[1], abs=0.02)  # b = 0: the same volume
    assert preds[3] == pytest.approx(preds[4], abs=0.02)  # b = 200 given, int16 and float64
    assert fvr.prepare(np.zeros((6, 7, 8)), quality=quality).info["filter_choice"]["predicted_db"] is None


@pytest.mark.parametrize(
    "shape",
    [(40, 36, 44), (31, 30, 29), (17, 26, 21), (24, 24, 24)],
)
def test_fast_upgrades_its_filter_on_corner_content(shape, tmp_path):
    """Content at the corners breaks fast's bound with its own filter (-23 dB): prepare predicts
    it and takes the stronger filter of filters.UPGRADE (the same padded grid, a wider halo and
    row stride); the spectrum renders within the bound, also after save / load, and its size is
    what estimate() said.  Smooth content keeps the preset's filter."""
    vol = phantoms.corner_content(shape, seed=sum(shape))
    spec = fvr.prepare(vol, quality="fast")
    fc = spec.info["filter_choice"]
    assert fc["upgraded"] is True and fc["predicted_db"] > BOUND["fast"] - aliasing.MARGIN_DB
    sigma, width = filters.UPGRADE["fast"]
    assert (spec.filter.sigma, spec.filter.width) == (sigma, width) and fc["filter"] == spec.filter.name
    assert spec.padded == P.padded_shape(shape, "fast")
    assert spec.halo == width - 1 and spec.row_stride == spec.padded[2] + width - 1
    assert spec.nbytes == P.estimate(shape, quality="fast")["spectrum_bytes"]
    assert _worst(vol, spec) <= BOUND["fast"]
    back = fvr.Spectrum.load(spec.save(tmp_path / "c.fvr"))
    assert back.filter == spec.filter and back.info["filter_choice"] == fc
    for v in ACC_VIEWS[:2]:
        assert np.array_equal(fvr.render(back, v), fvr.render(spec, v))
    smooth = fvr.prepare(phantoms.smooth_blobs(shape, seed=4), quality="fast")
    assert smooth.info["filter_choice"]["upgraded"] is False and smooth.filter == filters.make_filter("fast")
    assert smooth.nbytes <= P.estimate(shape, quality="fast")["spectrum_bytes"]


def test_upgraded_filter_matches_legacy_with_that_filter():
    """Where the upgrade triggers, the streaming prepare (one-plane slabs, shading, edge
    background) is bit-identical to the in-memory one run with the upgraded filter."""
    vol = (phantoms.corner_content((24, 24, 24), seed=2) * 100).astype(np.float32)
    for shading, dtype, bg in [(False, "float16", None), (True, "float32", "edge"), (False, "float32", 0.0)]:
        got = _prep(vol, 1, quality="fast", shading=shading, storage=dtype, background=bg)
        assert got.info["filter_choice"]["upgraded"]
        want = _legacy(got, vol, quality="fast", shading=shading, storage=dtype, background=bg)
        assert _same(want, got)


def test_upgrade_can_be_turned_off():
    """Without an upgrade (the internal config's upgrade=None) the preset's own filter is kept
    (and the prediction still recorded); a custom filter equal to the upgrade is no upgrade,
    and a custom filter gets none by default."""
    vol = phantoms.corner_content((26, 24, 28), seed=1)
    spec = P.run(vol, P.configure(quality="fast", upgrade=None))
    assert spec.info["filter_choice"]["upgraded"] is False and spec.info["filter_choice"]["predicted_db"] > -25
    assert spec.filter == filters.make_filter("fast")
    w4 = filters.kaiser_bessel(*filters.UPGRADE["fast"])
    assert P.configure(quality="fast", filter=w4, upgrade=w4).upgrade is None
    assert P.configure(quality="fast", filter=w4).upgrade is None
    assert P.configure(quality="fast").upgrade == w4
    spec = P.run(vol, P.configure(quality="fast", filter=w4))
    assert spec.info["filter_choice"]["upgraded"] is False and spec.filter == w4


def test_upgrade_keeps_the_padded_grid():
    for q, (sigma, width) in filters.UPGRADE.items():
        assert sigma == filters.PRESETS[q][0] and width > filters.PRESETS[q][1]
