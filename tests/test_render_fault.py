"""A render that comes out non-finite is rendered again once, then an error: never an image (issue
23: never a wrong image)."""

from __future__ import annotations

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import rendering


def test_a_non_finite_view_raises_instead_of_returning(monkeypatch):
    vol = np.zeros((9, 10, 11), np.float32)
    vol[3:6, 3:7, 4:8] = 1.0
    spec = fvr.prepare(vol, quality="fast")
    good = fvr.render(spec, fvr.View(30, 20, 0), 24)
    assert np.isfinite(good).all()
    real = rendering._invert

    def one_nan(total, plan):
        img = real(total, plan)
        img.reshape(-1)[img.size // 2] = np.nan
        return img

    monkeypatch.setattr(rendering, "_invert", one_nan)
    for kw in ({}, {"preview": True}, {"pixel_size": 0.6, "center": (1.0, -1.0)}):
        with pytest.raises(rendering.RenderFault, match="non-finite twice"), pytest.warns(RuntimeWarning):
            fvr.render(spec, fvr.View(30, 20, 0), 24, **kw)


def test_a_transient_fault_is_rendered_again_with_a_warning(monkeypatch):
    vol = np.zeros((9, 10, 11), np.float32)
    vol[3:6, 3:7, 4:8] = 1.0
    spec = fvr.prepare(vol, quality="fast")
    good = fvr.render(spec, fvr.View(30, 20, 0), 24)
    real, calls = rendering._invert, []

    def first_nan(total, plan):
        img = real(total, plan)
        calls.append(1)
        if len(calls) == 1:
            img.reshape(-1)[0] = np.nan
        return img

    monkeypatch.setattr(rendering, "_invert", first_nan)
    with pytest.warns(RuntimeWarning, match="rendered again"):
        again = fvr.render(spec, fvr.View(30, 20, 0), 24)
    assert len(calls) == 2 and np.array_equal(again, good)
