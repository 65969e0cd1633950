"""Pointwise maps of a volume's values into channels, fused (:mod:`fvr_numba.channels`).

The materials channels of a slab (DeepDRR's HU -> density fit and the thresholded material
fractions) in one pass over its voxels, with the float32 operations of the numpy reference
functions :func:`fvr_numba.channels.density` and :func:`~fvr_numba.channels.material_fractions`
in their order (bit-identical: no fused multiply-add, numpy's NaN rules for minimum, maximum and
clip).  numpy formed ~12 float32 temporaries per voxel for the same values: 0.9 s of a 3.2 s
materials prepare of 256^3 on one thread.
"""

from __future__ import annotations

from .._jit import JIT, njit, parallel_for, readonly


@njit(**JIT)
def _min(a, b):  # numpy.minimum: a NaN in a is kept (and one in b, by the comparison failing)
    return a if (a <= b or a != a) else b


@njit(**JIT)
def _max(a, b):
    return a if (a >= b or a != a) else b


def materials(h, k, rho, air, bone):
    """Fill ``rho``, ``air`` and ``bone`` (flat float32, the length of ``h``) with the density and
    the partial densities of air and bone of the CT numbers ``h`` (flat float32).

    Parameters
    ----------
    h : numpy.ndarray
        float32, flat, contiguous.
    k : numpy.ndarray
        float32 constants (:func:`fvr_numba.channels.material_constants`): the density fit's
        slopes and intercepts below and above 0 HU, the air/soft threshold plus half the
        transition, the soft/bone threshold, half the transition and its inverse width.
    rho, air, bone : numpy.ndarray
        float32 outputs, flat, of ``h``'s length.
    """
    parallel_for(_materials_part, h.shape[0], readonly(h), readonly(k), rho, air, bone)


@njit(**JIT)
def _materials_part(lo_, hi_, h, k, rho, air, bone):
    a_lo, b_lo, a_hi, b_hi = k[0], k[1], k[2], k[3]
    c_air, s_bone, half, w = k[4], k[5], k[6], k[7]
    one = k[8]
    zero = k[9]
    for i in range(lo_, hi_):
        x = h[i]
        r = _max(_min(x * a_lo + b_lo, x * a_hi + b_hi), zero)
        fa = _min(_max((c_air - x) * w, zero), one)
        fb = _min(_max(((x - s_bone) + half) * w, zero), one)
        rho[i] = r
        air[i] = r * fa
        bone[i] = r * fb
