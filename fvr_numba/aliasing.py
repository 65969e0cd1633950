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
