"""Views zoomed below the voxel keep the preset's bound (issue 23 item 8, "every preset's bound
held on the worst view"): the band limit's edge then lies inside the image's band and the
periodised tails ring on every pixel, swinging with the grid period's phase; ``prepare`` stores
a table of tails by zoom (``spec.encoding.zoom_tails``, from the phase-worst envelope
:func:`fvr_numba.aliasing.zoomed_tail_db`) and the plan takes its zoom's entry."""

import dataclasses
import json
import warnings

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import aliasing, filters, planning
from fvr_numba import preparation as P
from fvr_numba.spectrum import Encoding, SpectrumFileError
from fvr_numba.testing import worst_views as W
from fvr_numba.testing.reference import _odd_len, db, reference_projection

#: content 4 voxels inside the faces: at high its default views keep -60 dB with tail 2, and
#: its zoomed ones need more
VOL = W.content_at((24, 26, 25), "faces", d=5.0, s=3.0, seed=1)


@pytest.fixture(scope="module")
def high():
    with warnings.catch_warnings():
        warnings.simplefilter("error", filters.AccuracyWarning)  # its prediction keeps the bound
        return fvr.prepare(VOL, quality="high")


def _reference(view, size, pixel, grid):
    diag = float(np.sqrt(sum(n * n for n in VOL.shape))) / pixel
    L = tuple(_odd_len(grid * max(m, diag) + 8) for m in size)
    return reference_projection(VOL, view.matrix, size, pixel_size=pixel, L=L)


def test_a_zoomed_axis_view_keeps_minus_60_db_where_tail_1_misses(high):
    """At the zoom where a tail-1 grid's phase is worst (found from the computed axis views), the
    roll-0 axis views of the spectrum high prepared keep -60 dB against a converged reference
    (grids 12 and 24 agree 15 dB below the bound), where the tail high used for every view
    before (1, its preset's) misses it."""
    st = high.info["storage"]
    assert st["bound_kept"] and st["zoomed_bound_kept"]
    proj = aliasing.Projections.of(VOL)
    zooms = np.round(np.linspace(0.5, 0.95, 46), 3)
    z = float(zooms[int(np.argmax([aliasing.axis_tail_db(proj, (1, 1, 1), 1.0, zoom=z) for z in zooms]))])
    with pytest.warns(filters.AccuracyWarning):  # (tail 1 misses at the default pixel too)
        tail1 = P.run(VOL, P.configure(quality="high", storage=high.storage, tail=1.0))
    size = fvr.Renderer(high, pixel_size=z).size
    worst, worst1 = -np.inf, -np.inf
    for v in W.poses(0)[-3:]:  # the three axis views at roll 0
        ref, ref24 = _reference(v, size, z, 12), _reference(v, size, z, 24)
        assert db(ref, ref24) <= -75.0  # the reference is converged
        worst = max(worst, db(fvr.render(high, v, pixel_size=z), ref24))
        worst1 = max(worst1, db(fvr.render(tail1, v, pixel_size=z), ref24))
    assert worst1 > filters.BOUND_DB["high"], (z, worst1)
    assert worst <= filters.BOUND_DB["high"], (z, worst)
    assert fvr.Renderer(high, pixel_size=z).plan(fvr.View()).Lx > fvr.Renderer(tail1, pixel_size=z).plan(fvr.View()).Lx


def test_the_plans_tail_grows_with_zoom(high):
    """The plan takes the spectrum's tail at the default pixel and above, the table's entry at
    the next smaller pixel below it; the grid and the predicted cost follow.  A fixed tail has
    no table: every view takes it (the behaviour of files from before the table)."""
    enc = high.encoding
    assert [z for z, _ in enc.zoom_tails] == list(aliasing.ZOOMS) + [0.0]
    tails = [t for _, t in enc.zoom_tails]
    assert tails == sorted(tails) and tails[0] > enc.tail

    def plain(tail):  # the spectrum with one tail for every view
        return W.one_tail(high, tail)

    v = fvr.View(0, 0, 0)
    grids = {}
    for ps in (1.6, 1.0, 0.9, 0.6, 0.3):
        r = fvr.Renderer(high, size=64, pixel_size=ps)
        grids[ps] = r.cost(v).grid
        assert (r.plan(v).Ly, r.plan(v).Lx) == grids[ps]
        want = enc.tail if ps >= 1.0 else planning.zoom_tail(enc, ps)
        assert grids[ps] == fvr.Renderer(plain(want), size=64, pixel_size=ps).cost(v).grid
    assert grids[0.9] != fvr.Renderer(plain(enc.tail), size=64, pixel_size=0.9).cost(v).grid
    assert planning.zoom_tail(enc, 0.9) == tails[0] and planning.zoom_tail(enc, 0.3) == tails[-1]
    with pytest.warns(filters.AccuracyWarning):
        fixed = P.run(VOL, P.configure(quality="high", tail=1.0))
    assert fixed.encoding.zoom_tails == () and "zoomed" not in fixed.info["storage"]
    assert planning.zoom_tail(fixed.encoding, 0.3) == 1.0
    # the lookup: the first entry whose zoom is at most the view's, never below the tail
    e = Encoding(tail=1.0, zoom_tails=((0.85, 0.5), (0.7, 2.0), (0.5, 3.0), (0.0, 4.0)))
    got = [planning.zoom_tail(e, z) for z in (2.0, 1.0, 0.99, 0.85, 0.8, 0.7, 0.6, 0.5, 0.49, 0.01)]
    assert got == [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0]


def test_a_file_round_trip_keeps_the_table(high, tmp_path):
    """The table is written in the encoding and read back; a header without it (files from
    before it) loads with none and renders every view with the spectrum's tail; a malformed
    one is refused naming the field."""
    path = high.save(tmp_path / "z.fvr")
    back = fvr.Spectrum.load(path)
    assert back.encoding == high.encoding and back.encoding.zoom_tails == high.encoding.zoom_tails
    v = fvr.View(20, 10, 0)
    assert np.array_equal(fvr.render(back, v, pixel_size=0.6), fvr.render(high, v, pixel_size=0.6))
    hdr = high.encoding.to_header()
    assert hdr["zoom_tails"] == [list(p) for p in high.encoding.zoom_tails]
    json.dumps(hdr)
    old = dataclasses.replace(high.encoding, zoom_tails=())
    assert "zoom_tails" not in old.to_header()
    older = dataclasses.replace(high, encoding=old)
    back_old = fvr.Spectrum.load(older.save(tmp_path / "old.fvr"))
    assert back_old.encoding.zoom_tails == ()
    tail_only = fvr.Renderer(back_old, pixel_size=0.6).plan(v).Lx
    assert tail_only < fvr.Renderer(back, pixel_size=0.6).plan(v).Lx
    for bad in (
        [[0.5]],
        [[0.5, "x"]],
        "0.5",
        [[0.7, 1.0], [0.85, 2.0], [0.0, 2.0]],
        [[0.5, 1.0]],
        [[1.5, 1.0], [0.0, 1.0]],
    ):
        with pytest.raises(SpectrumFileError, match="zoom_tails"):
            Encoding.from_header(dict(hdr, zoom_tails=bad), "z.fvr")


def test_the_envelope_bounds_every_zoom_of_the_axis_views():
    """zoomed_tail_db's limit (the grid's 8-pixel margin left out) at the pixels of the table's
    largest zoom is an upper estimate of the computed axis views' tail error at every zoom below
    the voxel (a fine sweep from 0.99 to 0.2, where the period's phase swings it by 5-20 dB;
    measured within 0.1 dB at worst, asserted to 0.5: OBLIQUE_DB and prepare's margin are above
    it), anisotropic spacing included; tail 0 has no such limit (its error grows as the pixel
    shrinks), so the table keeps it only at the zooms where it is computed to keep the bound."""
    cases = [
        (W.content_at((25, 28, 26), "faces", d=2.0, s=1.5, seed=1), (1.0, 1.0, 1.0)),
        (W.content_at((17, 30, 26), "faces", d=3.0, s=2.0, seed=3), (2.0, 0.9, 1.0)),
    ]
    zooms = np.arange(0.2, 0.99, 0.02)
    for vol, sp in cases:
        proj = aliasing.Projections.of(vol)
        for tail in (0.5, 1.0, 4.0):
            sweep = [aliasing.axis_tail_db(proj, sp, tail, zoom=z) for z in zooms]
            assert max(sweep) - min(sweep) > 5.0  # the phase's swing
            lim = aliasing.zoomed_tail_db(proj, sp, tail, aliasing.ZOOMS[0], limit=True)
            assert max(sweep) <= lim + 0.5, (tail, max(sweep), lim)
        z0 = [aliasing.axis_tail_db(proj, sp, 0.0, zoom=z) for z in (0.5, 0.2)]
        assert z0[1] > z0[0] + 2.0
    with pytest.raises(ValueError, match="zoom"):
        aliasing.zoomed_tail_db(proj, sp, 1.0, 1.5)
    assert np.isfinite(aliasing.zoomed_tail_db(proj, sp, 1.0, 1.0))  # zoom 1: the default pixel's envelope
    # the table (the last case, a target between its zooms' tail-0 figures): tail 0 at the zooms
    # whose own figure keeps it, largest first, then the limit's tail (the smallest positive one)
    own = [aliasing.zoomed_tail_db(proj, sp, 0.0, z) + aliasing.OBLIQUE_DB for z in aliasing.ZOOMS]
    assert own == sorted(own)  # (tail 0 rings more as the pixel shrinks)
    target = 0.5 * (own[0] + own[1])
    pairs, rows = aliasing.zoom_table(proj, sp, 0.0, -np.inf, target)
    assert pairs == ((aliasing.ZOOMS[0], 0.0), (aliasing.ZOOMS[1], 0.5), (aliasing.ZOOMS[2], 0.5), (0.0, 0.5))
    assert rows[0]["predicted_db"] == pytest.approx(own[0], abs=0.01) and all(r["kept"] for r in rows)
    assert rows[-1]["predicted_db"] == pytest.approx(
        aliasing.zoomed_tail_db(proj, sp, 0.5, aliasing.ZOOMS[0], limit=True) + aliasing.OBLIQUE_DB, abs=0.01
    )


def test_where_even_the_cap_misses_info_says_so_and_the_warning_names_zoomed_views(monkeypatch):
    """With the tails above ZOOM_FREE_TAIL ruled out (as for a volume whose diagonal times 1 + 8
    exceeds ZOOM_MAX_PERIOD), content 2 voxels inside the faces misses at every zoom."""
    monkeypatch.setattr(aliasing, "ZOOM_MAX_PERIOD", 0.0)
    vol = W.content_at((25, 28, 26), "faces", d=2.0, s=1.5, seed=1)
    with pytest.warns(filters.AccuracyWarning, match="zoomed below the voxel"):
        spec = fvr.prepare(vol, quality="high")
    st = spec.info["storage"]
    assert st["zoomed_bound_kept"] is False
    cap = aliasing.zoom_tail_cap(vol.shape, spec.spacing, spec.encoding.tail)
    assert cap == max(aliasing.ZOOM_FREE_TAIL, spec.encoding.tail)
    for row in st["zoomed"]:
        assert row["tail"] == cap and row["kept"] is False
        assert row["predicted_db"] > filters.BOUND_DB["high"] - st["required_margin_db"]
    assert spec.encoding.zoom_tails == tuple((r["zoom"], r["tail"]) for r in st["zoomed"])


def test_the_cap_by_the_period_and_the_worst_zoomed_view_against_the_exact_oracle():
    """Tails above 4 go to volumes whose period (diagonal x (1 + tail)) stays within
    ZOOM_MAX_PERIOD: 32 at a 45-voxel diagonal, 16 at 64^3, 8 at 128^3, 4 at 256^3 (whose tail 16
    would be a ~2.9 GB view).  The same content as above now takes tail 16 and keeps -60 dB on its
    worst zoomed view, measured against the oracle without a period (reference.exact_projection:
    -68.5 dB over the 4 views here at zooms 0.73 and 0.5, and over 12); against a DFT reference on
    a 16x grid the measure would carry that grid's own wrapped tails."""
    pytest.importorskip("finufft")
    from fvr_numba.testing.reference import exact_projection

    caps = [aliasing.zoom_tail_cap((n, n, n), (1, 1, 1)) for n in (26, 64, 128, 256)]
    assert caps == [32.0, 16.0, 8.0, 4.0]
    assert aliasing.zoom_tail_cap((256,) * 3, (1, 1, 1), tail=8.0) == 8.0  # never below its own
    assert aliasing.zoom_tail_cap((64, 64, 64), (2.0, 2.0, 2.0)) == 16.0  # in units of the smallest spacing
    assert aliasing.zoom_tail_cap((64, 64, 64), (0.5, 1.0, 1.0)) == 8.0  # a diagonal of 192 of them
    vol = W.content_at((25, 28, 26), "faces", d=2.0, s=1.5, seed=1)
    with pytest.warns(filters.AccuracyWarning) as rec:  # its default pixel's tail, capped at 8, misses
        spec = fvr.prepare(vol, quality="high")
    assert not any("zoomed" in str(w.message) for w in rec)
    st = spec.info["storage"]
    assert st["zoomed_bound_kept"] and max(t for _, t in spec.encoding.zoom_tails) > aliasing.ZOOM_FREE_TAIL
    worst = -np.inf
    for z in (0.73, 0.5):
        for v in W.poses(0)[-3:] + W.poses(1)[:1]:
            img = fvr.render(spec, v, pixel_size=z)
            worst = max(worst, db(img, exact_projection(vol - spec.background, v.matrix, img.shape, pixel_size=z)))
    assert worst <= filters.BOUND_DB["high"], worst


def test_fast_zoomed_views_do_not_wrap_the_ghosts_onto_the_footprint():
    """At fast the filter's aliasing ghosts dominate; a grid about the image alone (tail 0.25
    here, the default pixel's) wraps them onto the footprint, and below the voxel their phase
    makes it up to 2.2 dB worse than at the default pixel: the zoomed views take tail 0.5 and
    keep -25 dB where the default pixel's tail misses it (bench.worst_views --zoomed)."""
    vol = W.content_at((40, 48, 44), "faces", d=3.0, s=4.0, seed=1)
    spec = fvr.prepare(vol, quality="fast")
    assert spec.encoding.tail < aliasing.ZOOM_GHOST_TAIL <= planning.zoom_tail(spec.encoding, 0.73)
    own = W.one_tail(spec)
    v = W.poses(0)[-3]  # an axis view at roll 0
    ref = W.reference(vol, spec, v, fvr.Renderer(spec, pixel_size=0.73).size, pixel_size=0.73)
    assert db(fvr.render(own, v, pixel_size=0.73), ref) > filters.BOUND_DB["fast"]
    assert db(fvr.render(spec, v, pixel_size=0.73), ref) <= filters.BOUND_DB["fast"] - 3.0


@pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
def test_the_service_admits_a_zoomed_view_by_its_widened_plan(tmp_path, monkeypatch):
    """The service's admission reads the plan: a zoomed view of a high spectrum is admitted (and
    refused) by the grid its zoom's tail gives, before anything is allocated -- a 422 where the
    same view with the spectrum's own tail would fit."""
    from fastapi.testclient import TestClient

    from fvr_numba.testing.http import npy_bytes, upload, wait_status
    from service import render_jobs
    from service.app import create_app
    from service.params import ViewParams
    from service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, demo=False, memory_mb=400))
    with TestClient(app) as c:
        r = upload(c, "faces.npy", npy_bytes(VOL.astype(np.float32)), quality="high", shading="false")
        assert r.status_code == 202, r.text
        vid = r.json()["id"]
        wait_status(c, vid)
        _, spec = app.state.store.spectrum(vid)
        assert spec.encoding.zoom_tails
        own = W.one_tail(spec)
        q = {"size": 512, "zoom": 2.0, "azimuth": 0, "elevation": 0}
        r = c.get(f"/api/volumes/{vid}/view.npy", params=q)
        assert r.status_code == 200, r.text
        size, pixel, _ = ViewParams(size=512, zoom=2.0).geometry(spec.shape, spec.spacing)
        assert pixel < min(spec.spacing)

        def costs(v):  # with the table's tail, with the spectrum's own
            return [fvr.Renderer(sp, size, pixel_size=pixel).cost(v) for sp in (spec, own)]

        want, plain = costs(fvr.View(0, 0, 0))
        assert r.headers["x-fvr-plan"].endswith(f"of {want.grid[0]}x{want.grid[1]}")
        overhead = int(r.headers["x-fvr-memory"]) - want.nbytes  # the answer's own bytes
        assert overhead >= 0 and want.nbytes > plain.nbytes
        want, plain = costs(fvr.View(0, 0, 90))  # another view (not the cached frame)
        assert want.nbytes > plain.nbytes
        limit = overhead + (want.nbytes + plain.nbytes) // 2  # the spectrum's own tail would fit
        monkeypatch.setattr(render_jobs, "request_limit", lambda settings: limit)
        r = c.get(f"/api/volumes/{vid}/view.npy", params=dict(q, roll=90))
        assert r.status_code == 422 and "per request" in r.json()["detail"], r.text
