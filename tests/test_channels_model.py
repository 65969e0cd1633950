"""Voxel models for channel views (issue 22): ``model="trilinear" | "voxel"`` with ``channels=True``,
``weights=``, ``transfer=``, label masks and materials DRRs (``kev=``, ``kvp=``).

Oracles: the same view of one-channel spectra prepared from each channel's own pointwise map
(:mod:`fvr_numba.channels`' numpy maps), rendered with the same model and combined in numpy; the
exact projections of the interpolated objects (:mod:`fvr_numba.testing.voxel_reference`); for a
materials DRR the polyenergetic sum taken of the model's per-material line integrals."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import channels as C
from fvr_numba import voxel_model as vm
from fvr_numba.planning import MODEL_TAIL
from fvr_numba.testing.voxel_reference import exact_projection
from fvr_numba.testing.worst_views import one_tail

pytestmark = pytest.mark.filterwarnings("ignore::fvr_numba.AccuracyWarning")  # tiny volumes cut by every face
MODELS = ("trilinear", "voxel")
CENTER = (0.13, -0.07)  # no ray on a voxel face (where the box object is ambiguous)
VIEWS = [fvr.View(0, 0, 0), fvr.View(37, 23, 11), fvr.View(-61, 48, 130)]


def _db(a, b) -> float:
    e = float(((np.asarray(a, np.float64) - b) ** 2).sum())
    return -np.inf if e == 0 else 10 * np.log10(e / float((np.asarray(b, np.float64) ** 2).sum()))


def _slabs(shape):
    """Water and bone blocks in air (HU), with a slab of lung cut by the scan's faces."""
    nz, ny, nx = shape
    hu = np.full(shape, -1000, np.int16)
    hu[nz // 4 : 3 * nz // 4, ny // 4 : 3 * ny // 4 + 1, 1 : nx // 2] = 20
    hu[nz // 3 : 2 * nz // 3, ny // 3 : 2 * ny // 3, nx // 2 + 1 : nx - 2] = 1100
    hu[nz // 2 :, :2, :] = -300
    return hu


@pytest.fixture(scope="module")
def mat():
    hu = _slabs((13, 16, 18))  # odd, even, non-cubic; anisotropic voxels
    sp = (1.0, 0.8, 1.2)
    return hu, sp, fvr.prepare(hu, units="hu", materials="auto", spacing=sp)


@pytest.fixture(scope="module")
def singles(mat):
    """Each material's partial density prepared as a one-channel spectrum (the same storage)."""
    hu, sp, spec = mat
    pd = C.partial_densities(hu)
    return pd, [fvr.prepare(pd[c], storage=spec.storage, spacing=sp) for c in range(3)]


@pytest.mark.parametrize("model", MODELS)
def test_material_channels_are_their_own_model_views(mat, singles, model):
    """channels=True with a model: each channel is the model's view of a spectrum prepared from
    that channel's own map (the derived soft tissue by difference: float rounding), and within
    the model's accuracy of the exact projection of its interpolated object, where the
    band-limited channel images are far from it."""
    hu, sp, spec = mat
    pd, own = singles
    size, p = (27, 30), 1.0
    for view in VIEWS:
        imgs = fvr.render(spec, view, size, pixel_size=p, center=CENTER, channels=True, model=model)
        bl = fvr.render(spec, view, size, pixel_size=p, center=CENTER, channels=True)
        assert imgs.shape == (3,) + size and imgs.dtype == np.float32
        for c in range(3):
            ref = fvr.render(own[c], view, size, pixel_size=p, center=CENTER, model=model)
            assert _db(imgs[c], ref) <= -50.0, (view, c)
            exact = exact_projection(pd[c], view.matrix, size, p, sp, model, CENTER)
            assert _db(imgs[c], exact) <= (-40.0 if model == "trilinear" else -30.0), (view, c)
            assert _db(bl[c], exact) > _db(imgs[c], exact) + 10.0, (view, c)


@pytest.mark.parametrize("model", MODELS)
def test_weights_and_the_default_view_with_a_model(mat, model):
    """weights= is the weighted sum of the model's channel images (one fold of the combination);
    the default view of the materials spectrum is their plain sum, the density's model view."""
    _, _, spec = mat
    v = fvr.View(40, -25, 5)
    imgs = fvr.render(spec, v, 36, channels=True, model=model).astype(np.float64)
    for w in ({"bone": 1, "soft": 0.2}, {0: 2.0, 2: -1.0}, [0.5, 1.5, 3.0]):
        vec = C.resolve_weights(spec.channel_meta, w)
        got = fvr.render(spec, v, 36, weights=w, model=model)
        assert _db(got, np.tensordot(vec, imgs, axes=1)) <= -90.0, w
    assert _db(fvr.render(spec, v, 36, model=model), imgs.sum(0)) <= -60.0
    zero = fvr.render(spec, v, 36, weights={"bone": 0.0}, model=model)
    assert zero.shape == (36, 36) and not zero.any()


def _seg():
    rng = np.random.default_rng(7)
    s = np.zeros((15, 18, 20), np.uint8)
    s[3:11, 4:13, 2:10] = 3
    s[6:15, 3:10, 11:18] = 7
    s[1:5, 12:17, 12:17] = 9
    return s, rng.normal(100, 20, s.shape).astype(np.float32)


def test_label_masks_with_a_model():
    """A mask channel's axis view with the voxel model is the label's thickness
    (seg == k).sum(axis) x spacing (the box object's exact projection at the voxels' centres);
    weights over labels equal the weighted model views of the masks prepared alone."""
    s, vol = _seg()
    sp = (2.0, 1.0, 1.0)
    spec = fvr.prepare(vol, labels=s, spacing=sp)
    assert spec.channels == ("3", "7", "9")
    imgs = fvr.render(spec, fvr.View(), (18, 20), pixel_size=1.0, channels=True, model="voxel")
    for i, k in enumerate((3, 7, 9)):
        assert _db(imgs[i], (s == k).sum(axis=0) * sp[0]) <= -50.0, k
    v = fvr.View(20, 30, 0)
    for model in MODELS:
        got = fvr.render(spec, v, 30, weights={"7": 1.0, "9": 2.0}, model=model)
        own = [fvr.render(fvr.prepare((s == k).astype(np.float32), spacing=sp), v, 30, model=model) for k in (7, 9)]
        assert _db(got, own[0] + 2.0 * own[1]) <= -60.0, model


def test_label_values_and_transfer_with_a_model():
    """label_mode="value" (the volume inside a label) and a transfer function on basis knots
    (exactly a combination of the tents): against the exact projection of the interpolated
    object of the pointwise map, and the model's view of the map prepared directly."""
    s, vol = _seg()
    val = fvr.prepare(vol, labels=s, label_mode="value")
    v = fvr.View(40, -20, 10)
    inside = np.where(s == 7, vol, 0).astype(np.float32)
    direct = fvr.prepare(inside)
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2 for n in (14, 13, 16)], indexing="ij")
    bv = (100 * np.exp(-(x**2 + y**2 + z**2) / 20) + 20 * (abs(x) < 4)).astype(np.float32)
    basis = fvr.prepare(bv, basis=8)
    knots = basis.channel_meta["knots"]
    tf = [(knots[0], 0.0), (knots[3], 0.0), (knots[5], 1.0), (knots[7], 0.2)]
    t_of_v = np.interp(bv, [a for a, _ in tf], [b for _, b in tf]).astype(np.float32)
    direct_tf = fvr.prepare(t_of_v)
    w = fvr.View(30, 40, 0)
    for model in MODELS:
        tol = -45.0 if model == "trilinear" else -40.0
        got = fvr.render(val, v, 32, weights={"7": 1}, model=model)
        assert _db(got, fvr.render(direct, v, 32, model=model)) <= -60.0
        assert _db(got, exact_projection(inside, v.matrix, (32, 32), 1.0, model=model)) <= tol
        got = fvr.render(basis, w, 30, transfer=tf, model=model)
        exact = exact_projection(t_of_v, w.matrix, (30, 30), 1.0, model=model)
        assert _db(got, fvr.render(direct_tf, w, 30, model=model)) <= -60.0
        assert _db(got, exact) <= tol
        assert _db(fvr.render(basis, w, 30, transfer=tf), exact) > _db(got, exact) + 10.0


def _exact_transmission(R, w, mu):
    """The polyenergetic sum in float64, R (C, H, W) in g/cm^3 x mm clamped at 0."""
    L = -0.1 * np.tensordot(mu.T, np.maximum(R.astype(np.float64), 0.0), axes=1)
    return np.tensordot(w, np.exp(L), axes=1)


@pytest.mark.parametrize("model", MODELS)
def test_materials_drr_with_a_model(mat, singles, model):
    """A materials DRR with a model is the transmission of the model's per-material line
    integrals: bit for bit that of the same view's channels=True on the beam's nodes (one grid),
    and within the node bound of the exact sum over every bin taken of the one-channel spectra's
    model views; the band-limited DRR is much farther from it (its Gibbs lines)."""
    pytest.importorskip("spekpy")
    pytest.importorskip("xraydb")
    from fvr_numba import polychromatic as P

    _, sp, spec = mat
    pd, own = singles
    v = fvr.View(25, 15, 0)
    ch = fvr.Renderer(spec, 40, channels=True, model=model)
    R = ch(v)
    R_own = np.stack([fvr.render(own[c], v, 40, pixel_size=ch.pixel_size, model=model) for c in range(3)])
    for kw in ({"kvp": 80}, {"kvp": 120, "filtration": {"Al": 2.5}, "detector": "counting"}, {"kev": 70}):
        r = fvr.Renderer(spec, 40, drr=True, model=model, **kw)
        img = r(v)
        assert r.plan(v).Ly == ch.plan(v).Ly and r.plan(v).Lx == ch.plan(v).Lx
        assert np.array_equal(img, P.transmission(R, *r.chplan.beam)), kw
        if "kev" in kw:
            w, mu = P.table(spec.channels, kev=70.0)
        else:
            filt = P.check_filtration(kw.get("filtration"))
            w, mu = P.table(spec.channels, kvp=float(kw["kvp"]), filtration=filt, detector=kw.get("detector", "energy"))
        ref = _exact_transmission(R_own, w, mu)
        err = float(np.abs(img - ref).max())
        assert err <= 2e-3 and 0.5 < img.min() < 0.95, kw
        assert float(np.abs(fvr.render(spec, v, 40, drr=True, **kw) - ref).max()) > 10 * err, kw


def test_cost_counts_the_translates_arrays_and_outputs(mat):
    """Renderer.cost of a model's channel view: the blocks' samples, each array's taps (one
    stored array is priced as the plain model view), each output's fold and FFT; the predicted
    bytes bound what the render allocates (traced), the plan included."""
    _, _, spec = mat
    v = fvr.View(30, 20, 10)
    for model in MODELS:
        plain = fvr.Renderer(spec, 40, model=model)
        one = fvr.Renderer(spec, 40, weights={"bone": 1}, model=model)
        three = fvr.Renderer(spec, 40, weights={"bone": 1, "soft": 0.2}, model=model)
        images = fvr.Renderer(spec, 40, channels=True, model=model)
        plan = images.plan(v)
        c = {k: r.cost(v) for k, r in (("plain", plain), ("one", one), ("three", three), ("images", images))}
        assert c["images"].slice[0] == vm.block_samples(plan.blocks) == c["plain"].slice[0]
        assert c["one"].seconds == pytest.approx(c["plain"].seconds, rel=1e-12)
        assert c["three"].seconds > 1.5 * c["one"].seconds and c["three"].nbytes == c["one"].nbytes
        fold = plan.Ly * plan.Lx * 16  # one output's folded spectrum (complex128): two more
        assert c["images"].seconds > c["three"].seconds and c["images"].nbytes >= c["one"].nbytes + 2 * fold
        same_grid = one_tail(spec, min(spec.encoding.tail, MODEL_TAIL))  # the band-limited view on the model's grid
        bl = fvr.Renderer(same_grid, 40, channels=True).cost(v)
        assert c["images"].seconds > bl.seconds
        for r in (three, images, fvr.Renderer(spec, 40, drr=True, kev=60, model=model)):
            r(v)
            tracemalloc.start()
            try:
                r(v)
                peak = tracemalloc.get_traced_memory()[1]
            finally:
                tracemalloc.stop()
            nbytes = r.cost(v).nbytes
            assert 0.5 * nbytes < peak <= nbytes, (model, peak, nbytes)


def test_refused_with_a_model():
    """Lights, ambient and depth cue stay refused with a model, channel views or not: a
    ValueError naming model (before the channel options' own checks)."""
    hu = _slabs((10, 11, 12))
    spec = fvr.prepare(hu, units="hu", materials="auto")  # channels come without shading
    for extra in ({"depth_cue": 0.5}, {"ambient": 0.3}):
        for chan in ({}, {"weights": {"bone": 1}}, {"channels": True}, {"drr": True, "kvp": 100}):
            with pytest.raises(ValueError, match="model='voxel'"):
                fvr.Renderer(spec, 16, model="voxel", **extra, **chan)
    lit = fvr.prepare(hu, shading=True)
    with pytest.raises(ValueError, match="model='trilinear'"):
        fvr.Renderer(lit, 16, model="trilinear", lights=[fvr.Light((0, 0, -1))], channels=True)
    with pytest.raises(ValueError, match="model"):
        fvr.Renderer(spec, 16, model="box", weights={"bone": 1})


def test_service_params_and_cli_take_a_model_with_channels(mat, tmp_path):
    """The view parameters pass model= with weights / channel / transfer / kvp (the frame key and
    ETag include it); the CLI renders a voxel-model polyenergetic DRR of a materials volume."""
    pytest.importorskip("spekpy")
    pytest.importorskip("xraydb")
    from fvr_numba import cli
    from fvr_numba.service.params import ViewParams

    hu, _, spec = mat
    cases = [
        ({"weights": "bone:1,soft:0.2"}, {"weights": {"bone": 1.0, "soft": 0.2}}),
        ({"channel": "bone"}, {"weights": {"bone": 1.0}}),
        ({"mode": "drr", "kvp": 120.0}, {"drr": True, "kvp": 120.0}),
    ]
    for kw, core in cases:
        a, b = ViewParams(**kw), ViewParams(model="voxel", **kw)
        assert a.key != b.key and ViewParams(model="bandlimited", **kw).key == a.key
        r = b.renderer(spec)
        assert r.model == "voxel" and r.chplan is not None
        ref = fvr.Renderer(spec, r.size, pixel_size=r.pixel_size, model="voxel", **core)
        assert np.array_equal(r(b.view), ref(b.view)), kw
    basis = fvr.prepare(np.linspace(0, 1, 8 * 9 * 10, dtype=np.float32).reshape(8, 9, 10), basis=4)
    r = ViewParams(model="trilinear", transfer="0:0,0.5:1,1:0").renderer(basis)
    assert r.model == "trilinear" and r.chplan is not None
    src = tmp_path / "ct.npy"
    np.save(src, _slabs((10, 11, 12)))
    out, band = tmp_path / "v.npy", tmp_path / "b.npy"
    common = ["render", str(src), "--units", "hu", "--drr", "--materials", "--kvp", "120", "--size", "24"]
    assert cli.main(common + ["--model", "voxel", "-o", str(out)]) == 0
    assert cli.main(common + ["-o", str(band)]) == 0
    img = np.load(out)
    assert img.shape == (24, 24) and 0.5 < img.min() < 1.0 and img.max() <= 1.0
    assert not np.array_equal(img, np.load(band))
