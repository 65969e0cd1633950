"""One call of the slice kernel on a spectrum's arrays: what every extractor passes alike.

Three extractors interpolate slices with :func:`fvr_numba.kernels.slice._extract`: rendering's
plain, shaded and depth-cued views, :mod:`fvr_numba.channel_render`'s pairs of channel arrays and
:mod:`fvr_numba.voxel_model`'s blocks past the Nyquist box.  What comes from the spectrum (its
filter's tables and width, storage, padded grid, row stride, the marks' threshold and the small
filter's weight) and when the adaptive marks are used are taken here, once for all three.
"""

from __future__ import annotations

import numpy as np

from . import filters
from ._jit import parallel_section
from .kernels import slice as KS


def marks_used(spec, adaptive: bool) -> bool:
    """Whether a view of ``spec`` takes the adaptive filter's marks: asked for, computed, and more
    than :data:`fvr_numba.filters.MIN_MARKED_FRACTION` of the spectrum marked (the nearest-voxel
    test costs about a tenth of a large-filter sample: with fewer marks it costs more than the
    small filter saves; the image is then the large filter's everywhere, which is no less
    accurate).

    Parameters
    ----------
    spec : Spectrum
    adaptive : bool
        The view's ``adaptive`` option.

    Returns
    -------
    bool
    """
    return bool(
        adaptive and spec.adaptive_db is not None and spec.encoding.marked_fraction > filters.MIN_MARKED_FRACTION
    )


def extract(spec, arr, arr2, has2, scale1, scale2, plan, shift, ea, eb, use_marks, unrolled, c0, c1, coef, out):
    """Fill ``out`` (rows, cols, outputs) complex64 with the slices of ``arr`` (and ``arr2`` when
    ``has2``), the spectrum's stored arrays, on the slice grid of ``plan``; returns the kernel's
    counts per band of rows (large-filter samples, small-filter samples, taps).

    Parameters
    ----------
    spec : Spectrum
        Whose filter, storage, grid and encoding the arrays have.
    arr, arr2 : numpy.ndarray
        The stored arrays (``arr2`` any array of their dtype when not ``has2``).
    has2 : bool
    scale1, scale2 : float
        The arrays' decoding scales (in the spectrum's unit ``2^encoding.exponent``).
    plan : ViewPlan
        Its ``gu``, ``gw`` and ``vgrid``.
    shift : (3,) array
        The slice's offset in grid cells (:class:`fvr_numba.planning.Term`).
    ea, eb : numpy.ndarray
        Column and row phases.
    use_marks : bool
        From :func:`marks_used` (False for arrays without marks).
    unrolled : bool
    c0, c1 : float
        The linear depth cue's coefficients.
    coef : tuple
        (amb, cgrad, lu, lw, l0, vl): the outputs' coefficients (see ``_extract``).
    out : numpy.ndarray

    Returns
    -------
    numpy.ndarray
    """
    flt = spec.filter
    tab, dtab = filters.tables(flt)
    amb, cgrad, lu, lw, l0, vl = coef
    with parallel_section():
        return KS._extract(
            arr,
            arr2,
            spec.storage == "float16",
            has2,
            scale1,
            scale2,
            np.asarray(spec.padded, dtype=np.int64),
            spec.row_stride,
            plan.gu,
            plan.gw,
            shift,
            ea,
            eb,
            tab,
            dtab,
            float(filters.TABLE_RES),
            flt.width,
            use_marks,
            float(spec.encoding.threshold_stored),
            np.float32(spec.encoding.small_weight),
            unrolled,
            c0,
            c1,
            plan.vgrid,
            amb,
            cgrad,
            lu,
            lw,
            l0,
            vl,
            out,
        )
