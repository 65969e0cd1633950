"""Pass 3's window bound (issue 20, "first image fast"): on a small grid, a bound on the adaptive
marks from the pair energies' window sums (numpy) can rule the marks out before pass 3's kernels
are compiled or run; the spectrum's arrays are then those pass 3 would have led to."""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import filters
from fvr_numba import io as fio
from fvr_numba import prep_passes as PP
from fvr_numba import preparation as P
from fvr_numba.kernels import prep as K
from fvr_numba.testing import phantoms


def _vols():
    demo, _ = fio.load_demo()
    noise = np.random.default_rng(4).normal(size=(12, 14, 10)).astype(np.float32)
    return {
        "demo": demo,
        "blobs": phantoms.smooth_blobs((26, 24, 22), seed=5),
        "ct_box": phantoms.ct_box((21, 24, 18)) + 1000.0,
        "corner": phantoms.corner_content((11, 9, 13)) * 100,
        "noise": noise,
    }


@pytest.fixture(scope="module")
def vols():
    return _vols()


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_window_bound_is_never_below_pass3s(vols, quality, monkeypatch):
    """On every spectrum (volume and |grad f|) of these volumes, the window bound is at least
    pass 3's own bound (which is at least the number of marks)."""
    seen = []
    real = PP._threshold

    def threshold(st, s, si):
        bound = PP._window_bound(st, s)
        real(st, s, si)
        seen.append((bound, s.mark_bound, st.n3))

    monkeypatch.setattr(PP, "_threshold", threshold)
    for vol in vols.values():
        for shading in (False, True):
            P.run(vol, P.configure(quality=quality, shading=shading, marks="always"))
    checked = [(b, m, n) for b, m, n in seen if m is not None and b is not None]
    assert len(checked) >= 8
    assert all(b >= m for b, m, _ in checked), checked
    assert any(b < n for b, _, n in checked)  # a bound that says something


def _calls(monkeypatch):
    n = {"opening": 0, "bins": 0}
    real_open, real_tab = K._opening_hist, K._bin_table

    def opening(*a):
        n["opening"] += 1
        return real_open(*a)

    def bins(*a):
        n["bins"] += 1
        return real_tab(*a)

    monkeypatch.setattr(K, "_opening_hist", opening)
    monkeypatch.setattr(K, "_bin_table", bins)
    return n


@pytest.mark.parametrize("shading", [False, True])
def test_ruled_out_marks_skip_pass3s_kernels(vols, shading, monkeypatch):
    demo = vols["demo"]
    n = _calls(monkeypatch)
    got = fvr.prepare(demo, quality="balanced", shading=shading)
    assert n == {"opening": 0, "bins": 0}
    assert not got.info["marks"]["computed"] and got.info["marked_fraction"] == 0.0
    assert got.info["marks"]["at_most"] <= filters.MIN_MARKED_FRACTION
    monkeypatch.setattr(PP, "_marks_ruled_out", lambda st: False)  # pass 3 as before
    want = fvr.prepare(demo, quality="balanced", shading=shading)
    assert n["opening"] > 0
    assert not want.info["marks"]["computed"]
    assert want.info["marks"]["at_most"] <= got.info["marks"]["at_most"]
    assert np.array_equal(got.data, want.data)
    assert (got.grad is None and want.grad is None) or np.array_equal(got.grad, want.grad)
    assert got.scale == want.scale and got.encoding.marked_fraction == want.encoding.marked_fraction == 0.0
    v = fvr.View(30, 20, 10)
    assert np.array_equal(fvr.render(got, v), fvr.render(want, v))


def test_marks_always_and_large_grids_run_pass3(vols, monkeypatch):
    n = _calls(monkeypatch)
    P.run(vols["demo"], P.configure(quality="balanced", marks="always"))
    assert n["opening"] > 0
    n["opening"] = 0
    monkeypatch.setattr(PP, "_WINDOW_CHECK_MAX", 1000)
    fvr.prepare(vols["demo"], quality="balanced")
    assert n["opening"] > 0


def test_marks_still_computed_where_render_uses_them(vols, monkeypatch):
    n = _calls(monkeypatch)
    spec = fvr.prepare(vols["demo"], quality="fast")
    assert n["opening"] > 0 and spec.info["marks"]["computed"]
    assert spec.info["marked_fraction"] > filters.MIN_MARKED_FRACTION
