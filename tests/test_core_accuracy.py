"""Accuracy of fvr.render against the exact band-limited projection (tests/reference.py)."""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection

rng = np.random.default_rng(12345)
OBLIQUE = [fvr.View(*a) for a in rng.uniform([-180, -90, -180], [180, 90, 180], size=(3, 3))]
BOUND = {"fast": -25.0, "balanced": -40.0, "high": -60.0}


def _worst(vol, spec, views, size=None, **kw):
    errs = []
    for v in views:
        img = fvr.render(spec, v, size, **kw)
        ref = reference_projection(vol - spec.background, v.matrix, img.shape)
        errs.append(db(img, ref))
    return max(errs)


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
@pytest.mark.parametrize("shape", [(24, 28, 32), (25, 21, 30)])
def test_smooth_phantom_oblique(quality, shape):
    vol = phantoms.smooth_blobs(shape, seed=sum(shape))
    spec = fvr.prepare(vol, quality=quality)
    assert _worst(vol, spec, OBLIQUE) <= BOUND[quality]


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_corner_content(quality):
    vol = phantoms.corner_content((26, 24, 28))
    spec = fvr.prepare(vol, quality=quality)
    assert _worst(vol, spec, OBLIQUE + [fvr.View(0, 0, 0)]) <= BOUND[quality]


def test_corner_content_never_wraps():
    """A corner block must not reappear on the far side of the image at any view."""
    vol = phantoms.corner_cube((24, 24, 24))
    spec = fvr.prepare(vol, quality="high")
    for v in OBLIQUE:
        img = fvr.render(spec, v)
        ref = reference_projection(vol, v.matrix, img.shape)
        far = np.abs(ref) < 1e-3 * np.abs(ref).max()
        # a wrapped replica would arrive at full strength; band-limited ringing is ~1e-3
        assert np.abs(img[far]).max() < 1e-2 * np.abs(ref).max()


@pytest.mark.parametrize("quality", ["balanced", "high"])
def test_ct_box_with_air(quality):
    """A constant -1000 background: the box's faces are real edges; same bounds."""
    vol = phantoms.ct_box((24, 26, 22))
    spec = fvr.prepare(vol, quality=quality)
    assert _worst(vol, spec, OBLIQUE[:2]) <= BOUND[quality]


def test_background_edge_is_f_minus_b():
    vol = phantoms.ct_box((24, 26, 22))
    spec = fvr.prepare(vol, quality="balanced", background="edge")
    assert (
        abs(
            spec.background
            - np.median(
                np.concatenate(
                    [
                        vol[0].ravel(),
                        vol[-1].ravel(),
                        vol[:, 0].ravel(),
                        vol[:, -1].ravel(),
                        vol[:, :, 0].ravel(),
                        vol[:, :, -1].ravel(),
                    ]
                )
            )
        )
        < 1e-9
    )
    assert _worst(vol, spec, OBLIQUE[:2]) <= BOUND["balanced"]
    spec2 = fvr.prepare(vol, quality="balanced", background=-1000)
    assert spec2.background == -1000.0


@pytest.mark.parametrize(
    "axis_view, axis, transform",
    [
        (fvr.View(0, 0, 0), 0, lambda a: a),  # looking down +z: rows y, cols x
        (fvr.View(180, 0, 0), 0, lambda a: a[:, ::-1]),  # from behind: x flips
        (fvr.View(90, 0, 0), 2, lambda a: a.T[:, ::-1]),  # looking along +x: U = -z, W = y
        (fvr.View(0, -90, 0), 1, lambda a: a[::-1, :].copy()),  # looking along +y
    ],
)
def test_axis_aligned_equals_sum(axis_view, axis, transform):
    vol = phantoms.corner_content((20, 23, 26))
    spec = fvr.prepare(vol, quality="high")
    R = axis_view.matrix
    ref = transform(vol.sum(axis=axis))
    # orient the reference by the view: rows follow W, columns U
    img = fvr.render(spec, axis_view, size=ref.shape)
    if db(img, ref) > -60:
        img_t = fvr.render(spec, axis_view, size=ref.shape[::-1])
        raise AssertionError(f"{db(img, ref):.1f} dB; U={R[:, 0]}, W={R[:, 1]}, shape {img_t.shape}")


def test_float16_close_to_float32():
    vol = phantoms.smooth_blobs((28, 24, 30), seed=4)
    s16 = fvr.prepare(vol, quality="high", storage="float16")
    s32 = fvr.prepare(vol, quality="high", storage="float32")
    for v in OBLIQUE:
        assert db(fvr.render(s16, v), fvr.render(s32, v)) <= -60


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_adaptive_default_costs_at_most_1db(quality):
    vol = phantoms.headsq()
    if vol is None:
        vol = phantoms.ct_box((40, 36, 32))
    spec = fvr.prepare(vol, quality=quality)
    for v in OBLIQUE[:2]:
        ref = reference_projection(vol.astype(np.float64), v.matrix, fvr.default_size(vol.shape))
        e_full = db(fvr.render(spec, v, adaptive=False), ref)
        e_adapt = db(fvr.render(spec, v), ref)
        assert e_adapt <= e_full + 1.0


@pytest.mark.parametrize("tol", [-15.0, -25.0, -35.0])
def test_adaptive_eq16_bound_holds_on_images(tol):
    """Eq. 16 bounds the error of the adaptive scheme against the large filter alone."""
    vol = phantoms.headsq()
    if vol is None:
        # headsq's air is ~0; with -1000 air at every face `fast` takes its stronger filter (the
        # aliasing prediction), another adaptive regime than the 3^3 one this test is about
        vol = phantoms.ct_box((40, 36, 32)) + 1000.0
    spec = fvr.prepare(vol, quality="fast", adaptive_db=tol)
    fracs = []
    for v in OBLIQUE[:2]:
        full = fvr.render(spec, v, adaptive=False)
        img, st = fvr.Renderer(spec).render_with_stats(v)
        assert db(img, full) <= tol
        fracs.append(st["large_fraction"])
    if tol == -15.0:  # a loose tolerance must actually save work
        assert max(fracs) < 0.8


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32, np.float64])
def test_input_dtypes(dtype):
    vol = (phantoms.smooth_blobs((22, 20, 24), seed=3) * 100).astype(dtype)
    spec = fvr.prepare(vol)
    v = OBLIQUE[0]
    img = fvr.render(spec, v)
    assert img.dtype == np.float32
    assert db(img, reference_projection(vol.astype(np.float64), v.matrix, img.shape)) <= -40


def test_odd_and_even_output_sizes_and_zoom():
    vol = phantoms.smooth_blobs((24, 27, 30), seed=9)
    spec = fvr.prepare(vol, quality="high")
    v = OBLIQUE[1]
    for size in [(41, 40), (40, 41), (33, 52)]:
        img = fvr.render(spec, v, size)
        assert img.shape == size
        assert db(img, reference_projection(vol, v.matrix, size)) <= -60
    for p in (0.5, 2.0):
        img = fvr.render(spec, v, (30, 30), pixel_size=p)
        assert db(img, reference_projection(vol, v.matrix, (30, 30), pixel_size=p)) <= -60


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_real_ct_headsq(quality):
    vol = phantoms.headsq()
    if vol is None:
        pytest.skip("../shared/data not present")
    spec = fvr.prepare(vol, quality=quality)
    for v in OBLIQUE[:2]:
        img = fvr.render(spec, v)
        ref = reference_projection(vol.astype(np.float64), v.matrix, img.shape)
        assert db(img, ref) <= BOUND[quality]


@pytest.mark.parametrize("quality", ["fast", "balanced"])
def test_large_image_computes_a_window(quality):
    """An image much larger than the projected extent: the inverse FFT covers only a window
    around the footprint (planning.grid_window) and the rest is zero; the whole image must still
    match the exact reference, also panned so that the window is cut by the image's border."""
    vol = phantoms.corner_content((20, 22, 18))
    spec = fvr.prepare(vol, quality=quality)
    size = (131, 122)
    for v, center in [(OBLIQUE[0], None), (OBLIQUE[1], (17.5, -21.0)), (fvr.View(0, 0, 0), (-40.0, 33.0))]:
        img, st = fvr.Renderer(spec, size, center=center).render_with_stats(v)
        assert img.shape == size
        assert st["fft_shape"][0] < size[0] and st["fft_shape"][1] < size[1]
        ref = reference_projection(vol, v.matrix, size, center=center)
        assert db(img, ref) <= BOUND[quality]


def test_reference_center_matches_a_crop():
    """The oracle's own pan (used above) against a crop of a larger reference image."""
    vol = phantoms.smooth_blobs((16, 18, 14), seed=4)
    R = OBLIQUE[2].matrix
    full = reference_projection(vol, R, (40, 44))
    panned = reference_projection(vol, R, (20, 20), center=(6.0, -4.0))
    assert db(panned, full[20 - 10 - 4 : 20 + 10 - 4, 22 - 10 + 6 : 22 + 10 + 6]) <= -100


@pytest.mark.parametrize("W", [3, 4, 5, 6])
@pytest.mark.parametrize(
    "cues",
    [{}, {"depth_cue": 0.7, "ambient": 0.3, "lights": [fvr.Light(direction=(0.3, 1.0, 0.5), color=(1.0, 0.5, 0.2))]}],
)
def test_unrolled_interior_path_equals_generic_loops(monkeypatch, W, cues):
    """The slice kernel's unrolled interior gathers (one body per filter width) give the
    generic loops' result to rounding, for plain, depth-cued and shaded renders."""
    from fvr_numba import filters
    from fvr_numba import preparation as P

    vol = phantoms.smooth_blobs((22, 20, 24), seed=W)
    cfg = P.configure(filter=filters.kaiser_bessel(1.25, W), tail=0.0, shading=bool(cues), adaptive_db=None)
    spec = P.run(vol, cfg)
    assert spec.filter.width == W
    for v in OBLIQUE[:2]:
        fast = fvr.render(spec, v, **cues)
        slow, _ = fvr.Renderer(spec, **cues)._render(v, unrolled=False)
        assert db(fast, slow) <= -110


def test_small_filter_weight():
    """c = sum(w r) / sum(w r^2), r = sinc / h1: 1 for content at the centre, < 1 when it
    spreads towards the faces (where the premultiplier boosts the nearest-voxel value)."""
    from fvr_numba import filters

    f = filters.make_filter("fast")
    centre = np.zeros((20, 21, 22))
    centre[10, 10, 11] = 1.0  # FFT coordinate q = 0 on every axis
    assert filters.small_weight(centre, (25, 27, 28), f) == pytest.approx(1.0)
    c = filters.small_weight(np.ones((20, 21, 22)), (25, 27, 28), f)
    assert 0.0 < c < 0.5
    assert filters.small_weight(np.zeros((4, 4, 4)), (5, 5, 5), f) == 1.0
    # the bound of eq. 16 follows the weight: h2 = c sinc
    assert filters.hd_max_3d((20, 21, 22), (25, 27, 28), f, c) != filters.hd_max_3d((20, 21, 22), (25, 27, 28), f)


def test_small_filter_weight_lowers_the_adaptive_error():
    """The weighted 1x1x1 filter is closer to the large filter than the unweighted one."""
    vol = phantoms.headsq()
    if vol is None:
        vol = phantoms.ct_box((40, 36, 32))
    import dataclasses

    spec = fvr.prepare(vol, quality="fast", adaptive_db=-15.0)
    c = spec.encoding.small_weight
    assert 0.0 < c < 1.0 and c == spec.info["small_weight"]
    unweighted = dataclasses.replace(spec, encoding=dataclasses.replace(spec.encoding, small_weight=1.0))
    for v in OBLIQUE[:2]:
        full = fvr.render(spec, v, adaptive=False)
        weighted = fvr.render(spec, v)
        plain = fvr.render(unweighted, v)
        assert db(weighted, full) < db(plain, full) - 1.0


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (2.0, 0.7, 1.1)])
def test_the_references_three_ways_agree(spacing):
    """The oracle's three evaluations of the slice (a direct sum, FINUFFT type 2 at the slice's
    points in 3D, FINUFFT type 1 on its 2D grid): the same images, odd and even sizes, panned,
    anisotropic voxels, a non-square grid."""
    pytest.importorskip("finufft")
    vol = np.random.default_rng(3).random((9, 12, 10)) + phantoms.smooth_blobs((9, 12, 10), seed=1)
    R = fvr.View(37, -21, 64).matrix
    kw = dict(pixel_size=0.8, spacing=spacing, L=(61, 91), center=(1.5, -0.5))
    direct = reference_projection(vol, R, (21, 30), method="direct", **kw)
    assert db(reference_projection(vol, R, (21, 30), method="finufft", **kw), direct) < -180
    assert db(reference_projection(vol, R, (21, 30), method="slice", **kw), direct) < -220
