"""Every kernel read stays inside its arrays (issue 23: never a wrong image).

A read past an array's end returns the heap's bytes: harmless when they are finite and weighted
by zero, a whole view NaN when they are not -- bench.images saw that in ~1 of 8 runs, the CI once.
Here the stored arrays and the filter tables sit inside NaN guards (fvr_numba.testing.bounds), so
any such read makes the view non-finite every time (RenderFault), and the guarded images must
equal the ordinary ones bit for bit."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import filters
from fvr_numba.kernels import slice as KS
from fvr_numba.testing.bounds import guarded_spectrum, guarded_tables


def _blob(shape=(23, 30, 27), w=30.0):
    z, y, x = np.mgrid[: shape[0], : shape[1], : shape[2]].astype(np.float32)
    c = [(n - 1) / 2 for n in shape]
    return np.exp(-((z - c[0]) ** 2 + (y - c[1]) ** 2 / 2 + (x - c[2]) ** 2) / w) * 100


def _rounds_to_one(plan, W) -> int:
    """Samples of ``plan`` whose table row is TABLE_RES (their fraction rounds to exactly 1), by the
    kernel's own _first_tap / _tabpos: the samples that read table row TABLE_RES + 1."""
    res = float(filters.TABLE_RES)
    n = 0
    for t in plan.terms:
        for j in range(plan.rows):
            b = j if j < plan.rows - plan.rows // 2 else j - plan.rows
            for a in range(plan.cols):
                for ax in range(3):
                    g = float(a * plan.gu[ax] + b * plan.gw[ax] + t.shift[ax])
                    n += KS._tabpos(g, KS._first_tap(g, W), W, res)[0] == filters.TABLE_RES
    return n


def test_the_tables_hold_the_row_a_fraction_of_one_reads():
    for spec in (fvr.prepare(_blob((9, 10, 11)), quality=q) for q in ("fast", "balanced", "high")):
        f = spec.filter
        T, dT = filters.tables(f)
        assert T.shape == dT.shape == (filters.TABLE_RES + 2, filters.LANES)
        assert np.isfinite(T).all() and np.isfinite(dT).all()
        # the guard row is phi one step further along (its weight is zero when it is read)
        off = (f.width / 2.0 - 1.0) + (filters.TABLE_RES + 1) / filters.TABLE_RES - np.arange(f.width)
        np.testing.assert_allclose(T[-1, : f.width], filters.phi(off, f), rtol=1e-6, atol=1e-12)


def test_a_face_aligned_preview_reads_the_guard_row_and_stays_exact(monkeypatch):
    spec = fvr.prepare(_blob(), quality="high", storage="float16")
    view = fvr.View(90, 0, 90)
    r = fvr.Renderer(spec, 48, preview=True)
    # the case this test is about: positions 2 - 2^-52 whose fraction rounds to 1 (without the
    # guard row the kernel read 8 floats past the table)
    assert _rounds_to_one(r.plan(view), spec.filter.width) > 0
    plain = r(view)
    monkeypatch.setattr(filters, "tables", guarded_tables(filters.tables))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # not even one render again
        guarded = fvr.Renderer(guarded_spectrum(spec), 48, preview=True)(view)
    assert np.isfinite(guarded).all()
    assert np.array_equal(guarded, plain)


_LIGHT = [fvr.Light(direction=(1, 0, 0))]
_OPTS = [
    {},
    {"preview": True},
    {"depth_cue": 0.5},
    {"depth_cue": 0.4, "depth_cue_mode": "sine"},
    {"clip": True},
    {"pixel_size": 0.6, "center": (1.0, -2.0)},
    {"lights": _LIGHT, "ambient": 0.2, "depth_cue": 0.3},
    {"model": "voxel"},
    {"model": "trilinear"},
]
_VIEWS = [fvr.View(90, 0, 90), fvr.View(0, 90, 0), fvr.View(45, 0, 90), fvr.View(180, 45, 0), fvr.View(33.3, 15, 15)]


@pytest.mark.parametrize("quality", ["fast", "high"])
def test_every_mode_reads_inside_its_arrays(monkeypatch, quality):
    vol = _blob((15, 18, 13), w=10.0)  # (wider, high takes tail 8: the same reads, 9x the samples)
    specs = {st: fvr.prepare(vol, quality=quality, storage=st, shading=True) for st in ("float16", "float32")}
    want = {
        (st, i, k): fvr.render(s, v, 17 + (i % 2) * 15, **o)
        for st, s in specs.items()
        for i, v in enumerate(_VIEWS)
        for k, o in enumerate(_OPTS)
    }
    monkeypatch.setattr(filters, "tables", guarded_tables(filters.tables))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for st, s in specs.items():
            g = guarded_spectrum(s)
            for i, v in enumerate(_VIEWS):
                for k, o in enumerate(_OPTS):
                    assert np.array_equal(fvr.render(g, v, 17 + (i % 2) * 15, **o), want[st, i, k]), (st, v, o)


def test_channel_views_read_inside_their_arrays(monkeypatch):
    ct = np.full((14, 16, 12), -1000.0, np.float32)
    ct[3:11, 4:12, 3:9] = 40
    ct[5:9, 6:10, 5:7] = 900
    mat = fvr.prepare(ct, units="hu", materials="auto")
    basis = fvr.prepare(_blob((14, 16, 12)), basis=4)
    cases = [
        (mat, {"drr": True}),
        (mat, {"channels": True}),
        (mat, {"weights": {"bone": 1.0}}),
        (basis, {"channels": True}),
        (basis, {"transfer": [(0, 0), (50, 1), (100, 0)]}),
        (mat, {"drr": True, "kvp": 100, "model": "voxel"}),
        (basis, {"channels": True, "model": "trilinear"}),
    ]
    sizes = (16, 24)
    want = [[fvr.render(s, v, n, **o) for v in _VIEWS for n in sizes] for s, o in cases]
    monkeypatch.setattr(filters, "tables", guarded_tables(filters.tables))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for (s, o), w in zip(cases, want):
            g = guarded_spectrum(s)
            got = [fvr.render(g, v, n, **o) for v in _VIEWS for n in sizes]
            for v, a, b in zip([v for v in _VIEWS for _ in sizes], got, w):
                assert np.array_equal(a, b), (v, o)
