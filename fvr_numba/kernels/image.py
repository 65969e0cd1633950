"""Per-pixel passes over rendered images."""

from __future__ import annotations

import math

from .._jit import JIT, njit, parallel_for


def _clip_outside(img, edges, p, cu, cv):
    """Zero, in place, the pixels of img (My, Mx, nch) outside the polygon ``edges`` (rows in
    parallel: :func:`_clip_rows`)."""
    parallel_for(_clip_rows, img.shape[0], img, edges, p, cu, cv)


@njit(**JIT)
def _clip_rows(j0, j1, img, edges, p, cu, cv):
    """Rows j0 .. j1 of :func:`_clip_outside`: zero, in place, the pixels of img (My, Mx, nch) whose centre lies outside the convex
    polygon {x : n . x <= c for every row (n_u, n_v, c) of ``edges``} of the image plane.

    Pixel (j, i) lies at u = (i - (Mx-1)/2) p + cu, v = (j - (My-1)/2) p + cv.
    """
    My, Mx, nch = img.shape
    for j in range(j0, j1):
        v = (j - 0.5 * (My - 1)) * p + cv
        lo = -math.inf
        hi = math.inf
        for k in range(edges.shape[0]):
            nu, nv, c = edges[k, 0], edges[k, 1], edges[k, 2]
            rhs = c - nv * v
            if nu > 1e-12:
                hi = min(hi, rhs / nu)
            elif nu < -1e-12:
                lo = max(lo, rhs / nu)
            elif rhs < 0.0:
                lo = math.inf
        a = Mx
        b = Mx
        if lo <= hi:
            x0 = math.ceil((lo - cu) / p + 0.5 * (Mx - 1))
            x1 = math.floor((hi - cu) / p + 0.5 * (Mx - 1))
            a = int(min(max(x0, 0.0), Mx))
            b = int(min(max(x1 + 1.0, a), Mx))
        for i in range(a):
            for ch in range(nch):
                img[j, i, ch] = 0.0
        for i in range(b, Mx):
            for ch in range(nch):
                img[j, i, ch] = 0.0
