"""Physical DRRs: prepare(units="hu") stores max(HU + 1000, 0); render(drr=True) is
exp(-mu_water P / 1000) -- checked against the exact band-limited projection of the converted
volume and against Beer-Lambert through a water cylinder of known chords."""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import drr
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection


def test_hu_map_and_table():
    hu = np.array([-3024.0, -1024.0, -1000.0, -500.0, 0.0, 200.0, 1200.0])
    assert np.array_equal(drr.hu_to_h(hu), [0, 0, 0, 500, 1000, 1200, 2200])
    # bone: above 200 HU each HU counts 1.5 times (continuous at the threshold)
    assert np.array_equal(drr.hu_to_h(hu, bone=(200.0, 1.5)), [0, 0, 0, 500, 1000, 1200, 2700])
    assert np.array_equal(drr.hu_to_h(hu, bone=1.5), drr.hu_to_h(hu, bone=(drr.BONE_THRESHOLD_HU, 1.5)))
    assert np.allclose(drr.attenuation(hu, 0.02), [0, 0, 0, 0.01, 0.02, 0.024, 0.044])
    # NIST water (Hubbell & Seltzer): 60, 80, 100 keV -> 0.2059, 0.1837, 0.1707 cm^2/g
    assert drr.DEFAULT_MU_WATER == drr.mu_water_at(60) == 0.02059
    assert drr.mu_water_at(80) == 0.01837 and drr.mu_water_at(100) == 0.01707
    assert 0.01837 > drr.mu_water_at(90) > 0.01707
    with pytest.raises(ValueError):
        drr.mu_water_at(10)
    with pytest.raises(ValueError):
        drr.hu_to_h(hu, bone=(-2000, 1.0))
    with pytest.raises(TypeError):
        drr.hu_to_h(hu, bone="dense")


@pytest.fixture(scope="module")
def ct():
    return phantoms.ct_box((20, 24, 22), seed=4)


SPACING = (1.2, 0.8, 1.0)


@pytest.fixture(scope="module")
def spec(ct):
    return fvr.prepare(ct, units="hu", quality="high", spacing=SPACING)


def test_units_recorded_and_saved(tmp_path, spec):
    assert spec.info["units"] == "hu" and spec.info["hu_offset"] == 1000.0 and spec.background == 0.0
    s2 = fvr.Spectrum.load(spec.save(tmp_path / "ct.fvr"))
    assert s2.info["units"] == "hu" and s2.info["bone"] is None
    v = fvr.View(20, -10, 5)
    assert np.array_equal(fvr.render(s2, v, 24, drr=True), fvr.render(spec, v, 24, drr=True))


def test_drr_against_the_exact_reference(ct, spec):
    h = drr.hu_to_h(ct)
    mu = drr.mu_water_at(80)
    for v in (fvr.View(0, 0, 0), fvr.View(35, 20, -10), fvr.View(100, -60, 30)):
        img = fvr.render(spec, v, (30, 32), drr=True, mu_water=mu)
        assert img.dtype == np.float32 and img.shape == (30, 32)
        assert img.min() > 0 and img.max() <= 1.0
        P = reference_projection(h, v.matrix, (30, 32), pixel_size=min(SPACING), spacing=SPACING)
        ref = np.exp(-mu / 1000.0 * np.maximum(P, 0.0))
        assert db(-np.log(img), -np.log(ref)) <= -50
        # the same as the line integral of h pushed through Beer-Lambert by hand
        line = fvr.render(spec, v, (30, 32))
        assert np.allclose(img, np.exp(-mu / 1000 * np.maximum(line, 0)), rtol=1e-6, atol=0)


def test_bone_map_in_prepare(ct):
    s = fvr.prepare(ct, units="hu", bone=(300.0, 2.0), quality="high")
    assert s.info["bone"] == [300.0, 2.0]
    v = fvr.View(15, 25, 0)
    P = reference_projection(drr.hu_to_h(ct, bone=(300.0, 2.0)), v.matrix, (24, 24))
    img = fvr.render(s, v, (24, 24), drr=True)
    assert db(-np.log(img), drr.DEFAULT_MU_WATER / 1000 * np.maximum(P, 0)) <= -50
    # bone attenuates more than without the map (up to the band-limited ringing in the air)
    plain = fvr.render(fvr.prepare(ct, units="hu", quality="high"), v, (24, 24), drr=True)
    assert (img <= plain + 1e-3).all() and img.mean() < plain.mean() - 0.01


def test_water_cylinder_beer_lambert():
    """A water cylinder (HU 0, radius r mm) along world y in air (-1000 HU): a ray
    perpendicular to its axis at offset u crosses a chord 2 sqrt(r^2 - u^2) of water, so
    I/I0 = exp(-mu chord), at any azimuth about the axis.  The cylinder's surface is smoothed
    over sigma = 0.75 mm (an erfc edge, nearly band-limited on the 0.5 mm grid: a sharp voxelised
    edge rings at off-grid positions), so the exact water path is the chord through that
    profile (computed by quadrature; within 0.06 mm of the sharp chord for |u| <= 8 mm), and the
    cylinder ends in smooth caps well inside the box (a cut by the box's faces would ring along
    the whole axis: the band-limited projection of a step): ``phantoms.water_cylinder``."""
    r = 12.0
    hu, spacing, water_path = phantoms.water_cylinder(dx=0.5, n_xz=64, n_y=40, r=r, sig=0.75)
    spec = fvr.prepare(hu, units="hu", quality="high", spacing=spacing)
    mu = drr.mu_water_at(70)
    p = 0.5
    u = (np.arange(80) - 79 / 2) * p
    path = water_path(u)  # mm of water
    chord = 2 * np.sqrt(np.maximum(r * r - u * u, 0))
    core = np.abs(u) <= 8.0
    assert np.abs(path - chord)[core].max() < 0.06
    for az in (0.0, 30.0, 77.0):
        img = fvr.render(spec, fvr.View(az, 0, 0), (24, 80), pixel_size=p, drr=True, mu_water=mu)
        got = img[4:20]  # |v| < 4 mm: on the plateau
        assert np.abs(-np.log(got) / mu - path).max() < 0.02, az  # mm of water, everywhere on it
        assert np.abs(got / np.exp(-mu * path) - 1).max() < 5e-4, az
        assert np.abs(got[:, core] / np.exp(-mu * chord[core]) - 1).max() < 1.5e-3, az
        assert np.abs(got[:, np.abs(u) >= r + 3.0] - 1).max() < 1e-4  # air
        assert img.max() <= 1.0 and img.min() > 0


def test_drr_bad_input(ct, spec):
    v = fvr.View()
    with pytest.raises(ValueError, match="depth_cue"):
        fvr.render(spec, v, 16, drr=True, depth_cue=0.5)
    with pytest.raises(ValueError, match="ambient"):
        fvr.render(spec, v, 16, drr=True, ambient=0.2)
    shaded = fvr.prepare(ct, units="hu", shading=True, quality="fast")
    with pytest.raises(ValueError, match="lights"):
        fvr.render(shaded, v, 16, drr=True, lights=[fvr.Light()])
    with pytest.raises(ValueError, match="units='hu'"):
        fvr.render(fvr.prepare(ct, quality="fast"), v, 16, drr=True)
    with pytest.raises(ValueError, match="drr=True"):
        fvr.render(spec, v, 16, mu_water=0.02)
    with pytest.raises(ValueError, match="mu_water"):
        fvr.render(spec, v, 16, drr=True, mu_water=0.0)
    with pytest.raises(TypeError, match="drr"):
        fvr.render(spec, v, 16, drr="yes")
    with pytest.raises(ValueError, match="units"):
        fvr.prepare(ct, units="mu")
    with pytest.raises(ValueError, match="units='hu'"):
        fvr.prepare(ct, bone=(200, 2.0))
    with pytest.raises(ValueError, match="background"):
        fvr.prepare(ct, units="hu", background="edge")
    with pytest.raises(ValueError, match="depth_cue"):
        fvr.render_many(spec, [v, v], 16, drr=True, depth_cue=0.3)


def test_drr_display_is_a_radiograph():
    """mode="drr": I/I0 shown as a digital radiograph's log image, attenuation bright:
    t = ln(hi / I) / ln(hi / lo) between the window's ends (I/I0 units); the automatic window is
    the image's 0.5 / 99.8 % percentiles of I/I0; invert shows the beam."""
    from fvr_numba import imaging

    img = np.array([[1.0, 0.75, 0.5], [0.25, 0.3, 1e-30]], np.float32)
    px, info = imaging.to_uint8(img, mode="drr")
    lo, hi = info["window"]
    assert (lo, hi) == imaging.drr_window(img) and 1e-30 < lo < 0.25 and 0.99 < hi <= 1.0
    want = np.clip(np.log(hi / img.astype(np.float64)) / np.log(hi / lo), 0, 1)
    assert np.abs(px.astype(int) - np.round(255 * want)).max() <= 1
    assert px[0, 0] == 0 and px[1, 2] == 255  # air black, no transmission white
    assert px[0, 0] < px[0, 1] < px[0, 2] < px[1, 1] < px[1, 0] < px[1, 2]  # darker where more passes
    inv, _ = imaging.to_uint8(img, mode="drr", invert=True)
    assert np.abs(inv.astype(int) + px.astype(int) - 255).max() <= 1
    st, info = imaging.to_uint8(img, mode="drr", window=(0.25, 0.75))  # a window in I/I0 units
    assert info["window"] == (0.25, 0.75)
    assert list(st[0]) == [0, 0, round(255 * np.log(1.5) / np.log(3))] and st[1, 0] == 255
    with pytest.raises(ValueError, match="I/I0 units"):
        imaging.to_uint8(img, mode="drr", window=(-1.0, 0.0))  # no I/I0 is <= 0


def test_a_default_drr_looks_like_a_radiograph():
    """The demo CT head in Hounsfield units, rendered as a DRR and shown with the defaults: the
    head uses the grey range (not nearly all white, as 1 - I/I0 over [0, 1] was), air is black."""
    from fvr_numba import imaging
    from fvr_numba.io import load_demo

    hu, meta = load_demo(units="hu")
    spec = fvr.prepare(hu, units="hu", spacing=meta["spacing"], quality="fast")
    img = fvr.render(spec, fvr.View(90, 0, 0), drr=True)
    px, _ = imaging.to_uint8(img, mode="drr")
    head = img < 0.9  # where the beam crossed the head
    assert head.mean() > 0.2 and px[~head].mean() < 40
    assert 60 < px[head].mean() < 200 and px[head].std() > 25
    # inside the skull (I/I0 < 0.3): the previous default, 1 - I/I0 over [0, 1], packed it into
    # the top of the range (the quartiles 224..244, 37 % above 240); now it spreads
    inner = img < 0.3
    old = np.round(255 * (1 - img[inner]))
    q_old, q_new = np.percentile(old, [25, 75]), np.percentile(px[inner], [25, 75])
    assert q_old[1] - q_old[0] < 30 and q_new[1] - q_new[0] > 50 and (px[inner] > 240).mean() < 0.1
