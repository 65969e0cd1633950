"""A channel view's FFT tail is what its outputs show (issue 22): the prediction of the
periodised band-limited tails for a combination of the stored arrays, from the Grams prepare
keeps, is the prediction for the combination's own projections; the views keep each preset's
bound on their worst view against the exact reference; old files and plain views keep D's tail."""

from __future__ import annotations

import json

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import aliasing, filters
from fvr_numba import channels as C
from fvr_numba import preparation as P
from fvr_numba.spectrum import Spectrum, SpectrumFileError
from fvr_numba.testing import worst_views as W
from fvr_numba.testing.reference import db

KNOTS = (-1000.0, -400.0, 200.0, 800.0)
#: transfer functions on the knots (exact): t at each knot
TFS = {
    "zero on air": (0.0, 0.0, 1.0, 0.5),
    "non-zero on air": (0.4, 0.0, 1.0, 1.0),
    "negative weights": (0.0, 1.0, -1.5, 2.0),
    "soft only": (0.0, 1.0, 0.0, 0.0),
}
VIEWS = W.poses(2, seed=11)  # 2 random, the axis, diagonal and rolled axis views


def _volume(shape, seed):
    """Air (-1000) filling the box's faces; a soft-tissue body with a bone shell inside it, and a
    neck of soft tissue cut by the z = 0 face."""
    rng = np.random.default_rng(seed)
    n = np.array(shape, float)
    z, y, x = np.meshgrid(*[np.arange(k, dtype=float) - (k - 1) / 2 for k in shape], indexing="ij")
    a = 0.36 * n
    r = np.sqrt((z / a[0]) ** 2 + (y / a[1]) ** 2 + (x / a[2]) ** 2)
    body = 1.0 / (1.0 + np.exp((r - 1.0) / 0.06))  # a soft-edged ellipsoid inside the box
    shell = np.exp(-(((r - 0.8) / 0.08) ** 2))  # bone near its surface
    neck = np.exp(-((y - 1.5) ** 2 + (x + 1.0) ** 2) / 8.0) * (z < 0)
    v = -1000.0 + 1100.0 * np.maximum(body, neck) + 600.0 * shell * body + 30.0 * rng.normal(size=shape) * body
    return np.clip(v, KNOTS[0], KNOTS[-1]).astype(np.float32)


def _tf(values):
    return list(zip(KNOTS, values))


_CACHE: dict = {}


def _case(shape, seed, quality):
    key = (shape, seed, quality)
    if key not in _CACHE:
        vol = _volume(shape, seed)
        _CACHE[key] = (vol, fvr.prepare(vol, basis=list(KNOTS), quality=quality))
    return _CACHE[key]


def test_the_grams_give_the_combinations_own_prediction(monkeypatch):
    """c^T GE c / c^T GX c is axis_tail_db of the combination's own projections, whatever the
    signs (both routes: the images, and the kernels' Grams for large images)."""
    vol = _volume((23, 26, 21), 3)
    arrays = C.tents(vol, KNOTS)  # the four channels, then D and three stored ones
    stored = [np.tensordot(np.asarray(KNOTS, np.float32), arrays, axes=1)] + [arrays[i] for i in (0, 1, 3)]
    projs = [aliasing.Projections.of(a) for a in stored]
    sp = (1.0, 1.2, 0.9)
    tails = (0.0, 0.25)
    GX, GE = aliasing.tail_grams(projs, sp, tails)
    monkeypatch.setattr(aliasing, "_GRAM_IMAGE_ELEMS", 0)
    GX2, GE2 = aliasing.tail_grams(projs, sp, tails)
    assert np.allclose(GX2, GX, rtol=1e-5, atol=1e-9 * np.abs(GX).max())
    assert np.allclose(GE2, GE, rtol=1e-4, atol=1e-7 * np.abs(GE).max())
    rng = np.random.default_rng(5)
    for c in [np.eye(4)[0], np.eye(4)[2], rng.normal(size=4), np.abs(rng.normal(size=4))]:
        comb = np.tensordot(c, np.stack(stored), axes=1)
        for k, t in enumerate(tails):
            want = aliasing.axis_tail_db(aliasing.Projections.of(comb), sp, t)
            assert C.combination_db(GE[k], GX, c) == pytest.approx(want, abs=0.01)
    assert C.combination_db(GE[0], GX, np.zeros(4)) == -np.inf
    # the oblique views' envelope likewise (its margin over OBLIQUE_DB folded in)
    EX, EE = aliasing.envelope_grams(projs, sp, (0.5, 4.0))
    for c in [np.eye(4)[0], rng.normal(size=4)]:
        comb = aliasing.Projections.of(np.tensordot(c, np.stack(stored), axes=1))
        for k, t in enumerate((0.5, 4.0)):
            want = aliasing.envelope_db(comb, sp, t) - aliasing.OBLIQUE_DB
            assert C.combination_db(EE[k], EX, c) == pytest.approx(want, abs=0.01)
    # a combination whose terms cancel is not decided by the Grams (None: the caller's safe tail)
    gx, ge = aliasing.tail_grams([projs[1], projs[1]], sp, (0.0,))
    assert C.combination_db(ge[0], gx, [1.0, -1.0 + 1e-3]) is None
    assert C.combination_db(ge[0], gx, [1.0, -0.9]) == pytest.approx(C.combination_db(ge[0], gx, [1.0, 0.0]))


@pytest.mark.filterwarnings("ignore::fvr_numba.AccuracyWarning")  # D's own (air at every face), not the views'
@pytest.mark.parametrize(
    "shape, quality", [((22, 24, 23), "balanced"), ((20, 22, 18), "balanced"), ((19, 22, 21), "fast")]
)
def test_transfer_views_keep_the_bound_on_their_worst_view(shape, quality):
    """Transfer functions zero and non-zero on air, and with negative weights, on a volume whose
    faces are air with content cut by them: each view's worst error against the exact reference
    of t(volume) is within the preset's bound at the tail it takes, and the one zero on air takes
    less than D's."""
    vol, spec = _case(shape, 1, quality)
    bound = filters.BOUND_DB[quality]
    preset = filters.PRESETS[quality].tail
    assert spec.encoding.tail > preset  # D (the raw values, air at the faces) needs a wider tail
    tails = spec.channel_meta["tails"]
    assert tails["data"] == spec.encoding.tail and tails["ladder"][0] == preset
    size = fvr.Renderer(spec).size
    chans = C.tents(vol, KNOTS)
    refs = [[W.reference(chans[k], spec, v, size) for k in range(len(KNOTS))] for v in VIEWS]
    taken = {}
    for name, t in TFS.items():
        r = fvr.Renderer(spec, transfer=_tf(t))
        taken[name] = r.chplan.tail
        worst = max(db(r(v), np.tensordot(np.asarray(t), np.stack(rv), axes=1)) for v, rv in zip(VIEWS, refs))
        assert worst <= bound, (name, quality, r.chplan.tail, round(worst, 2))
    assert taken["zero on air"] < spec.encoding.tail, taken
    assert taken["non-zero on air"] > taken["zero on air"], taken


@pytest.mark.filterwarnings("ignore::fvr_numba.AccuracyWarning")
def test_transfer_on_knots_equals_preparing_t_of_the_volume():
    """At the tail the transfer view takes (below D's), its image is preparing t(volume) directly."""
    vol, spec = _case((22, 24, 23), 1, "balanced")
    tf = _tf(TFS["zero on air"])
    direct = fvr.prepare(np.interp(vol, KNOTS, TFS["zero on air"]).astype(np.float32))
    r = fvr.Renderer(spec, 40, transfer=tf)
    assert r.chplan.tail < spec.encoding.tail
    for v in (fvr.View(20, 30, 0), fvr.View(0, 0, 0), fvr.View(-35, 60, 12)):
        assert db(r(v), fvr.render(direct, v, 40)) < -40


@pytest.mark.filterwarnings("ignore::fvr_numba.AccuracyWarning")
def test_tails_in_the_metadata_files_and_costs(tmp_path):
    vol, spec = _case((22, 24, 23), 1, "balanced")
    v = fvr.View(30, 20, 0)
    per = spec.info["tail"]["channels"]
    assert set(per) == set(spec.channels) and all(t <= spec.encoding.tail for t in per.values())
    # channel images: the widest of the channels' own tails; the plain view and D: D's
    imgs = fvr.Renderer(spec, channels=True)
    assert imgs.chplan.tail == max(per.values())
    assert fvr.Renderer(spec).chplan is None
    assert fvr.Renderer(spec, weights=[*KNOTS]).chplan.tail == spec.encoding.tail  # = D
    # the view's plan and cost use its tail: a smaller grid than D's
    r = fvr.Renderer(spec, transfer=_tf(TFS["zero on air"]))
    plain = fvr.Renderer(spec)
    assert r.cost(v).grid == (r.plan(v).Ly, r.plan(v).Lx) and r.cost(v).grid < plain.cost(v).grid
    same = fvr.Renderer(spec, weights=dict(enumerate(TFS["zero on air"])))  # the same outputs
    assert same.chplan.tail == r.chplan.tail and same.cost(v) == r.cost(v)
    # a file keeps them; one without them (older) keeps D's tail for every view
    spec.save(tmp_path / "b.fvr")
    back = Spectrum.load(tmp_path / "b.fvr")
    assert back.channel_meta["tails"] == spec.channel_meta["tails"]
    assert fvr.Renderer(back, transfer=_tf(TFS["zero on air"])).chplan.tail == r.chplan.tail
    # Grams from before the oblique views' envelope (the 12 axis views only) are read as such
    tails = spec.channel_meta["tails"]
    T, S = len(tails["ladder"]), tails["arrays"]
    GX, GE = C._unpack(tails["gram"], T, S)
    assert GX.shape == (C.TAIL_VIEWS, S, S) and GE.shape == (T, C.TAIL_VIEWS, S, S)
    old = C.pack_tails(GX[:12], GE[:, :12], tails["ladder"], tails["data"], tails["target_db"], tails["alias_db"], 3.0)
    gx, ge = C._unpack(old["gram"], T, S)
    assert gx.shape == (12, S, S) and np.array_equal(ge, GE[:, :12])
    c = fvr.Renderer(spec, transfer=_tf(TFS["zero on air"])).chplan.M
    assert C.view_tail({"tails": old}, c, spec.encoding.tail) <= C.view_tail(spec.channel_meta, c, spec.encoding.tail)
    old = Spectrum.load(tmp_path / "b.fvr")
    old.channel_meta = {k: x for k, x in old.channel_meta.items() if k != "tails"}
    old.save(tmp_path / "old.fvr")
    old = Spectrum.load(tmp_path / "old.fvr")
    ro = fvr.Renderer(old, transfer=_tf(TFS["zero on air"]))
    assert ro.chplan.tail == old.encoding.tail == spec.encoding.tail
    assert ro.plan(v).Ly == plain.plan(v).Ly
    # a damaged tails object is refused when the file is read
    bad = Spectrum.load(tmp_path / "b.fvr")
    bad.channel_meta = json.loads(json.dumps(bad.channel_meta))
    bad.channel_meta["tails"]["gram"] = bad.channel_meta["tails"]["gram"][:-8]
    bad.save(tmp_path / "bad.fvr")
    with pytest.raises(SpectrumFileError, match="bad channel tails"):
        Spectrum.load(tmp_path / "bad.fvr")


def test_no_grams_where_no_view_can_take_less():
    """D's tail the preset's (or fixed): no Grams, every view D's tail; single-channel spectra
    have no channel plan at all."""
    z, y, x = np.mgrid[:20, :22, :18]
    vol = np.exp(-((z - 9.5) ** 2 + (y - 10.5) ** 2 + (x - 8.5) ** 2) / 12.0).astype(np.float32)  # 0 at the faces
    tf = [(0.0, 0.0), (0.5, 1.0), (1.0, 0.2)]
    for spec, tail in (
        (fvr.prepare(vol, basis=[0.0, 0.5, 1.0]), 0.0),
        (P.run(vol, P.configure(basis=3, tail=0.5)), 0.5),
    ):
        assert spec.encoding.tail == tail and spec.channel_meta["tails"] == {"data": tail, "ladder": []}
        assert fvr.Renderer(spec, transfer=tf).chplan.tail == tail
        assert set(spec.info["tail"]["channels"].values()) == {tail}
    plain = fvr.prepare(vol)
    assert fvr.Renderer(plain).chplan is None and "channels" not in plain.info["tail"]
