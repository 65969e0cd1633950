"""Section 3: frequency-domain depth cueing and hemispherical shading against exact references.

The references are built from the volume's DTFT only (tests/reference.py): P[d f], P[d |grad f|]
(numpy.gradient's stencil) and the moment term P[(grad f . L) d], obtained from the product rule
(grad f . L) d = grad(f d) . L - f (grad d . L), whose first part is the moment i 2 pi (s . L) of
the DTFT of f d.
"""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba.rendering import half_diagonal
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import THREE, db, reference_image

rng = np.random.default_rng(777)
VIEWS = [fvr.View(*a) for a in rng.uniform([-180, -90, -180], [180, 90, 180], size=(2, 3))]
BOUND = {"balanced": -40.0, "high": -55.0}


@pytest.fixture(scope="module")
def smooth():
    vol = phantoms.smooth_blobs((26, 24, 28), seed=11)
    return vol, {q: fvr.prepare(vol, quality=q, shading=True) for q in BOUND}


CASES = {
    "depth cue": dict(depth_cue=0.6),
    "sine depth cue": dict(depth_cue=0.8, depth_cue_mode="sine"),
    "one light": dict(ambient=0.2, lights=[fvr.Light((1, 0, 0), (1, 1, 1))]),
    "three coloured lights": dict(ambient=0.2, lights=THREE),
    "lights + depth cue": dict(depth_cue=0.6, ambient=(0.1, 0.2, 0.3), lights=THREE),
    "toward light + depth cue": dict(depth_cue=0.7, lights=[fvr.Light((0.3, 0.2, 1.0), (1, 1, 1))]),
    "lights + sine cue": dict(depth_cue=0.5, depth_cue_mode="sine", lights=THREE[:2]),
}


@pytest.mark.parametrize("quality", list(BOUND))
@pytest.mark.parametrize("case", list(CASES))
def test_against_exact_reference(smooth, quality, case):
    vol, specs = smooth
    kw = CASES[case]
    for v in VIEWS:
        img = fvr.render(specs[quality], v, **kw)
        ref = reference_image(
            vol,
            v,
            img.shape[:2],
            kw.get("depth_cue", 0.0),
            kw.get("depth_cue_mode", "linear"),
            kw.get("ambient"),
            kw.get("lights", ()),
        )
        assert img.shape == ref.shape
        assert db(img, ref) <= BOUND[quality], case


def test_real_ct_lights_and_depth_cue():
    vol = phantoms.headsq()
    if vol is None:
        pytest.skip("../shared/data not present")
    vol = vol.astype(np.float64)
    spec = fvr.prepare(vol, quality="balanced", shading=True)
    kw = CASES["lights + depth cue"]
    v = VIEWS[0]
    img = fvr.render(spec, v, **kw)
    ref = reference_image(vol, v, img.shape[:2], kw["depth_cue"], "linear", kw["ambient"], kw["lights"])
    assert db(img, ref) <= BOUND["balanced"]


def test_depth_cue_weights_near_more_than_far():
    """A blob symmetric in depth at t0 is weighted exactly by d(t0) under the linear cue."""
    shape = (40, 24, 24)
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2 for n in shape], indexing="ij")
    Rh = half_diagonal(shape)
    v = fvr.View(0, 0, 0)  # V = +z, so t = z
    imgs = {}
    for t0 in (-10.0, 10.0):
        blob = np.exp(-((z - t0) ** 2 + y**2 + x**2) / 8)
        spec = fvr.prepare(blob)
        cued = fvr.render(spec, v, size=(24, 24), depth_cue=0.8)
        plain = fvr.render(spec, v, size=(24, 24))
        assert db(cued, (1 - 0.8 * (t0 + Rh) / (2 * Rh)) * plain) < -50
        imgs[t0] = cued
    assert imgs[-10.0].sum() > 1.5 * imgs[10.0].sum()


def _ball(n=32, r0=9.0):
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2] * 3, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    return 1.0 / (1.0 + np.exp((r - r0) / 1.5))


@pytest.fixture(scope="module")
def ball():
    vol = _ball()
    return fvr.prepare(vol, shading=True)


@pytest.mark.parametrize(
    "direction, half", [((1, 0, 0), "right"), ((-1, 0, 0), "left"), ((0, 1, 0), "top"), ((0, -1, 0), "bottom")]
)
def test_lit_side_is_bright(ball, direction, half):
    img = fvr.render(ball, fvr.View(20, 10, 0), size=(40, 40), lights=[fvr.Light(direction, (1, 1, 1))])
    g = img[..., 0]
    parts = {
        "right": (g[:, 20:].sum(), g[:, :20].sum()),
        "left": (g[:, :20].sum(), g[:, 20:].sum()),
        "top": (g[:20].sum(), g[20:].sum()),
        "bottom": (g[20:].sum(), g[:20].sum()),
    }
    lit, dark = parts[half]
    assert lit > 1.5 * dark


def test_toward_viewer_light_with_depth_cue(ball):
    """Toward the viewer, the near (front) surface is lit; with depth cue it outweighs the back."""
    v = fvr.View(0, 0, 0)
    toward = fvr.render(ball, v, size=(40, 40), depth_cue=0.8, lights=[fvr.Light((0, 0, 1), (1, 1, 1))])[..., 0]
    away = fvr.render(ball, v, size=(40, 40), depth_cue=0.8, lights=[fvr.Light((0, 0, -1), (1, 1, 1))])[..., 0]
    assert toward.sum() > 1.1 * away.sum()


def test_ambient_only_is_grey_projection(ball):
    v = fvr.View(10, 20, 30)
    rgb = fvr.render(ball, v, ambient=0.5)
    grey = fvr.render(ball, v)
    assert rgb.shape == grey.shape + (3,)
    for ch in range(3):
        assert np.allclose(rgb[..., ch], 0.5 * grey, rtol=1e-5, atol=1e-6 * np.abs(grey).max())


def test_three_lights_equal_sum_of_single_lights(ball):
    v = fvr.View(40, -20, 10)
    together = fvr.render(ball, v, lights=THREE)
    apart = sum(fvr.render(ball, v, lights=[L]) for L in THREE)
    assert db(together, apart) < -90


def test_spatial_twin_agrees(ball):
    vol = _ball()
    v = fvr.View(30, 20, 10)
    kw = dict(depth_cue=0.5, ambient=0.3, lights=THREE[:2])
    a = fvr.render(fvr.prepare(vol, quality="high", shading=True), v, **kw)
    b = fvr.render_spatial(vol, v, **kw)
    assert db(a, b) <= -30


@pytest.mark.parametrize(
    "kw, exc",
    [
        (dict(depth_cue=-0.1), ValueError),
        (dict(depth_cue=1.5), ValueError),
        (dict(depth_cue=float("nan")), ValueError),
        (dict(depth_cue_mode="cubic", depth_cue=0.5), ValueError),
        (dict(ambient=-1), ValueError),
        (dict(ambient="bright"), TypeError),
        (dict(lights=[fvr.Light()] * 9), ValueError),
        (dict(lights=["right"]), TypeError),
    ],
)
def test_bad_shading_input(ball, kw, exc):
    with pytest.raises(exc):
        fvr.render(ball, fvr.View(), **kw)


@pytest.mark.parametrize(
    "kw",
    [
        dict(direction=(0, 0, 0)),
        dict(color=(1, 1)),
        dict(color=(1, float("nan"), 0)),
        dict(color=(1, -1, 0)),
        dict(direction=(1, 2)),
    ],
)
def test_bad_light(kw):
    with pytest.raises(ValueError):
        fvr.Light(**kw)


def test_lights_need_shading_spectrum():
    spec = fvr.prepare(_ball(16))
    with pytest.raises(ValueError, match="shading=True"):
        fvr.render(spec, fvr.View(), lights=[fvr.Light()])
