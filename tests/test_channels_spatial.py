"""Channels against the spatial twin on a real CT (issue 22, "Against the spatial twin"): the demo
CT head in HU (VTK's headsq, fvr_numba/data) prepared with ``materials="auto"``; each material's
projection, a weighted view and the polyenergetic DRR against ``render_spatial`` of the same
partial densities (fvr_numba.channels.partial_densities, the functions prepare applies), through
the same beam (polychromatic.nodes_table, transmission).

The two differ by model, not by bug: the frequency renderer projects the band-limited volume,
the ray marcher the trilinear one; the difference is at sharp edges (air/soft and soft/bone
boundaries, the scan's cut faces), so the soft-tissue channel (smooth) agrees best, the
transmitted fraction (dominated by its large, smooth part) better still.  Measured on
2026-12-21 (balanced, 215 x 215, AP / lateral / two obliques): air -20.9 ... -23.7 dB, soft
-30.7 ... -33.9, bone -21.2 ... -25.0; the 120 kVp DRR -40.3 ... -42.5 dB (r >= 0.99976).
"""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import channels as ch
from fvr_numba import io as fio
from fvr_numba.testing.reference import db

poly = pytest.importorskip("fvr_numba.polychromatic")
pytest.importorskip("spekpy", reason="the drr extra (spekpy, xraydb) is not installed")
pytest.importorskip("xraydb", reason="the drr extra (spekpy, xraydb) is not installed")

VIEWS = {"AP": fvr.View(0, 0, 0), "oblique": fvr.View(-45, -15, 10)}
#: per channel, the largest difference from the spatial twin allowed (dB; measured ~3 dB below)
BOUNDS = {"air": -18.0, "soft": -28.0, "bone": -18.0}


@pytest.fixture(scope="module")
def ct():
    vol, meta = fio.load_demo(units="hu")
    sp = meta["spacing"]
    spec = fvr.prepare(vol, units="hu", materials="auto", spacing=sp, quality="balanced")
    return vol, sp, spec, ch.partial_densities(vol)


def _twin(rho, view, size, sp):
    return np.stack([fvr.render_spatial(r, view, size, spacing=sp, step=0.25) for r in rho])


@pytest.mark.parametrize("name", sorted(VIEWS))
def test_materials_and_drr_agree_with_the_spatial_twin(ct, name):
    vol, sp, spec, rho = ct
    view = VIEWS[name]
    size = fvr.Renderer(spec).size
    assert spec.channels == ("air", "soft", "bone")
    imgs = fvr.render(spec, view, channels=True)
    twin = _twin(rho, view, size, sp)
    for m, cname in enumerate(spec.channels):
        assert db(imgs[m], twin[m]) <= BOUNDS[cname], (name, cname, db(imgs[m], twin[m]))
    # a weighted view is the same combination of the twin's projections
    wimg = fvr.render(spec, view, weights={"bone": 1.0, "soft": 0.2})
    assert db(wimg, twin[2] + 0.2 * twin[1]) <= -20.0
    # the polyenergetic DRR: the same beam through the twin's projections
    w, mu = poly.nodes_table(spec.channels, kvp=120.0, filtration=poly.DEFAULT_FILTRATION)
    drr = fvr.render(spec, view, drr=True, kvp=120.0)
    ref = poly.transmission(twin, w, mu)
    assert db(drr, ref) <= -37.0
    assert np.corrcoef(drr.ravel(), ref.ravel())[0, 1] >= 0.999
    # and it is not the trivial agreement of two blank images: the head absorbs
    assert float(ref.min()) < 0.2 < float(ref.max())
