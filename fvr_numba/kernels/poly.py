"""The polyenergetic transmission per pixel: I/I0 = sum_E w_E exp(A_E . R), fused (issue 22).

:func:`fvr_numba.polychromatic.transmission` is the public function; :func:`_transmit` runs a
range of pixel blocks (serial, nogil; :func:`fvr_numba._jit.parallel_for` runs the ranges on
threads).  Per block of :data:`BLOCK` pixels the material projections are read once into
float64, then for every energy the exponent (C products) and its exponential are formed and
summed with the weight, in float64, the block's accumulator staying in the L1 cache (numpy's
route wrote the (E, pixels) exponents to memory, read them back for the exp and again for the
weighted sum, in float32).

The exponential is :func:`_exp_neg`, a branch-free form LLVM vectorises over the block's pixels
(a call to libm's ``exp`` would stay scalar): for s <= 0, exp(s) = (exp(t))^(2^SQUARINGS) with
t = max(s, :data:`EXP_FLOOR`) / 2^SQUARINGS in [EXP_FLOOR / 256, 0], exp(t) by its Taylor
polynomial of degree :data:`DEGREE` about the interval's centre (6 multiply-adds and 8
squarings: fewer operations than a wider interval's higher degree).  Its relative error before
the squarings is at most (h^(D+1) / (D+1)!) e^h with h = 40 / 512 the half-width (3.8e-12),
after them 2^8 times that (9.8e-10, :func:`exp_error_bound`), far below float32's 6e-8 of the returned
image (float64 rounding adds ~1e-15 per operation); an exponent below
the floor (a term under e^-40 = 4.2e-18 of the beam) counts as the floor's value, so a pixel's
absolute error is at most 4.2e-18 besides that relative error.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import JIT, njit

#: Pixels per block (the accumulator, the exponents and the C projections of a block: 8 KB each).
BLOCK = 1024
#: Exponents below this count as it (exp(-40) = 4.2e-18).
EXP_FLOOR = -40.0
SQUARINGS = 8
DEGREE = 6
_SCALE = 1.0 / (1 << SQUARINGS)
_MID = 0.5 * EXP_FLOOR * _SCALE  # the centre of [EXP_FLOOR / 2^SQUARINGS, 0]
_K = [math.exp(_MID) / math.factorial(k) for k in range(DEGREE + 1)]
_K0, _K1, _K2, _K3, _K4, _K5, _K6 = _K


def exp_error_bound() -> float:
    """The relative error bound of :func:`_exp_neg` on [EXP_FLOOR, 0] (module docstring), before rounding."""
    h = -_MID
    return (h ** (DEGREE + 1) / math.factorial(DEGREE + 1)) * math.exp(h) * (1 << SQUARINGS)


@njit(**JIT)
def _exp_neg(s):
    """exp(s) for s <= 0 (s below EXP_FLOOR counts as EXP_FLOOR): branch-free, vectorisable."""
    t = max(s, EXP_FLOOR) * _SCALE - _MID
    q = _K6
    q = q * t + _K5
    q = q * t + _K4
    q = q * t + _K3
    q = q * t + _K2
    q = q * t + _K1
    q = q * t + _K0
    q = q * q
    q = q * q
    q = q * q
    q = q * q
    q = q * q
    q = q * q
    q = q * q
    return q * q


@njit(**JIT)
def _transmit(b0, b1, R, A, w, out):
    """Pixel blocks b0 .. b1 of I/I0: ``out[p] = sum_e w[e] exp(sum_c A[e, c] max(R[c, p], 0))``.

    R (C, P) float32 material projections, A (E, C) float64 exponent coefficients (<= 0),
    w (E,) float64 weights, out (P,) float32.
    """
    C = R.shape[0]
    P = R.shape[1]
    E = A.shape[0]
    acc = np.empty(BLOCK)
    s = np.empty(BLOCK)
    r = np.empty((C, BLOCK))
    for b in range(b0, b1):
        p0 = b * BLOCK
        n = min(BLOCK, P - p0)
        for c in range(C):
            for i in range(n):
                r[c, i] = max(np.float64(R[c, p0 + i]), 0.0)
        for i in range(n):
            acc[i] = 0.0
        for e in range(E):
            a = A[e, 0]
            for i in range(n):
                s[i] = a * r[0, i]
            for c in range(1, C):
                a = A[e, c]
                for i in range(n):
                    s[i] += a * r[c, i]
            we = w[e]
            for i in range(n):
                acc[i] += we * _exp_neg(s[i])
        for i in range(n):
            out[p0 + i] = acc[i]
