"""``render_spatial``: the ray-marching twin of ``render`` (geometry, depth cue, shading, errors)."""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db as _ref_db

SHAPE = (24, 28, 32)


@pytest.fixture(scope="module")
def blobs():
    return phantoms.smooth_blobs(SHAPE, seed=3)


def db(img, ref) -> float:
    """Error in dB, -inf-safe (identical images give -400)."""
    with np.errstate(divide="ignore"):
        return max(_ref_db(img, ref), -400.0)


def _ball(n=32, r0=9.0, width=1.5):
    Z, Y, X = phantoms._grid((n, n, n))
    r = np.sqrt(Z * Z + Y * Y + X * X)
    return 1.0 / (1.0 + np.exp((r - r0) / width))


def _gauss(shape, c_zyx, s=1.5):
    Z, Y, X = phantoms._grid(shape)
    return np.exp(-((Z - c_zyx[0]) ** 2 + (Y - c_zyx[1]) ** 2 + (X - c_zyx[2]) ** 2) / (2 * s * s))


def _half_diag(shape):
    return 0.5 * float(np.linalg.norm(np.array(shape, dtype=np.float64) - 1.0))


# ---------------------------------------------------------------- geometry and accuracy


def test_axis_view_is_sum(blobs):
    img = fvr.render_spatial(blobs, fvr.View(0, 0, 0), size=SHAPE[1:])
    assert img.shape == SHAPE[1:] and img.dtype == np.float32
    # samples at step 0.5 hit the voxel centres: the trapezoid rule is exact for the
    # piecewise-linear interpolant, so only float32 rounding is left (measured -151 dB)
    assert db(img, blobs.sum(axis=0)) < -100


def test_axis_views_exact_for_rough_data():
    vol = np.random.default_rng(0).uniform(0, 1, (10, 12, 14))
    S0, S2 = vol.sum(axis=0), vol.sum(axis=2)
    # looking down +z; down -z (columns flip); along +x (U = -z: columns run backwards in z)
    np.testing.assert_allclose(fvr.render_spatial(vol, (0, 0, 0), (12, 14)), S0, rtol=1e-5)
    np.testing.assert_allclose(fvr.render_spatial(vol, (180, 0, 0), (12, 14)), S0[:, ::-1], rtol=1e-5)
    np.testing.assert_allclose(fvr.render_spatial(vol, (90, 0, 0), (12, 10)), S2[::-1].T, rtol=1e-5)
    # roll 90: U = +y, W = -x
    np.testing.assert_allclose(fvr.render_spatial(vol, (0, 0, 90), (14, 12)), S0.T[::-1], rtol=1e-5)


def test_pixel_size_and_default_size(blobs):
    # pixel 2 at half the pixels: every pixel sits between four voxel columns -> 2x2 means
    img = fvr.render_spatial(blobs, fvr.View(), size=(14, 16), pixel_size=2.0)
    S = blobs.sum(axis=0)
    ref = 0.25 * (S[0::2, 0::2] + S[1::2, 0::2] + S[0::2, 1::2] + S[1::2, 1::2])
    np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-6 * S.max())
    assert fvr.render_spatial(blobs, fvr.View(30, 20, 0)).shape == fvr.default_size(SHAPE)
    assert fvr.render_spatial(blobs, (30, 20, 0), 20).shape == (20, 20)


def test_oblique_view_matches_frequency_renderer():
    vol = phantoms.smooth_blobs((32, 32, 32), seed=1, k=4)
    spec = fvr.prepare(vol, quality="high")
    for view in (fvr.View(30, 20, 10), fvr.View(-70, 45, 0)):
        ref = fvr.render(spec, view)
        img = fvr.render_spatial(vol, view)
        assert img.shape == ref.shape and img.ndim == 2
        # the gap is trilinear interpolation's blur, not sampling (step 0.25 gives the same)
        assert db(img, ref) < -30  # measured -36 dB


def test_line_integral_is_preserved_for_every_view(blobs):
    total = blobs.sum()
    for view in ((0, 0, 0), (37, -21, 5), (120, 60, 200)):
        img = fvr.render_spatial(blobs, view)
        assert abs(float(img.sum(dtype=np.float64)) - total) < 2e-3 * total


def test_background_and_dtypes(blobs):
    base = fvr.render_spatial(blobs, (30, 20, 0))
    shifted = fvr.render_spatial(blobs - 100.0, (30, 20, 0), background=-100.0)
    assert db(shifted, base) < -80
    edge = fvr.render_spatial(blobs + 7.0, (30, 20, 0), background="edge")
    assert db(edge, base) < -60  # the faces of the phantom are ~0, so b ~ 7
    u8 = np.round(blobs / blobs.max() * 200).astype(np.uint8)
    a = fvr.render_spatial(u8, (30, 20, 0))
    b = fvr.render_spatial(u8.astype(np.float64), (30, 20, 0))
    assert db(a, b) < -100
    # a non-contiguous view is fine
    c = fvr.render_spatial(blobs[:, ::-1, :], (0, 0, 0), size=SHAPE[1:])
    assert db(c, blobs.sum(axis=0)[::-1]) < -100


# ---------------------------------------------------------------- depth cue


@pytest.mark.parametrize("view", [fvr.View(0, 0, 0), fvr.View(35, -25, 10)])
def test_depth_cue_weights_a_blob_by_its_depth(view):
    shape = (32, 32, 32)
    R = _half_diag(shape)
    for x0 in ((6.0, -3.0, 2.0), (-7.0, 4.0, -5.0)):  # (z, y, x)
        vol = _gauss(shape, x0)
        t0 = float(view.V @ np.array([x0[2], x0[1], x0[0]]))
        plain = fvr.render_spatial(vol, view)
        for c in (0.3, 1.0):
            cued = fvr.render_spatial(vol, view, depth_cue=c)
            d = 1.0 - c * (t0 + R) / (2 * R)
            # a symmetric blob under a linear weight: exactly the weight at its centre
            assert db(cued, d * plain) < -50


def test_depth_cue_favours_the_nearer_blob():
    shape = (32, 32, 32)
    near, far = (-8.0, 0.0, -7.0), (8.0, 0.0, 7.0)  # (z, y, x); View(0,0,0) looks down +z
    vol = _gauss(shape, near) + _gauss(shape, far)
    img = fvr.render_spatial(vol, fvr.View(), size=(32, 32), depth_cue=0.6)
    left, right = img[:, :16].sum(), img[:, 16:].sum()
    assert left > 1.2 * right
    R = _half_diag(shape)
    ratio = (1 - 0.6 * (-8 + R) / (2 * R)) / (1 - 0.6 * (8 + R) / (2 * R))
    assert abs(left / right - ratio) < 1e-3 * ratio
    # one-voxel uniform slabs at several depths: every pixel is exactly the cue at the slab's
    # depth (the tent of a voxel layer is symmetric and its samples fall on knots)
    for c in (0.5, 1.0):
        for k in (0, 5, 16, 31):
            slab = np.zeros(shape)
            slab[k] = 1.0
            img = fvr.render_spatial(slab, fvr.View(), size=(32, 32), depth_cue=c)
            d = 1.0 - c * ((k - 15.5) + R) / (2 * R)
            np.testing.assert_allclose(img, d, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- shading


def test_shading_matches_the_formula_on_an_axis_view():
    """View(0,0,0) samples the voxel centres exactly: the spatial renderer must reproduce
    I_ch = amb_ch sum f + sum_i col_i,ch (sum |g| - sum g . L_i) / 2 from numpy.gradient."""
    vol = phantoms.smooth_blobs((20, 22, 24), seed=7)
    gz, gy, gx = np.gradient(vol)
    gm = np.sqrt(gx * gx + gy * gy + gz * gz)
    view = fvr.View()
    lights = [fvr.Light((1, 0.5, 0.3), (1.0, 0.6, 0.2)), fvr.Light((-0.2, -1, 0.4), (0.1, 0.3, 0.9))]
    amb = (0.2, 0.1, 0.05)
    ref = np.zeros((22, 24, 3))
    for ch in range(3):
        ref[..., ch] = amb[ch] * vol.sum(axis=0)
        for light in lights:
            L = light.world(view.matrix)
            gl = gx * L[0] + gy * L[1] + gz * L[2]
            ref[..., ch] += light.color[ch] * 0.5 * (gm.sum(axis=0) - gl.sum(axis=0))
    img = fvr.render_spatial(vol, view, (22, 24), ambient=amb, lights=lights)
    assert img.shape == (22, 24, 3) and img.dtype == np.float32
    assert db(img, ref) < -100


def test_ball_is_lit_from_the_light_side():
    ball = _ball()
    view = fvr.View(20, 10, 0)
    n = 32

    def lit(direction, **kw):
        img = fvr.render_spatial(ball, view, (n, n), lights=[fvr.Light(direction)], **kw)
        assert img.shape == (n, n, 3)
        assert np.all(img[..., 0] == img[..., 1]) and np.all(img[..., 1] == img[..., 2])
        return img[..., 0].astype(np.float64)

    right, left = lit((1, 0, 0)), lit((-1, 0, 0))
    assert right[:, n // 2 :].sum() > 2 * right[:, : n // 2].sum()
    assert left[:, : n // 2].sum() > 2 * left[:, n // 2 :].sum()
    up = lit((0, 1, 0))  # up = toward row 0
    assert up[: n // 2].sum() > 2 * up[n // 2 :].sum()
    # seen through, the front and back faces share a pixel: a light toward the viewer only
    # shows with depth cueing, which favours the (lit) front face:
    # I_toward - I_away = P[d df/dt] = (c / 2R) P[f]
    c = 0.8
    toward, away = lit((0, 0, 1), depth_cue=c), lit((0, 0, -1), depth_cue=c)
    assert toward.sum() > 1.1 * away.sum()
    P = fvr.render_spatial(ball, view, (n, n)).astype(np.float64)
    expect = c / (2 * _half_diag(ball.shape)) * P.sum()
    assert abs((toward.sum() - away.sum()) - expect) < 0.03 * expect
    # without the cue both equal P[|grad f|] / 2
    t0, a0 = lit((0, 0, 1)), lit((0, 0, -1))
    assert abs(t0.sum() - a0.sum()) < 1e-3 * t0.sum()


def test_ambient_and_colours():
    ball = _ball(24, 6.0)
    view = fvr.View(40, -30, 15)
    P = fvr.render_spatial(ball, view, 30)
    amb = fvr.render_spatial(ball, view, 30, ambient=0.4)
    assert amb.shape == (30, 30, 3) and amb.dtype == np.float32
    for ch in range(3):
        np.testing.assert_allclose(amb[..., ch], 0.4 * P, rtol=1e-5, atol=1e-6 * P.max())
    rgb = fvr.render_spatial(ball, view, 30, ambient=(0.1, 0.2, 0.3))
    for ch, a in enumerate((0.1, 0.2, 0.3)):
        np.testing.assert_allclose(rgb[..., ch], a * P, rtol=1e-5, atol=1e-6 * P.max())
    # lights add linearly and their colours scale the channels
    l1, l2 = fvr.Light((1, 1, 0), (1.0, 0.5, 0.0)), fvr.Light((0, -1, 1), (0.0, 0.5, 2.0))
    both = fvr.render_spatial(ball, view, 30, lights=[l1, l2], ambient=0.1, depth_cue=0.4)
    one = fvr.render_spatial(ball, view, 30, lights=l1, depth_cue=0.4)
    two = fvr.render_spatial(ball, view, 30, lights=[l2], depth_cue=0.4)
    a = fvr.render_spatial(ball, view, 30, ambient=0.1, depth_cue=0.4)
    np.testing.assert_allclose(both, one + two + a, rtol=1e-4, atol=1e-5 * both.max())
    assert np.all(one[..., 2] == 0) and np.allclose(one[..., 1], 0.5 * one[..., 0], rtol=1e-5)
    white = fvr.render_spatial(ball, view, 30, lights=[fvr.Light((1, 1, 0))], depth_cue=0.4)
    np.testing.assert_allclose(one[..., 0], white[..., 0], rtol=1e-5, atol=1e-6 * white.max())


def test_shading_matches_frequency_renderer():
    vol = phantoms.smooth_blobs((32, 32, 32), seed=1, k=4)
    spec = fvr.prepare(vol, quality="high", shading=True)
    view = fvr.View(30, 20, 10)
    kw = dict(lights=[fvr.Light((1, 0.5, 0.3), (1.0, 0.6, 0.3))], ambient=0.3, depth_cue=0.5)
    ref = fvr.render(spec, view, **kw)
    img = fvr.render_spatial(vol, view, **kw)
    assert img.shape == ref.shape == fvr.default_size(vol.shape) + (3,)
    assert db(img, ref) < -25


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kw, exc",
    [
        (dict(depth_cue=1.5), ValueError),
        (dict(depth_cue=-0.1), ValueError),
        (dict(depth_cue="0.5"), TypeError),
        (dict(lights=[fvr.Light()] * 9), ValueError),
        (dict(lights=["left"]), TypeError),
        (dict(lights=3), TypeError),
        (dict(ambient=-1.0), ValueError),
        (dict(ambient="grey"), TypeError),
        (dict(ambient=(1, 2)), ValueError),
        (dict(step=0.75), ValueError),
        (dict(step=0.0), ValueError),
        (dict(step="fine"), TypeError),
        (dict(pixel_size=0.0), ValueError),
        (dict(pixel_size="1"), TypeError),
        (dict(size="big"), TypeError),
        (dict(size=(0, 10)), ValueError),
        (dict(size=(10.5, 10)), TypeError),
        (dict(view="front"), TypeError),
        (dict(background="corner"), ValueError),
        (dict(background=[1.0]), TypeError),
    ],
)
def test_bad_arguments(kw, exc):
    vol = np.ones((4, 4, 4))
    view = kw.pop("view", fvr.View())
    with pytest.raises(exc):
        fvr.render_spatial(vol, view, **kw)


def test_bad_volumes():
    with pytest.raises(ValueError):
        fvr.render_spatial(np.ones((4, 4)), fvr.View())
    with pytest.raises(ValueError):
        fvr.render_spatial(np.full((4, 4, 4), np.nan), fvr.View())
    with pytest.raises(TypeError):
        fvr.render_spatial(np.ones((4, 4, 4), dtype=complex), fvr.View())
    with pytest.raises(TypeError):
        fvr.render_spatial(np.array([[["a"]]], dtype=object), fvr.View())
