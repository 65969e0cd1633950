"""One call of the slice kernel on a spectrum's arrays: what every extractor passes alike.

Two extractors interpolate slices with :func:`fvr_numba.kernels.slice._extract`: rendering's
plain, shaded and depth-cued views and :mod:`fvr_numba.voxel_model`'s blocks past the Nyquist
box; :mod:`fvr_numba.channel_render` interpolates any number of stored arrays in one traversal
with :func:`extract_arrays`.  What comes from the spectrum (its filter's tables and width,
storage, padded grid, row stride, the marks' threshold and the small filter's weight) and when
the adaptive marks are used are taken here, once for all of them.
"""

from __future__ import annotations

import numpy as np

from . import filters
from ._jit import parallel_section
from .kernels import slice as KS
from .kernels import slice_arrays as KA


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


def extract_arrays(spec, arrays, scales, marked, coef, plan, shift, ea, eb, unrolled, c0, c1, add, out):
    """Fill (or, with ``add``, add to) ``out`` (rows, cols, outputs) complex64 the outputs
    ``sum_k coef[:, k] * slice_k`` of the spectrum's stored ``arrays`` (D and stored channels),
    all in one traversal of the slice grid of ``plan``; returns the kernel's counts per band of
    rows (large-filter samples, small-filter samples, taps; a sample counted once per array).

    Parameters
    ----------
    spec : Spectrum
        Whose filter, storage, grid and encoding the arrays have.
    arrays : sequence of numpy.ndarray
        The stored arrays (one dtype and length), at least one.
    scales : sequence of float
        Their decoding scales (in the spectrum's unit ``2^encoding.exponent``).
    marked : sequence of bool
        Whether each array's adaptive marks are used (:func:`marks_used` for ``data``, False
        for arrays without marks).
    coef : (outputs, len(arrays)) array
        The outputs' coefficients.
    plan : ViewPlan
    shift : (3,) array
    ea, eb : numpy.ndarray
    unrolled : bool
    c0, c1 : float
        The linear depth cue's coefficients.
    add : bool
        Add to ``out`` instead of overwriting it.
    out : numpy.ndarray

    Returns
    -------
    numpy.ndarray

    Raises
    ------
    ValueError
        No array, arrays of different dtypes or lengths, or coefficients of another shape.
    """
    arrays = list(arrays)
    if (
        not arrays
        or len({(a.dtype, a.shape) for a in arrays}) != 1
        or not all(a.ndim == 1 and a.flags.c_contiguous for a in arrays)
    ):
        raise ValueError("arrays: give one or more flat stored arrays of one dtype and length")
    cs = np.ascontiguousarray(np.asarray(coef, np.float64) * np.asarray(scales, np.float64)[None, :])
    if cs.shape != (out.shape[2], len(arrays)) or len(marked) != len(arrays):
        raise ValueError(f"coef: shape {cs.shape} is not (outputs {out.shape[2]}, arrays {len(arrays)})")
    flt = spec.filter
    tab, dtab = filters.tables(flt)
    addrs = np.array([a.ctypes.data for a in arrays], dtype=np.int64)
    thr = float(spec.encoding.threshold_stored)
    with parallel_section():
        counts = KA._extract_arrays(
            arrays[0],
            addrs,
            np.array(marked, dtype=np.bool_),
            cs,
            spec.storage == "float16",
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
            np.full(len(arrays), thr),
            np.float32(spec.encoding.small_weight),
            unrolled,
            c0,
            c1,
            plan.vgrid,
            add,
            out,
        )
    return counts
