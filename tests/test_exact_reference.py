"""The oracle without a period (fvr_numba.testing.reference.exact_projection): the band-limited
projection as the integral over the slice's band polygon, against the DFT references it must
agree with where nothing rings (a centred Gaussian), and as the limit the periodised reference
converges to where content is cut by the faces (issue 23 item 8: zoomed views at `high`)."""

import numpy as np
import pytest

from fvr_numba import View
from fvr_numba.testing import reference as ref
from fvr_numba.testing.worst_views import content_at

pytest.importorskip("finufft")

VIEWS = (View(30, 20, 10), View(0, 0, 0), View(77, -35, 5))


def _gaussian(shape, sigma=2.0):
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2 for n in shape], indexing="ij")
    return np.exp(-(x * x + y * y + z * z) / (2 * sigma * sigma))


@pytest.mark.parametrize(
    "view,size,pixel",
    [(VIEWS[0], (40, 37), 1.0), (VIEWS[1], (50, 55), 0.6), (VIEWS[2], (50, 55), 0.6)],
    ids=("oblique", "axis-zoomed", "oblique-zoomed"),
)
def test_equals_the_dft_reference_where_nothing_rings(view, size, pixel):
    g = _gaussian((19, 24, 21))  # ~1e-5 at the faces, ~1e-13 of its peak spectrum at Nyquist
    e = ref.exact_projection(g, view.matrix, size, pixel_size=pixel)
    r = ref.reference_projection(g, view.matrix, size, pixel_size=pixel, method="direct")
    assert ref.db(e, r) < -140.0


@pytest.mark.parametrize("view,pixel", [(VIEWS[0], 0.6), (VIEWS[1], 1.0)], ids=("oblique-zoomed", "axis"))
def test_the_periodised_reference_converges_to_it(view, pixel):
    """Content cut by the faces: the DFT reference's wrapped tails fall with its grid, towards
    the oracle's image (measured -91 / -86 dB at 4x, -112 / -116 at 24x), and the oracle
    agrees with itself on 1.5x the nodes to ~-250 dB."""
    vol = content_at((17, 26, 21), "faces", d=2, s=1.5, seed=1)
    diag = float(np.sqrt(sum(n * n for n in vol.shape))) / pixel
    size = (int(np.ceil(diag)),) * 2
    e = ref.exact_projection(vol, view.matrix, size, pixel_size=pixel)
    assert ref.db(ref.exact_projection(vol, view.matrix, size, pixel_size=pixel, nodes=1.5), e) < -200.0
    errs = {}
    for grid in (4, 24):
        L = tuple(ref._odd_len(grid * max(m, diag) + 8) for m in size)
        errs[grid] = ref.db(ref.reference_projection(vol, view.matrix, size, pixel_size=pixel, L=L), e)
    assert errs[4] > -105.0  # what a 4x grid's period costs here
    assert errs[24] < min(-105.0, errs[4] - 15.0)


@pytest.mark.parametrize("pixel,center", [(0.7, None), (0.5, (1.3, -0.4)), (1.5, (0.2, 2.0))])
def test_spacing_pan_and_a_pixel_above_the_voxel(pixel, center):
    """Anisotropic spacing, a panned window, and a pixel larger than the smallest spacing (the
    image's Nyquist square cuts the band, the Gaussian's tails with it, and the DFT reference's
    period costs ~-100 dB there), even and odd sizes: the same image as the DFT reference."""
    sp, R = (2.0, 0.7, 1.1), View(30, 20, 10).matrix
    g = _gaussian((11, 24, 14))
    e = ref.exact_projection(g, R, (24, 31), pixel_size=pixel, spacing=sp, center=center)
    r = ref.reference_projection(g, R, (24, 31), pixel_size=pixel, spacing=sp, center=center, method="direct")
    assert ref.db(r, e) < (-95.0 if pixel > min(sp) else -120.0)  # measured -103 / -132, -134
    again = ref.exact_projection(g, R, (24, 31), pixel_size=pixel, spacing=sp, center=center, nodes=1.5)
    assert ref.db(again, e) < -200.0


def test_slice_polygon():
    # an axis view: the box's slice is its face's square, or the image's Nyquist square inside it
    sq = ref.slice_polygon(View(0, 0, 0).matrix, 1.0)
    assert np.allclose(np.abs(sq), 0.5) and len(sq) == 4
    assert np.allclose(np.abs(ref.slice_polygon(View(0, 0, 0).matrix, 2.0)), 0.25)
    # oblique: every vertex inside every bound, each on one; the area as a dense grid counts it
    R, sp = View(30, 20, 10).matrix, (2.0, 0.7, 1.1)
    poly = ref.slice_polygon(R, 0.5, sp)
    lim = 0.5 / np.array([sp[2], sp[1], sp[0]])
    s3 = poly @ R[:, :2].T  # (K, 3) x, y, z
    assert np.all(np.abs(s3) <= lim + 1e-12) and np.all(np.abs(poly) <= 1.0 + 1e-12)
    on = np.isclose(np.abs(s3), lim).any(axis=1) | np.isclose(np.abs(poly), 1.0).any(axis=1)
    assert on.all()
    x = np.linspace(-1, 1, 801)
    su, sv = np.meshgrid(x, x)
    pts = np.stack([su.ravel(), sv.ravel()], 1)
    inside = np.all(np.abs(pts @ R[:, :2].T) <= lim, axis=1)
    area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
    assert area == pytest.approx(inside.mean() * 4.0, rel=0.01)
