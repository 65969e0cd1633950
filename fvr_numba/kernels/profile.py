"""Kernel of the aliasing predictor (:mod:`fvr_numba.aliasing`): per-index sums along each axis.

Private ``@njit`` (options from :mod:`fvr_numba._jit`); called through
:meth:`fvr_numba.aliasing.AxisProfiles.add`.
"""

from __future__ import annotations

import numpy as np

from .._jit import JIT, JIT_SUMS, njit, parallel_for, readonly


@njit(**JIT_SUMS)
def _row_sums(row, shift, px1, px2):
    """(sum v, sum v^2) of one row (v = float64(row) - shift), each v and v^2 also added to
    px1 / px2 (the x profile); any order (a prediction), so it vectorises."""
    s1 = 0.0
    s2 = 0.0
    for i in range(row.shape[0]):
        v = np.float64(row[i]) - shift
        s1 += v
        s2 += v * v
        px1[i] += v
        px2[i] += v * v
    return s1, s2


def _axis_sums(a, l0, z0, shift, sz, sy, sx):
    """Add the sums of v and v^2 (v = float64(a) - shift) of planes l0 .. l0 + m of ``a`` (global
    planes z0 ..; m = what fits both) per index along each axis: sz[z, :], sy[y, :], sx[x, :]
    (float64, columns sum v and sum v^2).  Parallel over planes (:func:`_axis_planes`), the y and
    x sums reduced after, plane by plane."""
    ny, nx = a.shape[1], a.shape[2]
    m = min(a.shape[0] - l0, sz.shape[0] - z0)
    py = np.zeros((m, ny, 2))
    px1 = np.zeros((m, nx))
    px2 = np.zeros((m, nx))
    parallel_for(_axis_planes, m, readonly(a), l0, z0, shift, sz, py, px1, px2)
    # plane by plane in numpy: the same float64 additions in the same order as a loop, and
    # nothing to compile (a jitted loop cost 0.27 s of the first prepare's compilation)
    for q in range(m):
        sy += py[q]
        sx[:, 0] += px1[q]
        sx[:, 1] += px2[q]


@njit(**JIT)
def _axis_planes(q0, q1, a, l0, z0, shift, sz, py, px1, px2):
    """Planes q0 .. q1 of :func:`_axis_sums`: the z sums, and per plane the y and x sums."""
    ny = a.shape[1]
    for q in range(q0, q1):
        t1 = 0.0
        t2 = 0.0
        for j in range(ny):
            s1, s2 = _row_sums(a[l0 + q, j], shift, px1[q], px2[q])
            py[q, j, 0] = s1
            py[q, j, 1] = s2
            t1 += s1
            t2 += s2
        sz[z0 + q, 0] += t1
        sz[z0 + q, 1] += t2
