"""The gridding filter's aliasing error, predicted before ``prepare`` fixes the filter.

The volume f - b is premultiplied by 1 / h (h the large filter's separable spatial response,
:func:`fvr_numba.filters.phi_hat`) and transformed on the padded grid (N per axis); slice
interpolation multiplies the periodised result by h again, so content at q (per axis, FFT
coordinates) reappears at q + m N weighted h(q + m N) / h(q): ghosts, strongest for content at the
box's faces and worst in its corners (three axes at once).  To first order their energy is

    sum over axes a and indices q of E_a(q) rho_a(q)^2,

E_a(q) the energy of (f - b) in plane q of axis a (its marginal profile), rho_a^2 the replica
weights (:func:`fvr_numba.filters.replica_weights`).  The predicted image error is

    C * sqrt(that / ||f - b||^2),

calibrated on corner, smooth and CT phantoms and the eight real volumes of ``../shared/data``
(bench/RESULTS.md, "Each preset keeps its bound on every input"; ``python -m
bench.filter_choice``): with C = 1.3 the prediction is within -0.7 ... +0.9 dB of the measured
worst-view error wherever the aliasing dominates it (content at the corners), and up to 4.4 dB
pessimistic on the real volumes (whose error has other parts too).  ``MARGIN_DB`` (1 dB) catches
the small corner phantoms that measure up to 0.7 dB above their prediction, and keeps every
real volume at full resolution (the nearest: bonsai, -26.05 dB at fast) from upgrading.  The
profiles cost one streamed pass over the input (sum v and sum v^2 per index along each axis, so
the background b may be fixed after it), merged with ``prepare``'s pass 0 where that runs.

The second error predicted here is that of the periodised band-limited tails
(:func:`axis_tail_db`): the exact band-limited projection of content cut by the box's faces rings
beyond the footprint without end, and the renderer's FFT grid wraps it; ``prepare`` computes that
error for the axis views from the volume's three projections and widens the spectrum's FFT tail
(``spec.encoding.tail``) where it would break the bound.
"""

from __future__ import annotations

import math

import numpy as np

from . import filters
from ._jit import parallel_section
from .kernels import profile as K

#: The predictor's constant (see the module docstring).
C = 1.3
#: ``prepare`` upgrades the filter where the prediction exceeds the preset's bound minus this.
MARGIN_DB = 1.0


class AxisProfiles:
    """Running sums of v and v^2 (v = f - shift) per index along each axis of a volume of
    ``shape`` (z, y, x), added slab by slab (:meth:`add`)."""

    def __init__(self, shape, shift: float | None = None):
        self.shape = tuple(int(n) for n in shape)
        self.shift = shift
        self.sums = [np.zeros((n, 2)) for n in self.shape]

    def add(self, a: np.ndarray, z0: int, l0: int = 0, planes: int | None = None) -> None:
        """Add planes ``l0 .. l0 + planes`` of the slab ``a`` (global planes ``z0 ..``); the first
        call fixes ``shift`` to the slab's first value when it was not given (for precision: the
        sums are taken about a value near the background)."""
        if self.shift is None:
            self.shift = float(a[l0, 0, 0])
        m = a.shape[0] - l0 if planes is None else planes
        sz = self.sums[0][: z0 + m]
        with parallel_section():
            K._axis_sums(a, int(l0), int(z0), float(self.shift), sz, self.sums[1], self.sums[2])

    def energies(self, background: float = 0.0) -> list:
        """Per axis: the energy of f - ``background`` in each plane (sum of (f - b)^2)."""
        d = float(background) - (self.shift or 0.0)
        out = []
        total = math.prod(self.shape)
        for n, s in zip(self.shape, self.sums):
            cnt = total / n
            out.append(np.maximum(s[:, 1] - 2.0 * d * s[:, 0] + d * d * cnt, 0.0))
        return out


def bare_ratio(energies, shape, padded, f: filters.Filter) -> float:
    """sqrt(sum_a sum_q E_a(q) rho_a(q)^2 / ||f - b||^2) (0 for a zero volume)."""
    total = float(np.mean([e.sum() for e in energies]))
    if not total > 0.0:
        return 0.0
    ghost = 0.0
    for e, n, N in zip(energies, shape, padded):
        ghost += float(np.dot(e, filters.replica_weights(int(n), int(N), f)))
    return math.sqrt(max(ghost, 0.0) / total)


def predict_db(energies, shape, padded, f: filters.Filter) -> float:
    """The predicted worst-view error of the filter f (dB, ``20 log10``; -inf for a zero volume)."""
    r = C * bare_ratio(energies, shape, padded, f)
    return 20.0 * math.log10(r) if r > 0 else -math.inf


# ----------------------------------------------------------------------------- periodised tails
#: What views near the axes, or rolled, add to the axis views' computed tail error (dB): up to
#: 2.6 dB measured (worst of 76 and 37 seeded views against the exact reference, content at
#: faces and corners; tests/test_worst_views.py, python -m bench.worst_views).
OBLIQUE_DB = 3.0
#: Pixels the renderer's FFT grid adds beyond the projected extent (rendering._TAIL_MARGIN).
_MARGIN_PX = 8


class Projections:
    """The three axis projections of a volume (f - shift summed along z, y and x), added slab
    by slab (:meth:`add`): what :func:`axis_tail_db` reads.  ``slab_dtype``: the type a slab's
    sums are taken in before they are added to the float64 projections (float32 for the
    stored channels of a channel spectrum: a third of the time, sums of at most a slab's planes
    or a row; D's stay float64)."""

    def __init__(self, shape, shift: float = 0.0, slab_dtype=np.float64):
        nz, ny, nx = (int(n) for n in shape)
        self.shape = (nz, ny, nx)
        self.shift = float(shift)
        self.slab_dtype = np.dtype(slab_dtype)
        self.p = [np.zeros((ny, nx)), np.zeros((nz, nx)), np.zeros((nz, ny))]

    def add(self, a: np.ndarray, z0: int, l0: int = 0, planes: int | None = None) -> None:
        """Planes ``l0 .. l0 + planes`` of the slab ``a`` (global planes ``z0 ..``)."""
        m = a.shape[0] - l0 if planes is None else planes
        v = a[l0 : l0 + m]
        ny, nx = self.shape[1:]
        dt = self.slab_dtype
        self.p[0] += v.sum(axis=0, dtype=dt) - m * self.shift
        self.p[1][z0 : z0 + m] += v.sum(axis=1, dtype=dt) - ny * self.shift
        self.p[2][z0 : z0 + m] += v.sum(axis=2, dtype=dt) - nx * self.shift

    @classmethod
    def of(cls, vol, shift: float = 0.0) -> Projections:
        """The projections of a whole (z, y, x) array."""
        out = cls(np.shape(vol), shift)
        out.add(np.asarray(vol, np.float64), 0)
        return out


def default_pixels(shape, spacing) -> float:
    """The default image size in pixels (the volume's diagonal over the smallest spacing)."""
    p = min(spacing)
    return math.sqrt(sum((n * s / p) ** 2 for n, s in zip(shape, spacing)))


def _grid(M: int, ext: float, tail: float, odd: bool) -> tuple[int, int]:
    """The renderer's inverse-FFT length and first pixel along one image axis (the rule of
    ``rendering._window`` for a centred view)."""
    from .prep_plan import smooth_len

    need = math.ceil(ext + tail * max(M, ext)) + _MARGIN_PX
    L = smooth_len(need, odd=odd)
    if L >= M:
        return smooth_len(max(M, need), odd=odd), 0
    return L, int(round((M - 1) / 2.0 - (L - 1) / 2.0))


def _offsets(n: int, sp: float, p: float, M: int) -> np.ndarray:
    """The pixel - voxel offsets in voxels, (M, n)."""
    x = ((np.arange(M) - (M - 1) / 2.0) * p) / sp  # pixel centres in voxels
    c = np.arange(n) - (n - 1) / 2.0
    return x[:, None] - c[None, :]


def _offsets_sinc(n: int, sp: float, p: float, M: int) -> tuple[np.ndarray, np.ndarray]:
    """(pixel - voxel offsets in voxels, their sinc), (M, n)."""
    y = _offsets(n, sp, p, M)
    return y, np.sinc(y)


#: :func:`axis_tail_db` keeps an axis's offsets and sinc for the next tail asked about (in the
#: caller's ``memo``) up to this many elements (2 MB per matrix): the small volumes, whose
#: prepare is short enough for it to matter (the demo's tail prediction: 0.23 s).
_MEMO_ELEMS = 1 << 18


def _kernels(
    n: int, sp: float, p: float, M: int, L: int, o: int, memo=None, grids=None
) -> tuple[np.ndarray, np.ndarray]:
    """(exact, periodic) band-limited interpolation matrices (M, n) from the n voxel centres of an
    axis (spacing ``sp``) to the M image pixels (size ``p``): sinc, and the renderer's kernel on
    an L-pixel grid starting at pixel o (period L p, zero outside the grid).  ``memo``: a dict
    keeping the offsets and sinc of small axes between calls; ``grids``: a dict keeping the
    periodic kernels by grid (the callers do not write into the matrices)."""
    key = (n, sp, p, M)
    if memo is not None and key in memo:
        y, exact = memo[key]
    else:
        y, exact = _offsets_sinc(n, sp, p, M)
        if memo is not None and M * n <= _MEMO_ELEMS:
            memo[key] = (y, exact)
    gkey = (n, sp, p, M, L, o)
    if grids is not None and gkey in grids:
        return exact, grids[gkey]
    per = _periodic(y, L * p / sp, M, L, o)
    if grids is not None and M * n <= _MEMO_ELEMS:
        grids[gkey] = per
    return exact, per


def _periodic(y: np.ndarray, T: float, M: int, L: int, o: int) -> np.ndarray:
    """The renderer's kernel at the offsets ``y`` (voxels) for a grid of period ``T`` voxels
    (L pixels starting at pixel o; zero outside it), (M, n)."""
    A = int(math.ceil(T / 2.0)) - 1
    # sum over |a| <= A of cos(2 pi a y / T) / T, the Dirichlet kernel (2A + 1 where y / T is whole)
    u = np.pi * y / T
    sn = np.sin(u)
    whole = np.abs(sn) < 1e-12
    per = np.where(whole, 2.0 * A + 1.0, np.sin((2 * A + 1) * u) / np.where(whole, 1.0, sn)) / T
    inside = (np.arange(M) >= o) & (np.arange(M) < o + L)
    per[~inside] = 0.0
    return per


#: The largest image side :func:`axis_tail_db` forms as images (float32, a few (M, M) arrays);
#: beyond it the difference's energy comes from Gram matrices: a 16^3 upload with spacing
#: 0.00277, 1, 1 (an 8169-pixel default view) took 44 s and 1.9 GB as images, 1.3 s and 0.19 GB so.
_IMAGE_PIXELS = 2048

#: The largest image side the tail prediction is made for (render's largest ``size``); a
#: larger default view is predicted at the pixel size that fits it in this many pixels.
_MAX_PIXELS = 8192


def _image_energy(P, ey, py, ex, px) -> tuple[float, float]:
    """(||py P px^T - ey P ex^T||^2, ||ey P ex^T||^2) from the (M, M) images, in float32."""
    P32 = np.asarray(P, np.float32)
    ey, py, ex, px = (k.astype(np.float32) for k in (ey, py, ex, px))
    exact = (ey @ P32 @ ex.T).astype(np.float64)
    err = (py @ P32 @ px.T).astype(np.float64) - exact
    return float(np.sum(err * err)), float(np.sum(exact * exact))


def _difference_energy(P, ey, py, ex, px) -> tuple[float, float]:
    """:func:`_image_energy` without forming the (M, M) images: by the Gram matrices of the
    (M, n) kernels, O(M n^2 + n^3) time and O(M n + n^2) memory, in float64 (the difference
    keeps ~1e-15 of the image's energy)."""
    P = np.asarray(P, np.float64)

    def t(gy, gx):  # tr(P^T gy P gx) = <gy P, P gx^T>
        return float(np.sum((gy @ P) * (P @ gx.T)))

    pp = t(py.T @ py, px.T @ px)
    pe = t(py.T @ ey, ex.T @ px)
    ee = t(ey.T @ ey, ex.T @ ex)
    return max(0.0, pp - 2.0 * pe + ee), ee


def axis_tail_db(proj: Projections, spacing, tail: float, memo: dict | None = None, zoom: float = 1.0) -> float:
    """The error of the periodised band-limited tails on the three axis views at the default
    size, computed (dB, the worst of the views and of both pixel parities; -inf for a zero
    volume); ``zoom``: the views' pixel over the smallest spacing (1: render's default pixel;
    0.5: magnified twice), each at the default size for that pixel (the volume's diagonal).

    The renderer's image of an axis view (roll 0 or 90 degrees: the footprint's edges along the
    band limit's, where they ring most) is, but for its filter, the band-limited interpolation
    of the axis projection on an FFT grid of L pixels (period L, zero outside the grid); the exact
    band-limited projection rings beyond the footprint wherever its spectrum does not vanish at
    the band edge (content cut by the faces, sharp detail), with tails that never end.  Here both
    are evaluated on the image's pixels from the projections prepare gathers (separable: two
    small matrix products per view, or beyond ``_IMAGE_PIXELS`` the difference's energy from the
    kernels' Gram matrices), for the grid ``tail`` gives, at most ``_MAX_PIXELS`` pixels a side.
    ``memo``: a dict the caller keeps between tails of one volume (small axes' kernels are then
    computed once; the figures are the same).

    Below the voxel (``zoom`` < 1) the band limit's edge lies inside the image's band and the
    sinc's tails are sampled off its zeros on every pixel: the error grows to what the
    continuous tails hold (:func:`zoomed_tail_db`)."""
    sp = [float(s) for s in spacing]
    shape = proj.shape
    d0, z = default_pixels(shape, sp), float(zoom)
    # a default view over _MAX_PIXELS is predicted as one that fits it (a larger pixel), as the
    # service's default views are: the grid stays about the image, whatever the spacing's ratio
    p = min(sp) * max(z, d0 / _MAX_PIXELS)
    M0 = int(math.ceil(min(d0 / z, _MAX_PIXELS)))
    worst = 0.0
    # the projections along z, y and x, each with either of its axes along the image's rows
    # (rolled by 90 degrees; the grid's lengths are odd along rows) and both pixel parities
    views = []
    grids = {}  # an axis is the rows of two of the six views and the columns of two: its grids recur
    for P, (a0, a1) in zip(proj.p, ((1, 2), (0, 2), (0, 1))):
        views += [(P, a0, a1), (P.T, a1, a0)]
    for P, rw, cl in views:
        if not float(np.sum(P * P)) > 0.0:
            continue
        for M in (M0, M0 + 1):  # both parities of the image against the volume
            Ly, oy = _grid(M, shape[rw] * sp[rw] / p, tail, True)
            Lx, ox = _grid(M, shape[cl] * sp[cl] / p, tail, False)
            ky = _kernels(shape[rw], sp[rw], p, M, Ly, oy, memo, grids)
            kx = _kernels(shape[cl], sp[cl], p, M, Lx, ox, memo, grids)
            e2, den = (_image_energy if M <= _IMAGE_PIXELS else _difference_energy)(P, *ky, *kx)
            if den > 0.0:
                worst = max(worst, e2 / den)
    return 10.0 * math.log10(worst) if worst > 0 else -math.inf


# ----------------------------------------------------------------------------- combinations
#: :func:`tail_grams` forms the images (two float64 stacks of S images a view) up to this many
#: image elements (S M^2, 32 MB a stack); beyond it the Gram matrices of the kernels.
_GRAM_IMAGE_ELEMS = 1 << 22


def _view_list(proj: Projections) -> list:
    """The six axis views of :func:`axis_tail_db`: (projection index, transposed, row axis, column axis)."""
    out = []
    for k, (a0, a1) in enumerate(((1, 2), (0, 2), (0, 1))):
        out += [(k, False, a0, a1), (k, True, a1, a0)]
    return out


def tail_grams(projs, spacing, tails) -> tuple[np.ndarray, np.ndarray]:
    """The Gram matrices of the axis views' exact images and tail errors over S arrays (the
    stored arrays of a channel spectrum: D and the stored channels), so that the prediction of
    :func:`axis_tail_db` for any combination sum_i c_i a_i is a ratio of quadratic forms in c
    (:func:`fvr_numba.channels.combination_db`): the projection is linear, the combination's
    projections are sum_i c_i P_i, and so are its exact image X and its error E on every view.

    Parameters
    ----------
    projs : sequence of Projections
        The S arrays' axis projections, of one shape.
    spacing : sequence of 3 floats
    tails : sequence of floats
        The FFT tails to compute the errors for.

    Returns
    -------
    GX : numpy.ndarray
        (V, S, S) float64, <X P_i, X P_j> on each of the V = 12 views of :func:`axis_tail_db`
        (six axis views, both pixel parities, in its order).
    GE : numpy.ndarray
        (T, V, S, S) float64, <E_t P_i, E_t P_j> for each tail t.
    """
    sp = [float(s) for s in spacing]
    shape = projs[0].shape
    S = len(projs)
    d = default_pixels(shape, sp)
    p = min(sp) * max(1.0, d / _MAX_PIXELS)
    M0 = int(math.ceil(min(d, _MAX_PIXELS)))
    views = [(v, M) for v in _view_list(projs[0]) for M in (M0, M0 + 1)]
    GX = np.zeros((len(views), S, S))
    GE = np.zeros((len(tails), len(views), S, S))
    for vi, ((k, tr, rw, cl), M) in enumerate(views):
        P = np.stack([(q.p[k].T if tr else q.p[k]) for q in projs])
        nr, nc = shape[rw], shape[cl]
        ey = _offsets_sinc(nr, sp[rw], p, M)
        ex = _offsets_sinc(nc, sp[cl], p, M)
        per = []
        for t in tails:
            Ly, oy = _grid(M, nr * sp[rw] / p, t, True)
            Lx, ox = _grid(M, nc * sp[cl] / p, t, False)
            per.append((_periodic(ey[0], Ly * p / sp[rw], M, Ly, oy), _periodic(ex[0], Lx * p / sp[cl], M, Lx, ox)))
        if M <= _IMAGE_PIXELS and S * M * M <= _GRAM_IMAGE_ELEMS:
            GX[vi], ge = _grams_images(P, ey[1], ex[1], per)
        else:
            GX[vi], ge = _grams_kernels(P, ey[1], ex[1], per)
        for ti in range(len(tails)):
            GE[ti, vi] = ge[ti]
    return GX, GE


def _grams_images(P, ey, ex, per) -> tuple[np.ndarray, list]:
    """:func:`tail_grams` of one view from the (S, M, M) images (float32 products, float64 sums,
    as :func:`_image_energy`)."""
    S = P.shape[0]
    P32 = P.astype(np.float32)
    ey32, ex32 = ey.astype(np.float32), ex.astype(np.float32)
    X = np.matmul(np.matmul(ey32, P32), ex32.T).astype(np.float64).reshape(S, -1)
    gx = X @ X.T
    out = []
    for py, px in per:
        E = np.matmul(np.matmul(py.astype(np.float32), P32), px.astype(np.float32).T).astype(np.float64)
        E = E.reshape(S, -1)
        E -= X
        out.append(E @ E.T)
        del E
    return gx, out


def _grams_kernels(P, ey, ex, per) -> tuple[np.ndarray, list]:
    """:func:`tail_grams` of one view from the kernels' Gram matrices (float64, as
    :func:`_difference_energy`): <A P_i B^T, C P_j D^T> = sum(P_i (A^T C) P_j (D^T B))."""
    S = P.shape[0]
    flat = P.reshape(S, -1)

    def form(gy, gx):  # sum_ab P_i[a, b] (gy P_j gx)[a, b] for all i, j
        Q = np.matmul(np.matmul(gy, P), gx).reshape(S, -1)
        return flat @ Q.T

    gyy, gxx = ey.T @ ey, ex.T @ ex
    gx = form(gyy, gxx)
    out = []
    for py, px in per:
        pe_y, ep_x = py.T @ ey, ex.T @ px
        g = form(py.T @ py, px.T @ px) - form(pe_y, ep_x) - form(pe_y.T, ep_x.T) + gx
        out.append(0.5 * (g + g.T))
    return 0.5 * (gx + gx.T), out


# ----------------------------------------------------------------------------- the worst view
#: What the worst of many views adds to the period's phase envelope at the default pixel
#: (:func:`tail_db`), by the FFT tail: (largest tail, dB), the first entry at or above the tail.
#: Measured, the worst of 76 views (60 random) against a 24x reference on 34 volumes (27 with
#: content 1.5-4 voxels inside the faces, edges and corners, odd / even / non-cubic; the 7 real ones
#: block-averaged), float32, tails 0.5 to 8: the worst view above the envelope by at most 2.5 dB at
#: tails <= 1, 2.8 at 2, 8.1 at 4 and 9.9 at 8 (8.6 where the axis views' term did not cover it);
#: each rounded up to 0.5 dB, prepare's own margin (1 dB) on top, as for the float16 constant.  A
#: block in the corner, whose envelope vanishes, is the axis views' (OBLIQUE_DB).
#: bench/RESULTS.md "The worst view against the period's phase envelope".
ENVELOPE_DB = ((1.0, 2.5), (2.0, 3.0), (4.0, 8.5), (math.inf, 10.0))


def envelope_margin_db(tail: float) -> float:
    """:data:`ENVELOPE_DB`'s margin for an FFT tail."""
    return next(m for t, m in ENVELOPE_DB if tail <= t)


def tail_db(proj: Projections, spacing, tail: float, memo: dict | None = None) -> float:
    """The predicted worst-view error of the periodised band-limited tails at the default pixel
    (dB; prepare's ``tail_predicted_db``): the larger of the axis views' computed error
    (:func:`axis_tail_db`) plus :data:`OBLIQUE_DB`, and the period's phase envelope
    (:func:`zoomed_tail_db` at zoom 1) plus :func:`envelope_margin_db`.

    An axis view's grid is a whole number of voxels (odd along the rows), the phase at which its
    wrapped tails nearly cancel (to O(y / T^2) in the period T); an oblique view's projected
    voxels sit at every phase of the period, so its error falls only as the envelope's ~1 / T:
    the axis views alone predicted -67.5 dB for a view measured at -59.9 (content at the corners
    of a 17x26x21 box, tail 4).  ``memo``: a dict the caller keeps between tails of one volume.

    Returns
    -------
    float
        dB; -inf for a zero volume.
    """
    memo = {} if memo is None else memo
    axis = axis_tail_db(proj, spacing, tail, memo.setdefault("axis", {})) + OBLIQUE_DB
    return max(axis, envelope_db(proj, spacing, tail, memo))


def envelope_db(proj: Projections, spacing, tail: float, memo: dict | None = None) -> float:
    """:func:`tail_db`'s envelope term: :func:`zoomed_tail_db` at zoom 1 plus its margin (dB)."""
    memo = {} if memo is None else memo
    env = zoomed_tail_db(proj, spacing, tail, 1.0, memo.setdefault("envelope", {}))
    return env + envelope_margin_db(tail)


# ----------------------------------------------------------------------------- zoomed views
#: The zooms (a view's pixel over the smallest spacing) of the table of zoomed views' tails
#: (:func:`zoom_table`), largest first: a view between two takes the entry at the next smaller
#: pixel, one below the last the table's last entry (zoom 0).  With a tail above 0 the error
#: saturates below the voxel (the image's pixels sample the band-limited error field above its
#: Nyquist rate, so their energy is the field's integral whatever the zoom); with tail 0 it
#: grows as the pixel shrinks.  Views at 1 or more take the spectrum's own tail.
ZOOMS = (0.85, 0.7, 0.5)
#: The FFT tails a zoomed view may take above the spectrum's own: a grid about (1 + tail) times
#: the image per axis; those above :data:`ZOOM_FREE_TAIL` only within :data:`ZOOM_MAX_PERIOD`
#: (:func:`zoom_tail_cap`).  Below the voxel the error falls ~6 dB per doubling of the tail,
#: measured against the period-free oracle (fvr_numba.testing.reference.exact_projection): the
#: block-averaged 64^3 real volumes' worst zoomed views at high, -51.0 to -58.4 dB at tail 4, -56.6
#: to -63.7 at 8, -66.0 to -72.1 at 16 (bench/RESULTS.md, "Zoomed views at high against the oracle
#: without a period").
ZOOM_TAILS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
#: The tail every volume's zoomed views may take whatever its size.
ZOOM_FREE_TAIL = 4.0
#: The longest period (in units of the smallest spacing; the volume's diagonal times 1 + tail)
#: of a zoomed view's grid with a tail above :data:`ZOOM_FREE_TAIL`: tails 16 for a 64^3 volume
#: (a zoomed default view at pixel 0.5: a 3969 x 3780 grid, 180 MB, ~0.4 s; 15 MB at tail 4), 8 for 128^3, 4 for
#: 256^3, whose tail 16 would be a ~2.9 GB view.
ZOOM_MAX_PERIOD = 2048.0
#: What views zoomed below the voxel add to the other predicted errors (the filter's aliasing,
#: float16 rounding) where their tail is below :data:`ZOOM_GHOST_TAIL` (dB): the aliasing ghosts
#: (the volume's replicas, N voxels from its centre) that a grid about the image alone wraps
#: onto the footprint swing with the period's phase below the voxel as the band-limited tails
#: do.  Measured up to 2.2 dB above the default pixel's figure (content 3 voxels inside the
#: faces, sigma 4, at fast with tail 0.25: -24.2 dB at zoom 0.73, -26.5 at the default pixel,
#: -32 to -34 at every zoom with tail 0.5; python -m bench.worst_views --zoomed).
ZOOM_GHOST_DB = 2.5
#: The tail from which a zoomed view's grid no longer wraps the ghosts onto the footprint.
ZOOM_GHOST_TAIL = 0.5
#: How far from an even number of voxels :func:`zoomed_tail_db` puts the grid's period.
_PHASE_EPS = 1e-3


def _db_sum(*dbs) -> float:
    """Errors in dB added as energies (None, -inf: none)."""
    e = sum(10.0 ** (d / 10.0) for d in dbs if d is not None and math.isfinite(d))
    return 10.0 * math.log10(e) if e > 0 else -math.inf


def _zoom_period(M: int, ext: float, tail: float, margin: int = _MARGIN_PX) -> tuple[float, int, int]:
    """(the grid's smallest period in pixels, its length, its first pixel) along one axis of a
    zoomed default view: the renderer's rule (:func:`_grid`) without the rounding up to a fast
    FFT length (which only lengthens the period) where the grid covers the image, and the
    renderer's own window where it does not; ``margin``: the pixels the grid adds (0: its
    limit in voxels as the pixel shrinks)."""
    from .prep_plan import smooth_len

    need = math.ceil(ext + tail * max(M, ext)) + margin
    if smooth_len(need, odd=False) >= M:
        return float(max(M, need)), M, 0
    L, o = _grid(M, ext, tail, False)
    return float(L), L, o


def zoomed_tail_db(
    proj: Projections, spacing, tail: float, zoom: float, memo: dict | None = None, limit: bool = False
) -> float:
    """The worst error of the periodised band-limited tails that an axis view at ``zoom`` < 1
    (its pixel over the smallest spacing; the default size for that pixel) can have, whatever
    the grid's exact length (dB; -inf for a zero volume).

    Below the voxel the error of the renderer's grid of period T (voxels of an axis) against
    the exact projection is a band-limited field whose pixel energy is its integral (the pixels
    sample it above its Nyquist rate), but which swings with T's phase: sum over m != 0 of
    sinc(y + m T) is largest, near the footprint ~ sin(pi y) / T, where T is just off an even
    number of voxels and smallest where it is an odd one (there the image matches the exact one
    to O(y / T^2); at the default pixel T is a whole number of voxels, see :func:`axis_tail_db`).
    So the zoom a view has, through the grid's rounding, moves its error by 20 dB and more
    between neighbouring zooms (measured: -74 dB at 0.85 and -56 at 0.73, tail 2).  This is the
    envelope: per axis, the period put just above and just below the even number of voxels at
    or above the smallest period the renderer's rule gives at this zoom, both sides computed,
    the larger taken; the rows' and the columns' wrapped tails add as energies (their cross
    term vanishes: checked to 0.1 dB on the full 2D error).  Separable: from each axis's
    (n, n) Gram matrices of its exact and error kernels over the image's M pixels, O(M n^2)
    per axis, so 3 views cost three n^2-sized products (M at most ``_MAX_PIXELS``).

    Parameters
    ----------
    proj : Projections
        The volume's axis projections.
    spacing : sequence of 3 floats
        (dz, dy, dx).
    tail : float
        The FFT tail (a fraction of the image, as ``spec.encoding.tail``).
    zoom : float
        The view's pixel over the smallest spacing, in (0, 1]; 1: the default pixel, where the
        axis views' periods are whole numbers of voxels but oblique views see the period at any
        phase (:func:`tail_db`).
    memo : dict, optional
        Kept by the caller between tails of one zoom (the exact kernels' Gram matrices).
    limit : bool
        The limit of smaller pixels instead: the grid's margin of ``_MARGIN_PX`` pixels, a
        length in voxels that shrinks with the pixel, left out (the rest of the period, the
        image and the tail, is the same number of voxels at every zoom below the voxel).

    Returns
    -------
    float
        10 log10 of the worst view's error energy over its exact image's.

    Raises
    ------
    ValueError
        ``zoom`` is not in (0, 1].
    """
    S, G = _envelope_axes(proj.shape, spacing, tail, zoom, memo, limit)
    worst = 0.0
    for P, r, c in zip(proj.p, (1, 0, 0), (2, 2, 1)):  # (ny, nx), (nz, nx), (nz, ny)
        if not float(np.sum(P * P)) > 0.0:
            continue
        wc = P @ S[c] @ P.T  # <A P B^T, C P D^T> = sum((A^T C) * (P (B^T D) P^T))
        wr = P.T @ S[r] @ P
        den = float(np.sum(S[r] * wc))
        if not den > 0.0:
            continue
        rows = max(float(np.sum(gr * wc)) for gr in G[r])
        cols = max(float(np.sum(gc * wr)) for gc in G[c])
        worst = max(worst, max(rows, 0.0) / den + max(cols, 0.0) / den)
    return 10.0 * math.log10(worst) if worst > 0 else -math.inf


def _envelope_axes(shape, spacing, tail: float, zoom: float, memo=None, limit: bool = False) -> tuple[list, list]:
    """:func:`zoomed_tail_db`'s per-axis Gram matrices: the exact kernel's (n, n) and the error
    kernel's at the two periods beside the even number of voxels, for each of the three axes."""
    z = float(zoom)
    if not 0.0 < z <= 1.0:
        raise ValueError(f"zoom must be in (0, 1], got {zoom!r}")
    sp = [float(s) for s in spacing]
    d0 = default_pixels(shape, sp)
    p = min(sp) * max(z, d0 / _MAX_PIXELS)
    M = int(math.ceil(min(d0 / z, _MAX_PIXELS)))
    memo = {} if memo is None else memo
    S, G = [], []
    for a in range(3):
        key = (z, a)
        y = _offsets(shape[a], sp[a], p, M)  # (recomputed: it costs less than it would hold)
        if key not in memo:
            ex32 = np.sinc(y).astype(np.float32)
            memo[key] = (ex32, (ex32.T @ ex32).astype(np.float64))
        ex32, s_exact = memo[key]
        S.append(s_exact)
        period, L, o = _zoom_period(M, shape[a] * sp[a] / p, tail, 0 if limit else _MARGIN_PX)
        T0 = period * p / sp[a]  # voxels of this axis
        k = math.ceil((T0 + 2.0 * _PHASE_EPS) / 2.0)
        g = []
        for T in (2.0 * k + _PHASE_EPS, 2.0 * k - _PHASE_EPS):
            D = _periodic(y, T, M, L, o).astype(np.float32) - ex32
            g.append((D.T @ D).astype(np.float64))
        G.append(g)
    return S, G


def envelope_grams(projs, spacing, tails, memo: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`envelope_db` as :func:`tail_grams` gives :func:`axis_tail_db`: Gram matrices over
    S arrays such that the envelope of a combination sum_i c_i a_i is the worst over 12 views of
    c^T GE c / c^T GX c, its margin (:func:`envelope_margin_db` less :data:`OBLIQUE_DB`, which the
    caller adds to every view) folded into GE.  The views: for each projection, the four pairs of
    the rows' and the columns' period (its (rows + columns) error over its exact energy, the
    quadratic forms <S_r P_i S_c, P_j>, <G_r P_i S_c, P_j> and <S_r P_i G_c, P_j>).  ``memo``: the
    dict :func:`tail_db` was given for the same volume (its exact kernels are reused).

    Returns
    -------
    GX : numpy.ndarray
        (12, S, S) float64.
    GE : numpy.ndarray
        (T, 12, S, S) float64.
    """
    shape = projs[0].shape
    nS = len(projs)
    GX = np.zeros((12, nS, nS))
    GE = np.zeros((len(tails), 12, nS, nS))
    memo = {} if memo is None else memo
    for ti, t in enumerate(tails):
        Sx, G = _envelope_axes(shape, spacing, t, 1.0, memo.setdefault("envelope", {}))
        scale = 10.0 ** ((envelope_margin_db(t) - OBLIQUE_DB) / 10.0)
        for k, (r, c) in enumerate(((1, 2), (0, 2), (0, 1))):
            P = np.stack([q.p[k] for q in projs])  # (S, n_r, n_c)
            flat = P.reshape(nS, -1)

            def form(A, B):  # <A P_i B, P_j> for all i, j (A, B symmetric)
                Q = np.matmul(np.matmul(A, P), B).reshape(nS, -1)
                return 0.5 * (Q @ flat.T + flat @ Q.T)

            den = form(Sx[r], Sx[c])
            rows = [form(g, Sx[c]) for g in G[r]]
            cols = [form(Sx[r], g) for g in G[c]]
            for v, (a, b) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
                GX[4 * k + v] = den
                GE[ti, 4 * k + v] = scale * (rows[a] + cols[b])
    return GX, GE


def zoom_tail_cap(shape, spacing, tail: float = 0.0) -> float:
    """The largest tail :func:`zoom_table` may give a volume's zoomed views: the largest of
    :data:`ZOOM_TAILS` up to :data:`ZOOM_FREE_TAIL`, or above it while (1 + tail) times the
    volume's diagonal (:func:`default_pixels`) is at most :data:`ZOOM_MAX_PERIOD`; never less than
    the spectrum's own ``tail``."""
    d0 = default_pixels(shape, [float(s) for s in spacing])
    ok = [t for t in ZOOM_TAILS if t <= ZOOM_FREE_TAIL or (1.0 + t) * d0 <= ZOOM_MAX_PERIOD]
    return max(float(tail), max(ok))


def zoom_table(proj: Projections, spacing, tail: float, other_db: float, target_db: float) -> tuple[tuple, list]:
    """The FFT tails of zoomed views (a spectrum's ``encoding.zoom_tails``) and their predictions.

    Below the voxel the pixels' energy of the error field is its integral at every zoom, and
    the grid's period is the image's extent (the volume's diagonal) times the tail plus the
    projected extent, the same number of voxels at every zoom, plus a margin of 8 pixels (fewer
    voxels as the pixel shrinks): so the limit of :func:`zoomed_tail_db` without that margin
    (``limit=True``) bounds every zoom below the voxel for a tail above 0 (measured: within
    0.5 dB of a fine sweep of zooms from 0.99 to 0.2, tests/test_zoom_tails.py).  It is computed
    once, at the pixels of the largest zoom of :data:`ZOOMS` (the fewest), for the smallest of
    the spectrum's own ``tail`` and the larger :data:`ZOOM_TAILS` whose predicted error -- that
    limit plus :data:`OBLIQUE_DB`, summed as energies with ``other_db`` (the filter's aliasing,
    float16 rounding; plus :data:`ZOOM_GHOST_DB` for a tail below :data:`ZOOM_GHOST_TAIL`) --
    stays at or below ``target_db``, else the cap (:func:`zoom_tail_cap`).  Tail 0 (a grid
    of the image alone, its error growing as the pixel shrinks) is kept only at the zooms where
    its own prediction there keeps the bound, largest first; the entry below the last zoom
    (zoom 0 in the table) never takes it.  A view at zoom z takes the first entry whose zoom is
    at most z (:func:`fvr_numba.planning.zoom_tail`).

    Parameters
    ----------
    proj : Projections
        The volume's axis projections.
    spacing : sequence of 3 floats
    tail : float
        The spectrum's own FFT tail (its views at the default pixel and larger).
    other_db : float
        The other predicted errors, dB (-inf: none).
    target_db : float
        The preset's bound less prepare's margin.

    Returns
    -------
    pairs : tuple
        ((zoom, tail), ...), zooms decreasing (:data:`ZOOMS`, then 0.0).
    rows : list of dict
        Per entry: ``zoom``, ``tail``, ``tail_predicted_db`` (the tails alone, with
        OBLIQUE_DB), ``predicted_db`` (the sum), ``kept`` (``predicted_db`` <= ``target_db``).
    """

    def row(zoom, t, tp):
        pred = _db_sum(other_db + (ZOOM_GHOST_DB if t < ZOOM_GHOST_TAIL else 0.0), tp)
        fin = math.isfinite
        return {
            "zoom": zoom,
            "tail": t,
            "tail_predicted_db": round(tp, 2) if fin(tp) else None,
            "predicted_db": round(pred, 2) if fin(pred) else None,
            "kept": bool(pred <= target_db),
        }

    cap = zoom_tail_cap(proj.shape, spacing, tail)
    ladder = [t for t in [float(tail)] + [t for t in ZOOM_TAILS if tail < t <= cap] if t > 0.0]
    memo: dict = {}
    for t in ladder:
        lim = row(0.0, t, zoomed_tail_db(proj, spacing, t, ZOOMS[0], memo, limit=True) + OBLIQUE_DB)
        if lim["kept"]:
            break
    rows = []
    for z in ZOOMS:
        if tail <= 0.0 and (not rows or rows[-1]["tail"] == 0.0):  # tail 0 while it keeps the bound
            r = row(z, 0.0, zoomed_tail_db(proj, spacing, 0.0, z) + OBLIQUE_DB)
            if r["kept"]:
                rows.append(r)
                continue
        rows.append(dict(lim, zoom=z))
    rows.append(lim)
    return tuple((r["zoom"], r["tail"]) for r in rows), rows
