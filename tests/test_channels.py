"""Channels (issue 22): materials, labels, basis / transfer functions, weights, files, bounds."""

from __future__ import annotations

import functools

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import channels as C
from fvr_numba import filters
from fvr_numba.spectrum import Spectrum

SP = (1.0, 0.8, 1.2)


def _db(a, b) -> float:
    e = float(((a - b) ** 2).sum())
    return -np.inf if e == 0 else 10 * np.log10(e / float((b**2).sum()))


@pytest.fixture(scope="module")
def slabs():
    """Water and bone blocks in air, in HU."""
    hu = np.full((24, 28, 32), -1000, np.int16)
    hu[6:18, 6:22, 4:16] = 0
    hu[8:16, 10:18, 18:28] = 1000
    return hu


@pytest.fixture(scope="module")
def mat(slabs):
    return fvr.prepare(slabs, units="hu", materials="auto")


@pytest.fixture(scope="module")
def seg():
    rng = np.random.default_rng(7)
    s = np.zeros((20, 22, 24), np.uint8)
    s[4:14, 5:15, 3:12] = 3
    s[8:18, 4:12, 14:22] = 7
    s[2:6, 14:20, 14:20] = 9
    vol = rng.normal(100, 20, s.shape).astype(np.float32)
    return s, vol


def test_material_maps_partition():
    hu = np.linspace(-1200, 3000, 2001).astype(np.float32)
    f = C.material_fractions(hu)
    assert np.allclose(f.sum(0), 1.0, atol=1e-6) and (f >= 0).all()
    pd = C.partial_densities(hu)
    assert np.allclose(pd.sum(0), C.density(hu), rtol=0, atol=1e-6)
    # DeepDRR's fit: 0.001 g/cm^3 air, 1.03 at 0 HU, thresholds -800 and 350 HU
    assert C.density(np.float32(-1000)) == pytest.approx(0.001, abs=1e-4)
    assert C.density(np.float32(0)) == pytest.approx(1.03)
    assert C.material_fractions(np.float32(-900))[0] == 1 and C.material_fractions(np.float32(500))[2] == 1
    assert C.material_fractions(np.float32(350))[2] == pytest.approx(0.5)


def test_materials_slab_projections(slabs, mat):
    assert mat.channels == ("air", "soft", "bone")
    imgs = fvr.render(mat, fvr.View(), (28, 32), channels=True)
    assert imgs.shape == (3, 28, 32) and imgs.dtype == np.float32
    rho_w, rho_b = float(C.density(np.float32(0))), float(C.density(np.float32(1000)))
    # axis view along z: water block 12 planes, bone block 8 planes (spacing 1)
    assert imgs[1][12, 10] == pytest.approx(rho_w * 12, rel=0.01)
    assert imgs[2][14, 22] == pytest.approx(rho_b * 8, rel=0.01)
    assert abs(imgs[2][12, 10]) < 0.01 * rho_b * 8 and abs(imgs[1][14, 22]) < 0.01 * rho_w * 12
    assert imgs[0][2, 2] == pytest.approx(0.001 * 24, rel=0.01)
    ref = C.partial_densities(slabs).sum(axis=1)
    for c in range(3):
        assert _db(imgs[c], ref[c]) < -50
    dens = fvr.prepare(C.density(slabs))
    for v in (fvr.View(), fvr.View(30, 20, 10)):
        sum_c = fvr.render(mat, v, 40, channels=True).sum(0)
        assert _db(sum_c, fvr.render(dens, v, 40)) < -60


def test_channels_equal_their_own_prepare(slabs, mat):
    pd = C.partial_densities(slabs)
    v = fvr.View(30, 20, 10)
    imgs = fvr.render(mat, v, 40, channels=True)
    for c in range(3):
        ref = fvr.render(fvr.prepare(pd[c], storage=mat.storage), v, 40)
        assert _db(imgs[c], ref) < -60


def test_weights_are_the_weighted_sum(mat):
    v = fvr.View(40, -25, 5)
    imgs = fvr.render(mat, v, 36, channels=True)
    for w in ({"bone": 1, "soft": 0.2}, {0: 2.0, 2: -1.0}, [0.5, 1.5, 3.0]):
        vec = C.resolve_weights(mat.channel_meta, w)
        ref = np.tensordot(vec, imgs.astype(np.float64), axes=1)
        assert _db(fvr.render(mat, v, 36, weights=w), ref) < -100
    # the cost counts the arrays with a non-zero coefficient (one pass, each array's taps): bone is
    # stored (one array, priced as a plain view on the same grid), soft the derived one (all three)
    one, three = (fvr.Renderer(mat, 36, weights=w) for w in ({"bone": 1}, {"bone": 1, "soft": 0.2}))
    assert (one.chplan.arrays, three.chplan.arrays) == (1, 3) and one.shape == (36, 36)
    plain = fvr.Renderer(mat, 36).cost(v)
    assert one.plan(v).Ly == fvr.Renderer(mat, 36).plan(v).Ly  # (this spectrum's tail is the preset's)
    assert one.cost(v).seconds == pytest.approx(plain.seconds, rel=1e-12)
    assert three.cost(v).seconds > plain.seconds
    # the default view is the plain sum (the density)
    assert _db(fvr.render(mat, v, 36), imgs.sum(0)) < -60


def test_labels_mask_thickness(seg):
    s, vol = seg
    spec = fvr.prepare(vol, labels=s, spacing=(2.0, 1.0, 1.0))
    assert spec.channels == ("3", "7", "9")
    imgs = fvr.render(spec, fvr.View(), (22, 24), channels=True)
    for i, k in enumerate((3, 7, 9)):  # a thickness: voxels x the spacing along the view (2 mm)
        assert _db(imgs[i], (s == k).sum(axis=0).astype(np.float32) * 2.0) < -40
    sub = fvr.prepare(vol, labels=s, label_values=[7])
    assert sub.channels == ("7",)
    assert _db(fvr.render(sub, fvr.View(), (22, 24)), (s == 7).sum(axis=0).astype(np.float32)) < -40


def test_labels_value_mode_and_file(seg, tmp_path):
    nib = pytest.importorskip("nibabel")
    s, vol = seg
    p = tmp_path / "seg.nii.gz"
    # an LPS affine: the reader keeps the voxel order (a label file is reoriented as the CT read beside it)
    nib.save(nib.Nifti1Image(np.transpose(s, (2, 1, 0)), np.diag([-1.0, -1.0, 1.0, 1.0])), str(p))
    a = fvr.prepare(vol, labels=s, label_mode="value")
    b = fvr.prepare(vol, labels=p, label_mode="value")
    assert a.channels == b.channels
    ia, ib = fvr.render(a, fvr.View(), 30, channels=True), fvr.render(b, fvr.View(), 30, channels=True)
    assert _db(ib, ia) < -100
    ref = fvr.render(fvr.prepare(np.where(s == 7, vol, 0).astype(np.float32)), fvr.View(), 30)
    assert _db(ia[1], ref) < -60


def test_basis_transfer_on_knots():
    rng = np.random.default_rng(3)
    z, y, x = np.mgrid[:20, :22, :24]
    vol = (100 * np.exp(-((z - 10) ** 2 + (y - 11) ** 2 + (x - 12) ** 2) / 40.0)).astype(np.float32)
    vol += rng.normal(0, 1, vol.shape).astype(np.float32)
    spec = fvr.prepare(vol, basis=8)
    knots = spec.channel_meta["knots"]
    assert len(spec.channels) == 8 and knots[0] == pytest.approx(float(vol.min()))
    tf = [(knots[0], 0.0), (knots[3], 0.0), (knots[5], 2.0), (knots[7], 0.5)]
    v = fvr.View(20, 30, 0)
    direct = fvr.prepare(np.interp(vol, [p[0] for p in tf], [p[1] for p in tf]).astype(np.float32))
    assert _db(fvr.render(spec, v, 40, transfer=tf), fvr.render(direct, v, 40)) < -40
    # the default view of a basis spectrum is the volume itself (the identity transfer)
    assert _db(fvr.render(spec, v, 40), fvr.render(fvr.prepare(vol), v, 40)) < -40
    # off the knots: the lumped projection keeps a narrow peak's area
    mid = 0.5 * (knots[2] + knots[3])
    w = C.transfer_weights(spec.channel_meta, [(knots[0], 0), (mid - 1, 0), (mid, 1), (mid + 1, 0), (knots[7], 0)])
    assert w[2] > 0 and w[3] > 0 and w.sum() > 0


def test_streamed_equals_in_memory(slabs, mat, tmp_path):
    from fvr_numba.preparation import Budgets

    b = Budgets(slab_bytes=1 << 16, ram_temp_bytes=1 << 10)
    streamed = fvr.prepare(slabs, units="hu", materials="auto", budgets=b, path=tmp_path / "m.fvr")
    assert streamed.info["prepare"]["temp_on_disk"]
    v = fvr.View(10, 20, 30)
    a = fvr.render(mat, v, 32, channels=True)
    assert np.array_equal(fvr.render(streamed, v, 32, channels=True), a)
    loaded = Spectrum.load(tmp_path / "m.fvr")
    assert loaded.channels == mat.channels and loaded.channel_kind == "materials"
    assert np.array_equal(fvr.render(loaded, v, 32, channels=True), a)
    saved = tmp_path / "m2.fvr"
    mat.save(saved)
    assert np.array_equal(
        fvr.render(Spectrum.load(saved), v, 32, weights={"bone": 1}), fvr.render(mat, v, 32, weights={"bone": 1})
    )


def test_estimate_counts_channels():
    one = fvr.preparation.estimate((64, 64, 64))
    three = fvr.preparation.estimate((64, 64, 64), channels=3)
    assert three["spectrum_bytes"] == 3 * one["spectrum_bytes"] and three["peak_bytes"] > one["peak_bytes"]
    with pytest.raises(ValueError, match=r"channels: 40.*GiB"):
        fvr.preparation.estimate((64, 64, 64), channels=40)


def test_bad_inputs(slabs, mat, seg):
    s, vol = seg
    with pytest.raises(ValueError, match="labels: shape"):
        fvr.prepare(vol, labels=s[:-1])
    with pytest.raises(TypeError, match="labels must hold integers"):
        fvr.prepare(vol, labels=s.astype(np.float32))
    many = (np.arange(vol.size) % 40 + 1).reshape(vol.shape).astype(np.int16)
    with pytest.raises(ValueError, match=r"labels: 40 channels, more than 32 .*GiB"):
        fvr.prepare(vol, labels=many)
    with pytest.raises(ValueError, match="materials='auto' needs a CT in Hounsfield units"):
        fvr.prepare(vol, materials="auto")
    with pytest.raises(ValueError, match="materials must be"):
        fvr.prepare(slabs, units="hu", materials="bones")
    with pytest.raises(ValueError, match="basis: the knots must be strictly increasing"):
        fvr.prepare(vol, basis=[0, 50, 20])
    with pytest.raises(ValueError, match="basis: the knots must be finite"):
        fvr.prepare(vol, basis=[0, np.nan, 20])
    with pytest.raises(ValueError, match="basis must be from 2 to 32"):
        fvr.prepare(vol, basis=33)
    with pytest.raises(ValueError, match="one of materials, labels or basis"):
        fvr.prepare(vol, labels=s, basis=4)
    with pytest.raises(ValueError, match="label_mode must be"):
        fvr.prepare(vol, labels=s, label_mode="thickness")
    with pytest.raises(ValueError, match="weights: unknown channel 'femur'"):
        fvr.render(mat, fvr.View(), 16, weights={"femur": 1})
    with pytest.raises(ValueError, match="weights: channel index 5"):
        fvr.Renderer(mat, 16, weights={5: 1})
    with pytest.raises(ValueError, match="weights needs a spectrum with channels"):
        fvr.Renderer(fvr.prepare(vol), 16, weights={0: 1})
    with pytest.raises(ValueError, match="transfer needs a volume prepared with basis"):
        fvr.Renderer(mat, 16, transfer=[(0, 0), (1, 1)])
    basis = fvr.prepare(vol, basis=4)
    with pytest.raises(ValueError, match="transfer: the knots' values must be strictly increasing"):
        fvr.Renderer(basis, 16, transfer=[(5, 0), (1, 1)])
    with pytest.raises(ValueError, match="transfer: knots and weights must be finite"):
        fvr.Renderer(basis, 16, transfer=[(0, 0), (np.inf, 1)])
    with pytest.raises(ValueError, match="give one of channels, weights or transfer"):
        fvr.Renderer(mat, 16, channels=True, weights={"bone": 1})
    with pytest.raises(ValueError, match="lights and ambient"):
        fvr.Renderer(mat, 16, weights={"bone": 1}, ambient=(1, 1, 1))


# ----------------------------------------------------------------------------- polyenergetic DRRs
def _slab(t_mm, hu_block=0, n=12):
    """A block of ``hu_block`` n planes thick (t_mm along z) in air, and its spacing."""
    hu = np.full((24, 20, 20), -1000, np.int16)
    hu[6 : 6 + n, 4:16, 4:16] = hu_block
    return hu, (t_mm / n, 1.0, 1.0)


@functools.cache
def _direct_beam(kvp, filtration, materials):
    """spekpy's tube spectrum (energy weights w of its bins k) and xraydb's mass attenuations
    of ``materials`` at those bins: computed once per beam (spekpy takes 0.6 s for one)."""
    spekpy = pytest.importorskip("spekpy")
    xraydb = pytest.importorskip("xraydb")
    from fvr_numba.polychromatic import COMPOSITION

    s = spekpy.Spek(kvp=kvp, th=12, dk=1.0)
    for el, mm in filtration:
        s.filter(el, mm)
    k, f = s.get_spectrum()
    keep = f > 0
    k, f = k[keep], f[keep]
    w = k * f / (k * f).sum()

    def mu(name):
        return sum(x * xraydb.mu_elam(el, k * 1000.0) for el, x in COMPOSITION[name].items())

    return w, {name: mu(name) for name in materials}


def _direct_mu_eff(t_mm, kvp, filtration, rho_block, comp, air_mm):
    """-ln(I/I0) / t through the block and the air beside it, from spekpy and xraydb directly."""
    w, mu = _direct_beam(kvp, tuple(filtration.items()), (comp, "air"))
    rho_air = float(C.density(np.float32(-1000)))
    L = mu[comp] * rho_block * t_mm / 10 + mu["air"] * rho_air * air_mm / 10
    return -np.log(float(w @ np.exp(-L))) / (t_mm / 10)


def test_effective_mu_of_water_slabs_hardens():
    pytest.importorskip("spekpy")
    pytest.importorskip("xraydb")
    rho = float(C.density(np.float32(0)))
    got = []
    for t in (1.0, 10.0, 50.0, 150.0, 300.0):
        hu, sp = _slab(t)
        spec = fvr.prepare(hu, units="hu", materials="auto", spacing=sp)
        img = fvr.render(spec, fvr.View(), (20, 20), drr=True, kvp=120, filtration={"Al": 2.5}, pixel_size=1.0)
        mu_eff = -np.log(float(img[10, 10])) / (t / 10)
        ref = _direct_mu_eff(t, 120, {"Al": 2.5}, rho, "soft", air_mm=12 * sp[0])
        assert mu_eff == pytest.approx(ref, rel=0.02), t
        got.append(mu_eff)
    assert all(b < a for a, b in zip(got, got[1:]))  # beam hardening


def test_bone_contrast_falls_with_kvp():
    pytest.importorskip("spekpy")
    pytest.importorskip("xraydb")
    hu = np.full((24, 20, 28), -1000, np.int16)
    hu[6:18, 4:16, 2:12] = 40
    hu[6:18, 4:16, 16:26] = 1200
    spec = fvr.prepare(hu, units="hu", materials="auto", spacing=(3.0, 1.0, 1.0))
    r = []
    for kvp in (60, 80, 120, 140):
        img = fvr.render(spec, fvr.View(), (20, 28), drr=True, kvp=kvp, pixel_size=1.0)
        r.append(np.log(float(img[10, 21])) / np.log(float(img[10, 7])))
    assert all(b < a for a, b in zip(r, r[1:])) and r[0] > 1.5


def test_one_energy_spectrum_is_kev(mat):
    pytest.importorskip("xraydb")
    from fvr_numba import polychromatic as P

    v = fvr.View(20, 10, 0)
    mono = fvr.render(mat, v, 32, drr=True, kev=70)
    assert np.array_equal(fvr.render(mat, v, 32, drr=True, beam=[(70.0, 5.0)]), mono)
    R = np.maximum(fvr.render(mat, v, 32, channels=True), 0).astype(np.float64)
    mu = np.array([P.mass_attenuation(m, (70.0,))[0] for m in mat.channels])
    ref = np.exp(-0.1 * np.tensordot(mu, R, axes=1))
    assert np.allclose(mono, ref, rtol=1e-5, atol=1e-7)
    assert (mono > 0).all() and (mono <= 1).all() and mono.min() < 0.9
    # counting and energy-integrating detectors differ on a polyenergetic beam
    e = fvr.render(mat, v, 32, drr=True, kvp=100)
    n = fvr.render(mat, v, 32, drr=True, kvp=100, detector="counting")
    assert (n <= e + 1e-6).all() and (n < e - 1e-4).any()


def test_polyenergetic_bad_inputs(slabs, mat):
    with pytest.raises(ValueError, match="give kev or kvp, not both"):
        fvr.Renderer(mat, 16, drr=True, kvp=120, kev=60)
    with pytest.raises(ValueError, match="kvp must be within spekpy's range"):
        fvr.Renderer(mat, 16, drr=True, kvp=600)
    with pytest.raises(ValueError, match="kvp applies to DRRs"):
        fvr.Renderer(mat, 16, kvp=120)
    with pytest.raises(ValueError, match="kvp needs a materials spectrum"):
        fvr.Renderer(fvr.prepare(slabs, units="hu"), 16, drr=True, kvp=120)
    with pytest.raises(ValueError, match="mu_water"):
        fvr.Renderer(mat, 16, drr=True, mu_water=0.02)
    with pytest.raises(ValueError, match="detector must be one of"):
        fvr.Renderer(mat, 16, drr=True, detector="film")
    with pytest.raises(ValueError, match="filtration"):
        fvr.Renderer(mat, 16, drr=True, kvp=120, filtration={"Al": -1})
    with pytest.raises(ValueError, match="kev"):
        fvr.Renderer(mat, 16, drr=True, kev=10)
    # kev on a plain CT-number spectrum is today's monoenergetic DRR
    hu = fvr.prepare(slabs, units="hu")
    from fvr_numba import drr

    assert np.array_equal(
        fvr.render(hu, fvr.View(), 16, drr=True, kev=80),
        fvr.render(hu, fvr.View(), 16, drr=True, mu_water=drr.mu_water_at(80)),
    )


def test_missing_extra_message(mat, monkeypatch):
    import sys

    from fvr_numba import polychromatic as P

    monkeypatch.setitem(sys.modules, "spekpy", None)
    P.tube_spectrum.cache_clear()
    P.table.cache_clear()
    with pytest.raises(P.MissingExtraError, match=r"pip install spekpy xraydb .*\.\[drr\]"):
        fvr.Renderer(mat, 16, drr=True, kvp=95)
    P.tube_spectrum.cache_clear()
    P.table.cache_clear()


# ----------------------------------------------------------------------------- the transmission kernel
def _beam_table(E, seed):
    """A synthetic beam: E positive weights (normalised) and (3, E) mass attenuations that fall
    with energy as the tissues' do (air and soft tissue ~0.15-3, bone ~0.17-15 cm^2/g)."""
    rng = np.random.default_rng(seed)
    w = rng.random(E) + 1e-3
    x = np.linspace(0.0, 1.0, E)
    mu = np.stack([0.15 + 2.8 * np.exp(-8 * x), 0.16 + 2.9 * np.exp(-8 * x), 0.17 + 15.0 * np.exp(-9 * x)])
    return w / w.sum(), mu * (1 + 0.01 * rng.standard_normal((3, E)))


def _exact(R, w, mu):
    """The float64 sum with numpy's exp (libm accuracy), R clamped at 0, in mm -> cm."""
    L = -0.1 * np.tensordot(mu.T, np.maximum(R.astype(np.float64), 0.0), axes=1)  # (E, H, W)
    return np.tensordot(w, np.exp(L), axes=1)


@pytest.mark.parametrize("E", [1, 7, 108])
def test_transmission_is_the_exact_sum(E):
    """On the range a view can have (soft tissue to 40 g/cm^2, bone to 20, air (lung) to 3;
    R in g/cm^3 x mm), with negative ringing clamped: within float32's rounding of the float64 sum."""
    from fvr_numba import polychromatic as P

    rng = np.random.default_rng(E)
    H, W = 67, 301  # not a multiple of the kernel's pixel block
    R = np.stack([rng.uniform(-1, 30, (H, W)), rng.uniform(-5, 400, (H, W)), rng.uniform(-5, 200, (H, W))])
    R[:, :, :3] = 0.0  # rays through nothing: I/I0 = 1
    R[2, :, 3:6] = 0.0  # no bone
    R = R.astype(np.float32)
    w, mu = _beam_table(E, E)
    got = P.transmission(R, w, mu)
    ref = _exact(R, w, mu)
    assert got.dtype == np.float32 and got.shape == (H, W)
    assert np.all(np.abs(got - ref) <= 1.2e-7 * ref + 1e-17), float(np.max(np.abs(got - ref) / ref))
    assert np.all(got[:, :3] == 1.0)
    # thicker than the exponent's floor (e^-40 per bin): still within the stated absolute bound
    deep = np.full((3, 2, 3), 3000.0, np.float32)
    assert np.all(np.abs(P.transmission(deep, w, mu) - np.maximum(_exact(deep, w, mu), 1.2e-38)) <= 5e-18)


def test_transmission_does_not_depend_on_threads():
    import numba

    from fvr_numba import polychromatic as P

    R = np.abs(np.random.default_rng(3).normal(50, 40, (3, 130, 90))).astype(np.float32)
    w, mu = _beam_table(40, 1)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = P.transmission(R, w, mu)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = P.transmission(R, w, mu)
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(one, many)
    with pytest.raises(ValueError, match=r"mu must be \(C, E\)"):
        P.transmission(R, w, mu[:2])


def test_materials_drr_is_the_transmission_of_its_channels(mat):
    """The polyenergetic view is the transmission of the same view's channel images on the
    beam's fewer nodes, and within the spectrum's node bound (node_tolerance: 40 dB below its
    preset's accuracy bound; + float32 rounding) of the exact sum of every bin."""
    pytest.importorskip("spekpy")
    pytest.importorskip("xraydb")
    from fvr_numba import polychromatic as P

    v = fvr.View(25, 15, 0)
    R = fvr.render(mat, v, 40, channels=True)
    for kvp in (80, 120):
        img = fvr.render(mat, v, 40, drr=True, kvp=kvp)
        w, mu = P.table(mat.channels, kvp=float(kvp))
        tol = P.node_tolerance(mat.quality)
        assert tol == pytest.approx(10 ** ((filters.BOUND_DB[mat.quality] - 40.0) / 20))
        assert P.node_tolerance("high") == pytest.approx(P.NODE_TOL) and P.node_tolerance("custom") == P.NODE_TOL
        w2, mu2 = P.nodes_table(mat.channels, tol, kvp=float(kvp))
        assert len(w2) < len(w) / 1.5
        assert np.array_equal(img, P.transmission(R, w2, mu2))
        ref = _exact(R, w, mu)
        assert np.all(np.abs(img - ref) <= tol + 1.2e-7 * ref) and img.min() < 0.95


def _smooth_table(E=100):
    x = np.linspace(0.0, 1.0, E)
    w = np.exp(-((x - 0.4) ** 2) / 0.05) + 1e-4
    mu = np.stack([0.15 + 2.8 * np.exp(-8 * x), 0.16 + 2.9 * np.exp(-8 * x), 0.17 + 15.0 * np.exp(-9 * x)])
    return w / w.sum(), mu


def _max_error(w, mu, w2, mu2, seed=0):
    """The largest |I/I0 difference| over projections from 0 to far beyond a body (g/cm^2)."""
    rng = np.random.default_rng(seed)
    R = np.stack([rng.uniform(0, 6, 200_000), rng.uniform(0, 80, 200_000), rng.uniform(0, 40, 200_000)])
    R[:, :80_000] *= rng.uniform(0, 0.1, (3, 80_000))  # thin paths, where low energies count
    return float(np.abs(w @ np.exp(-mu.T @ R) - w2 @ np.exp(-mu2.T @ R)).max())


@pytest.mark.parametrize("tol", [1e-3, 1e-5, 1e-8])
def test_fewer_nodes_within_their_bound(tol):
    from fvr_numba import polychromatic as P

    w, mu = _smooth_table()
    w2, mu2, bound = P.reduce_nodes(w, mu, tol)
    assert 0 < bound <= tol and len(w2) < len(w)
    assert (w2 > 0).all() and w2.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(mu2 @ w2, mu @ w, rtol=1e-12)  # the mean attenuation is kept
    err = _max_error(w, mu, w2, mu2)
    assert err <= bound
    if tol >= 1e-5:
        assert len(w2) < len(w) / 1.5
    if tol == 1e-3:  # not vacuous: the bound is within a factor 100 of the error it bounds
        assert err > bound / 100
    looser = P.reduce_nodes(w, mu, tol * 10)
    assert len(looser[0]) <= len(w2)
    with pytest.raises(ValueError, match="tol"):
        P.reduce_nodes(w, mu, 0.0)


def test_fewer_nodes_of_tube_spectra():
    pytest.importorskip("spekpy")
    pytest.importorskip("xraydb")
    from fvr_numba import polychromatic as P

    mats = ("air", "soft", "bone")
    for kvp, filt, det in (
        (60.0, (("Al", 2.5),), "energy"),
        (120.0, (("Al", 2.5),), "energy"),
        (140.0, (("Al", 2.5), ("Cu", 0.1)), "counting"),
    ):
        w, mu = P.table(mats, kvp=kvp, filtration=filt, detector=det)
        w2, mu2, bound = P.reduce_nodes(w, mu)
        assert bound <= P.NODE_TOL and len(w2) < (len(w) / 2 if kvp >= 120 else len(w)), (kvp, len(w), len(w2))
        assert _max_error(w, mu, w2, mu2, seed=int(kvp)) <= bound
