"""The channel views' slice kernel (kernels/slice_arrays.py): one traversal for all the stored
arrays of a view, against the one-array kernel, its adaptive marks, one compiled signature."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import channel_render as CR
from fvr_numba import extraction as ex
from fvr_numba import filters
from fvr_numba.kernels import slice_arrays as KA


def _db(a, b) -> float:
    e = float(((np.asarray(a, np.float64) - b) ** 2).sum())
    return -np.inf if e == 0 else 10 * np.log10(e / float((np.asarray(b, np.float64) ** 2).sum()))


def _blob(shape):
    """A smooth head-like phantom in HU (air, soft tissue, a bone core): its density spectrum is
    weak over much of the grid, so prepare marks it for the adaptive filter."""
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2 for n in shape], indexing="ij")
    r2 = (z / (shape[0] / 4)) ** 2 + (y / (shape[1] / 4)) ** 2 + (x / (shape[2] / 4)) ** 2
    return (-1000 + 1100 * np.exp(-r2) + 900 * np.exp(-4 * r2)).astype(np.float32)


def _mat(shape, quality):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", filters.AccuracyWarning)
        return fvr.prepare(_blob(shape), units="hu", materials="auto", quality=quality, spacing=(1.0, 0.9, 1.1))


@pytest.fixture(scope="module", params=[(21, 24, 19), (24, 24, 24)], ids=["odd", "even"])
def mats(request):
    return {q: _mat(request.param, q) for q in ("fast", "balanced")}


@pytest.mark.parametrize("quality", ["fast", "balanced"])
def test_marks_keep_the_bound(mats, quality):
    """D's marks are used in channel views (the stored channels have none): the views equal the
    large filter's everywhere (adaptive=False) within the preset's bound, and the counts show
    that the small filter was taken."""
    spec = mats[quality]
    assert spec.encoding.marked_fraction > filters.MIN_MARKED_FRACTION
    bound = filters.BOUND_DB[quality]
    v = fvr.View(20, 30, 0)
    for opts in ({"weights": {"bone": 1.0, "soft": 0.2}}, {"channels": True}, {"drr": True, "kev": 70}):
        img, st = fvr.Renderer(spec, 32, **opts).render_with_stats(v)
        ref, st0 = fvr.Renderer(spec, 32, adaptive=False, **opts).render_with_stats(v)
        assert st["small_samples"] > 0 and st0["small_samples"] == 0, opts
        assert st["small_samples"] + st["large_samples"] == st0["large_samples"], opts
        if img.ndim == 3:  # each channel image within the bound (air and bone carry no marks: equal)
            for c in range(img.shape[0]):
                assert _db(img[c], ref[c]) <= bound, (opts, c)
            assert np.array_equal(img[0], ref[0]) and np.array_equal(img[2], ref[2])
        else:
            assert _db(img, ref) <= bound, opts


def _one_array_reference(spec, arrays, scales, marks, cs, plan, term, unrolled):
    """sum_k cs[:, k] * (the slice of array k by the one-array kernel, slice._extract)."""
    n = cs.shape[0]
    z = np.zeros(1)
    ea = plan.ea if term.phase == 1.0 else plan.ea * term.phase
    ref = np.zeros((plan.rows, plan.cols, n), np.complex128)
    for k, (a, s, m) in enumerate(zip(arrays, scales, marks)):
        out = np.empty((plan.rows, plan.cols, 1), np.complex64)
        coef = (np.ones(1), z, z, z, z, z)
        ex.extract(
            spec, a, a[:1], False, s, 1.0, plan, term.shift, ea, plan.eb, m, unrolled, term.c0, term.c1, coef, out
        )
        ref += out[:, :, :1] * cs[None, None, :, k]
    return ref


@pytest.mark.parametrize("unrolled", [True, False])
@pytest.mark.parametrize("cue", [0.0, 0.6])
def test_one_traversal_equals_the_one_array_kernel(mats, unrolled, cue):
    """Any coefficients over D and the stored channels, with D's marks, with and without the depth
    cue's derivative sums, by the unrolled and the generic gathers: the one-array kernel's slices
    combined, to float rounding; ``add`` accumulates."""
    spec = mats["fast"]
    arrs = CR.stored_arrays(spec)
    arrays = [a for a, _ in arrs]
    scales = [1.0 / s for _, s in arrs]
    marks = [ex.marks_used(spec, True), False, False]
    cs = np.random.default_rng(5).normal(size=(2, 3))
    r = fvr.Renderer(spec, 30, channels=True, depth_cue=cue)
    plan = r.plan(fvr.View(35, -20, 10))
    term = plan.terms[0]
    assert (term.c1 != 0.0) == (cue > 0)
    ref = _one_array_reference(spec, arrays, scales, marks, cs, plan, term, unrolled)
    out = np.empty((plan.rows, plan.cols, 2), np.complex64)
    ea = plan.ea if term.phase == 1.0 else plan.ea * term.phase
    args = (plan, term.shift, ea, plan.eb, unrolled, term.c0, term.c1)
    counts = ex.extract_arrays(spec, arrays, scales, marks, cs, *args, False, out)
    tol = 2e-6 * float(np.abs(ref).max())
    assert np.abs(out - ref).max() <= tol
    assert counts[:, 1].sum() > 0  # D's small-filter samples
    ex.extract_arrays(spec, arrays, scales, marks, cs, *args, True, out)
    assert np.abs(out - 2 * ref).max() <= 2 * tol


def test_one_compiled_signature_for_any_number_of_arrays(mats):
    spec = mats["balanced"]
    v = fvr.View(10, 20, 30)
    fvr.render(spec, v, 24, weights={"bone": 1.0})  # one array
    fvr.render(spec, v, 24, weights={"bone": 1.0, "air": 2.0})  # two
    fvr.render(spec, v, 24, channels=True)  # three, three outputs
    sigs = KA._arrays_tiles.signatures
    dtypes = [s[2].dtype for s in sigs]  # (t0, t1, base, ...)
    assert len(sigs) == len(set(dtypes)) and len(sigs) <= 2


def test_extract_arrays_checks_its_inputs(mats):
    spec = mats["balanced"]
    plan = fvr.Renderer(spec, 16, channels=True).plan(fvr.View())
    t = plan.terms[0]
    out = np.empty((plan.rows, plan.cols, 1), np.complex64)
    args = (plan, t.shift, plan.ea, plan.eb, True, t.c0, t.c1, False, out)
    a = spec.data
    with pytest.raises(ValueError, match="arrays"):
        ex.extract_arrays(spec, [], [], [], np.zeros((1, 0)), *args)
    with pytest.raises(ValueError, match="arrays"):
        ex.extract_arrays(spec, [a, a[:-1]], [1.0, 1.0], [False, False], np.ones((1, 2)), *args)
    with pytest.raises(ValueError, match="coef"):
        ex.extract_arrays(spec, [a, a], [1.0, 1.0], [False, False], np.ones((2, 2)), *args)


def test_compile_ahead_matches_what_channel_views_pass(mats):
    """The warm-up compiles the channel kernel with exactly the types channel views pass (both
    storages, D's marks or none, a depth cue, a file's read-only arrays): no signature after."""
    from fvr_numba.kernels import warm

    for dt in (np.uint16, np.uint32):
        warm.compile_extract_arrays(dt)
    before = len(KA._arrays_tiles.signatures)
    f32 = fvr.prepare(_blob((12, 11, 10)), units="hu", materials="auto", storage="float32")
    ro = fvr.prepare(_blob((12, 11, 10)), units="hu", materials="auto")
    for a in [ro.data, *ro.channel_data.values()]:
        a.flags.writeable = False  # as a memory-mapped spectrum
    v = fvr.View(20, 10, 0)
    for s in (mats["fast"], f32, ro):
        assert {a.dtype for a in (s.data, *s.channel_data.values())} == {s.data.dtype}
        fvr.render(s, v, 20, weights={"bone": 1.0, "soft": 0.5})
        fvr.render(s, v, 20, channels=True, depth_cue=0.4)
        fvr.render(s, v, 20, drr=True, kev=60, adaptive=False)
    assert f32.data.dtype == np.uint32 and len(KA._arrays_tiles.signatures) == before
