"""prepare says when a preset's bound will not hold (issue 23, "never wrong"): where its predicted
worst-view error misses the bound, an AccuracyWarning at the caller's line and
``info["storage"]["bound_kept"]`` False; where it keeps it, neither."""

import warnings

import pytest

import fvr_numba as fvr
from fvr_numba import filters
from fvr_numba.testing import worst_views as W


@pytest.fixture(scope="module")
def cut_by_faces():
    return W.content_at((25, 28, 26), "faces", d=2.0, s=1.5, seed=1)


def test_high_on_content_cut_by_the_faces_warns_and_records_the_miss(cut_by_faces):
    with pytest.warns(fvr.AccuracyWarning, match=r"quality='high'.*-60 dB bound") as rec:
        spec = fvr.prepare(cut_by_faces, quality="high")
    st = spec.info["storage"]
    assert st["bound_kept"] is False
    assert st["predicted_db"] > filters.BOUND_DB["high"] - st["required_margin_db"]
    assert st["margin_db"] < st["required_margin_db"]
    assert rec[0].filename == __file__  # the caller's line, not the library's


@pytest.mark.parametrize("quality", ["fast", "balanced"])
def test_a_kept_bound_is_silent(cut_by_faces, quality):
    with warnings.catch_warnings():
        warnings.simplefilter("error", fvr.AccuracyWarning)
        spec = fvr.prepare(cut_by_faces, quality=quality)
    st = spec.info["storage"]
    assert st["bound_kept"] is True
    assert st["predicted_db"] <= filters.BOUND_DB[quality] - st["required_margin_db"]
