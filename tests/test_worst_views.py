"""Every preset's bound holds on the WORST view (issue 23, "Fidelity"): content at the box's
faces, edges and corners, odd / even and non-cubic shapes, against the exact band-limited
reference over a fixed seeded set of poses (random rotations plus the axis and diagonal views);
the predictions and the margin are recorded in ``spec.info["storage"]``."""

import dataclasses

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import filters, prep_passes
from fvr_numba.testing import phantoms
from fvr_numba.testing import worst_views as W

VIEWS = W.poses(24, seed=7)  # 24 random, 3 axis, 4 body- and 6 face-diagonal views

CASES = {
    "faces 25x28x26": lambda: W.content_at((25, 28, 26), "faces", d=2.0, s=1.5, seed=1),
    "faces s3 28x30x29": lambda: W.content_at((28, 30, 29), "faces", d=3.0, s=3.0, seed=2),
    "edges 28x25x27": lambda: W.content_at((28, 25, 27), "edges", d=2.0, s=1.5, seed=3),
    "corners 26^3": lambda: W.content_at((26, 26, 26), "corners", d=2.0, s=1.5, seed=4),
    "corners 24x29x27": lambda: W.content_at((24, 29, 27), "corners", d=1.0, s=2.0, seed=5),
    "faces+ 27x24x29": lambda: W.content_at((27, 24, 29), "faces+", d=2.0, s=2.0, seed=6),
    "corner blobs 17x26x21": lambda: phantoms.corner_content((17, 26, 21), seed=64),
    "smooth 24x26x22": lambda: phantoms.smooth_blobs((24, 26, 22), seed=7),
}


_REFS: dict = {}


def _references(case, vol, spec):
    """The exact references of a case's views, computed once for its three presets (they depend
    on the volume, its background and the image size only)."""
    key = (case, spec.background, tuple(spec.spacing))
    if key not in _REFS:
        size = fvr.Renderer(spec).size
        _REFS[key] = [W.reference(vol, spec, v, size) for v in VIEWS]
    return _REFS[key]


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_every_preset_keeps_its_bound_on_the_worst_view(case, quality):
    """fast and balanced keep their bound on every case (prepare widens the FFT tail, stores
    float32, or upgrades fast's filter where its predictions ask); high keeps it wherever
    prepare predicts it does, and otherwise records the miss; balanced's predictions are upper
    estimates of its worst view (content cut by the faces rings beyond the footprint without
    end: -60 dB would take a grid many times the image, see bench/worst_views.py --tails)."""
    vol = CASES[case]()
    spec = fvr.prepare(vol, quality=quality)
    errors = W.view_errors(vol, spec, VIEWS, refs=_references(case, vol, spec))
    worst = float(errors.max())
    bound = filters.BOUND_DB[quality]
    if quality == "high":  # the 6x reference's own error (-67 to -75 dB) moves -60 by 2-3 dB: the
        # worst views again against a 12x one (-74.6 dB or less from a 24x one: bench.worst_views)
        worst = W.long_worst(vol, spec, VIEWS, None, errors, grid=12)["worst"]
    st = spec.info["storage"]
    assert st["stored"] == spec.storage and st["bound_db"] == bound
    assert st["margin_db"] == pytest.approx(bound - st["predicted_db"], abs=0.011)
    kept = st["predicted_db"] <= bound - st["required_margin_db"]
    if quality != "high" or kept:
        assert worst <= bound, (case, quality, spec.storage, spec.encoding.tail, round(worst, 2), st)
    if quality == "balanced":  # its predictions are upper estimates (fast's aliasing rings at the
        # band edge too, up to 4 dB above them; high's worst views, from -42 dB on content cut at
        # the corners, are beyond what the axis views' computed tails and the reference resolve)
        assert worst <= st["predicted_db"] + 1.0, (case, quality, round(worst, 2), st)
    assert spec.info["tail"]["used"] == spec.encoding.tail >= filters.PRESETS[quality].tail


def test_float16_marks_never_take_an_unmarked_sample():
    """The adaptive filter on a float16 spectrum takes the small filter at exactly the samples
    the float32 spectrum (whose unmarked samples all have a clear mark bit) does: render's
    threshold is the middle of the marks' guard band.  At its top (as before), samples just
    above it whose low bits happen to be set were taken too (10 dB more error on some views)."""
    vol = W.content_at((40, 48, 44), "faces", d=3.0, s=4.0, seed=1)
    s16 = fvr.prepare(vol, storage="float16")
    s32 = fvr.prepare(vol, storage="float32")
    assert s16.encoding.marked_fraction > filters.MIN_MARKED_FRACTION  # render uses the marks
    top = dataclasses.replace(
        s16,
        encoding=dataclasses.replace(s16.encoding, threshold_stored=s16.encoding.threshold_stored * prep_passes._GUARD),
    )
    wrong = 0
    for v in W.poses(30):  # (random views 6 and 27 took wrong samples at the top of the band)
        n16 = fvr.Renderer(s16).render_with_stats(v)[1]["small_samples"]
        n32 = fvr.Renderer(s32).render_with_stats(v)[1]["small_samples"]
        assert n16 == n32
        wrong += fvr.Renderer(top).render_with_stats(v)[1]["small_samples"] != n32
    assert wrong  # the old threshold does take unmarked samples on this volume


def test_storage_records_its_predictions():
    smooth = phantoms.smooth_blobs((20, 18, 22), seed=2)
    corners = phantoms.corner_cube((24, 24, 24))
    a = fvr.prepare(smooth, quality="balanced").info["storage"]
    b = fvr.prepare(corners, quality="balanced").info["storage"]
    assert a["stored"] == "float16" and b["stored"] == "float32"
    for st in (a, b):
        assert {"float16_predicted_db", "float16_bare_db", "aliasing_predicted_db", "predicted_db", "margin_db"} <= set(
            st
        )
    assert b["float16_predicted_db"] > a["float16_predicted_db"]
    # an explicit storage is honoured, with the prediction of what it gives
    forced = fvr.prepare(corners, quality="balanced", storage="float16").info["storage"]
    assert forced["stored"] == "float16" and forced["margin_db"] < b["margin_db"]
    assert np.isfinite(forced["predicted_db"])


def test_the_tail_prediction_is_the_axis_views_error():
    """aliasing.axis_tail_db computes the periodised band-limited tails of the axis views from
    the projections: on a CT box with air at -1000 (no background: its edges ring), View(0, 0,
    0) at the default size has that error with the preset's tail and less with a wider one; and
    prepare widens balanced's tail until the prediction keeps the bound."""
    from fvr_numba import aliasing
    from fvr_numba import preparation as P
    from fvr_numba.testing.reference import db, reference_projection

    vol = phantoms.ct_box((20, 24, 22))
    proj = aliasing.Projections.of(vol)
    preds = [aliasing.axis_tail_db(proj, (1.0, 1.0, 1.0), t) for t in (0.0, 0.5, 2.0)]
    assert preds[0] > preds[1] > preds[2]
    memo = {}  # prepare's: the axes' kernels kept between tails, the same figures
    assert [aliasing.axis_tail_db(proj, (1.0, 1.0, 1.0), t, memo) for t in (0.0, 0.5, 2.0)] == preds
    assert len(memo) == 6  # three axes x two parities of the image
    v = fvr.View(0, 0, 0)
    for t, pred in zip((0.0, 0.5, 2.0), preds):
        spec = P.run(vol, P.configure(storage="float32", tail=t))
        img = fvr.render(spec, v)
        ref = reference_projection(vol, v.matrix, img.shape, L=(6 * img.shape[0] + 1, 6 * img.shape[1] + 1))
        # (with the filter's own error, which the wide tail leaves)
        assert db(img, ref) <= prep_passes._db_sum(pred, spec.info["storage"]["aliasing_predicted_db"]) + 0.5
        if t == 0.0:
            assert db(img, ref) >= pred - 1.0  # the worst of the axis views: this one, here
    auto = fvr.prepare(vol)
    assert auto.encoding.tail > filters.PRESETS["balanced"].tail
    assert auto.info["storage"]["tail_predicted_db"] <= filters.BOUND_DB["balanced"] - 1.0
    want = aliasing.tail_db(proj, (1.0, 1.0, 1.0), auto.encoding.tail)
    assert auto.info["storage"]["tail_predicted_db"] == pytest.approx(want, abs=0.01)
    assert want >= aliasing.axis_tail_db(proj, (1.0, 1.0, 1.0), auto.encoding.tail) + aliasing.OBLIQUE_DB


def test_oblique_views_are_predicted_by_the_periods_phase_envelope():
    """At tail 4 the axis views of content at the corners of a 17x26x21 box sit at the period's
    lucky phase (their prediction -67.5 dB with OBLIQUE_DB) while an oblique view measures -59.9
    (against a 24x reference): aliasing.tail_db takes the phase envelope, which bounds it; and
    ``high`` lengthens the tail (to 8) and says where even that is not predicted to keep -60 dB."""
    from fvr_numba import aliasing
    from fvr_numba import preparation as P

    vol = W.content_at((17, 26, 21), "corners", d=3.0, s=2.5, seed=19)
    proj = aliasing.Projections.of(vol)
    spec = P.run(vol, P.configure(quality="high", storage="float32", tail=4.0))
    views = W.poses(60)
    errors = W.view_errors(vol, spec, views)
    worst = W.long_worst(vol, spec, views, None, errors, grid=12)["worst"]
    axis = aliasing.axis_tail_db(proj, (1, 1, 1), 4.0) + aliasing.OBLIQUE_DB
    assert worst > axis + 5.0  # what the axis views alone predicted
    assert worst <= aliasing.tail_db(proj, (1, 1, 1), 4.0) + 0.5
    with pytest.warns(fvr.AccuracyWarning, match="high"):
        auto = fvr.prepare(vol, quality="high")
    st = auto.info["storage"]
    assert auto.encoding.tail == 8.0 and st["bound_kept"] is False
    assert st["tail_predicted_db"] == pytest.approx(aliasing.tail_db(proj, (1, 1, 1), 8.0), abs=0.01)


def test_the_tail_prediction_is_bounded_by_the_volume_not_its_default_view(monkeypatch):
    """A thin spacing makes the default view thousands of pixels (16^3 at 0.00277, 1, 1: 8169);
    the prediction's cost stays that of the volume's projections: past _IMAGE_PIXELS it comes
    from the kernels' Gram matrices (the same energies as the images, float64), and the image
    side is capped at render's largest size (before: 44 s and 1.9 GB for that upload)."""
    import tracemalloc

    from fvr_numba import aliasing

    vol = W.content_at((17, 20, 19), "faces", d=2.0, s=1.5, seed=2)
    proj = aliasing.Projections.of(vol)
    for sp in ((1.0, 1.0, 1.0), (2.0, 0.7, 1.0)):  # both ways agree where both are affordable
        a = aliasing.axis_tail_db(proj, sp, 0.5)
        monkeypatch.setattr(aliasing, "_IMAGE_PIXELS", 0)
        b = aliasing.axis_tail_db(proj, sp, 0.5)
        monkeypatch.undo()
        assert b == pytest.approx(a, abs=0.01) and a > -60
    tracemalloc.start()
    thin = aliasing.axis_tail_db(proj, (0.00277, 1.0, 1.0), 0.0)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert np.isfinite(thin) and peak < 64 << 20, peak  # the images alone were 8192^2 x 4 B each
    huge = aliasing.axis_tail_db(proj, (1e-9, 1.0, 1.0), 0.0)  # a side of 2e10 pixels: as 8192
    assert np.isfinite(huge)
