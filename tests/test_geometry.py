"""Physical geometry: anisotropic voxel spacing, zoom (pixel_size) and pan (center)."""

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import THREE, db, reference_projection

rng = np.random.default_rng(4242)
VIEWS = [fvr.View(*a) for a in rng.uniform([-180, -90, -180], [180, 90, 180], size=(2, 3))]
BOUND = {"balanced": -40.0, "high": -60.0}
SPACINGS = [(2.0, 1.0, 1.0), (1.5, 3.2, 3.2)]


@pytest.mark.parametrize("spacing", SPACINGS)
@pytest.mark.parametrize("quality", list(BOUND))
def test_anisotropic_against_reference(spacing, quality):
    vol = phantoms.smooth_blobs((22, 26, 24), seed=21)
    spec = fvr.prepare(vol, quality=quality, spacing=spacing)
    for v in VIEWS:
        img = fvr.render(spec, v)
        ref = reference_projection(vol, v.matrix, img.shape, pixel_size=min(spacing), spacing=spacing)
        assert db(img, ref) <= BOUND[quality]


@pytest.mark.parametrize("zoom", [2.0, 0.5])
def test_zoom(zoom):
    spacing = (1.5, 3.2, 3.2)
    vol = phantoms.smooth_blobs((22, 26, 24), seed=22)
    spec = fvr.prepare(vol, quality="high", spacing=spacing)
    p = 1.5 / zoom
    v = VIEWS[0]
    img = fvr.render(spec, v, size=(48, 40), pixel_size=p)
    ref = reference_projection(vol, v.matrix, (48, 40), pixel_size=p, spacing=spacing)
    assert db(img, ref) <= -60


def test_center_pans_the_window():
    vol = phantoms.smooth_blobs((24, 24, 24), seed=23)
    spec = fvr.prepare(vol, quality="high", spacing=(1.0, 1.0, 2.0))
    v = fvr.View(25, 10, 0)
    full = fvr.render(spec, v, size=(60, 80))
    # shifting the window by (+10, -6) in (u, v) equals cropping the larger image
    panned = fvr.render(spec, v, size=(40, 40), center=(10.0, -6.0))
    crop = full[30 - 20 - 6 : 30 + 20 - 6, 40 - 20 + 10 : 40 + 20 + 10]
    assert db(panned, crop) <= -60


def test_uniform_slab_projects_to_thickness():
    """A slab T mm thick projects to value * T across its middle at any orientation."""
    spacing = (2.0, 1.0, 1.0)
    n = (20, 64, 64)
    vol = np.zeros(n)
    vol[6:14] = 3.0  # 8 slices * 2 mm = 16 mm thick slab, infinite laterally (inside the box)
    spec = fvr.prepare(vol, quality="high", spacing=spacing)
    for az in (0.0, 30.0):
        v = fvr.View(0, az, 0)  # tilt about x: the path through the slab grows as 1/cos
        img = fvr.render(spec, v, size=(16, 16))
        expected = 3.0 * 16.0 / np.cos(np.radians(az))
        assert abs(np.median(img) - expected) / expected < 0.01


def test_axis_view_with_spacing_is_scaled_sum():
    spacing = (2.0, 0.5, 0.5)
    vol = phantoms.corner_content((12, 20, 22))
    spec = fvr.prepare(vol, quality="high", spacing=spacing)
    img = fvr.render(spec, fvr.View(0, 0, 0), size=(20, 22), pixel_size=0.5)
    assert db(img, vol.sum(axis=0) * 2.0) <= -60


def test_lights_and_depth_cue_with_spacing():
    from fvr_numba.testing.reference import reference_image

    spacing = (1.5, 1.0, 1.0)
    vol = phantoms.smooth_blobs((20, 26, 24), seed=24)
    spec = fvr.prepare(vol, quality="high", shading=True, spacing=spacing)
    kw = dict(depth_cue=0.6, ambient=0.2, lights=THREE)
    v = VIEWS[1]
    img = fvr.render(spec, v, **kw)
    ref = reference_image(vol, v, img.shape[:2], 0.6, "linear", 0.2, THREE, spacing=spacing)
    assert db(img, ref) <= -55


def test_spatial_twin_with_spacing():
    spacing = (2.0, 1.0, 1.0)
    vol = phantoms.smooth_blobs((16, 30, 30), seed=25)
    spec = fvr.prepare(vol, quality="high", spacing=spacing)
    v = fvr.View(30, 40, 0)
    a = fvr.render(spec, v)
    b = fvr.render_spatial(vol, v, spacing=spacing)
    assert a.shape == b.shape
    assert db(a, b) <= -30


@pytest.mark.parametrize("spacing", [(0, 1, 1), (-1, 1, 1), (1, 1), (1, float("nan"), 1)])
def test_bad_spacing(spacing):
    with pytest.raises(ValueError):
        fvr.prepare(np.ones((4, 4, 4)), spacing=spacing)
