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


def _offsets_sinc(n: int, sp: float, p: float, M: int) -> tuple[np.ndarray, np.ndarray]:
    """(pixel - voxel offsets in voxels, their sinc), (M, n)."""
    x = ((np.arange(M) - (M - 1) / 2.0) * p) / sp  # pixel centres in voxels
    c = np.arange(n) - (n - 1) / 2.0
    y = x[:, None] - c[None, :]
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


def axis_tail_db(proj: Projections, spacing, tail: float, memo: dict | None = None) -> float:
    """The error of the periodised band-limited tails on the three axis views at the default
    size, computed (dB, the worst of the views and of both pixel parities; -inf for a zero
    volume).

    The renderer's image of an axis view (roll 0 or 90 degrees: the footprint's edges along the
    band limit's, where they ring most) is, but for its filter, the band-limited interpolation
    of the axis projection on an FFT grid of L pixels (period L, zero outside the grid); the exact
    band-limited projection rings beyond the footprint wherever its spectrum does not vanish at
    the band edge (content cut by the faces, sharp detail), with tails that never end.  Here both
    are evaluated on the image's pixels from the projections prepare gathers (separable: two
    small matrix products per view, or beyond ``_IMAGE_PIXELS`` the difference's energy from the
    kernels' Gram matrices), for the grid ``tail`` gives, at most ``_MAX_PIXELS`` pixels a side.
    ``memo``: a dict the caller keeps between tails of one volume (small axes' kernels are then
    computed once; the figures are the same)."""
    sp = [float(s) for s in spacing]
    shape = proj.shape
    d = default_pixels(shape, sp)
    # a default view over _MAX_PIXELS is predicted as one that fits it (a larger pixel), as the
    # service's default views are: the grid stays about the image, whatever the spacing's ratio
    p = min(sp) * max(1.0, d / _MAX_PIXELS)
    M0 = int(math.ceil(min(d, _MAX_PIXELS)))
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
