"""The voxel models' fold (:mod:`fvr_numba.voxel_model`): one translate's block of slice samples
weighted by the model's kernel transform and the pixel phase, added into the folded spectrum with
its Hermitian mirror, in one serial pass (the adds collide, so no threads)."""

from __future__ import annotations

import math

import numpy as np

from .._jit import JIT, njit


@njit(**JIT)
def _fold_block(F, G, a0, b0, fu, fw, k, q, ea, eb, origin):
    """F[b mod Ly, a mod Lx] += E and F[-b mod Ly, -a mod Lx] += conj(E), E the block's sample
    times T = prod_axis sinc^q(nu_axis) (halved per cube face the sample lies on) times
    ea[c] eb[r]; a = a0 + c, b = b0 + r, nu = a fu + b fw (cycles per voxel).

    ``G`` is the kernel's output (nb, na, 1): row j holds b = b0 + nb // 2 + j (j < nb - nb // 2)
    or b0 + nb // 2 + j - nb.  ``origin``: the translate k = 0, whose column a = 0 is its own
    mirror's (weight halved there).  Returns the samples added (nonzero in G).
    """
    Ly, Lx = F.shape
    nb, na = G.shape[0], G.shape[1]
    h = nb // 2
    n = 0
    zs = np.empty(3, np.complex128)  # e^{i pi nu_axis}, advanced along the row by a rotation
    rot = np.empty(3, np.complex128)
    for i in range(3):
        rot[i] = complex(math.cos(math.pi * fu[i]), math.sin(math.pi * fu[i]))
    for j in range(nb):
        r = j + h if j < nb - h else j + h - nb
        b = b0 + r
        ty = b % Ly
        my = (-b) % Ly
        for c in range(na):
            a = a0 + c
            if c % 64 == 0:  # re-seeded every 64 samples: the recurrence's rounding stays ~1e-14
                for i in range(3):
                    x = math.pi * (a * fu[i] + b * fw[i])
                    zs[i] = complex(math.cos(x), math.sin(x))
            g = G[j, c, 0]
            if g.real != 0.0 or g.imag != 0.0:
                w = 1.0
                for i in range(3):
                    nu = a * fu[i] + b * fw[i]
                    x = math.pi * nu
                    s = 1.0 if abs(x) < 1e-12 else zs[i].imag / x
                    w *= s if q == 1 else s * s
                    if abs(abs(nu - k[i]) - 0.5) < 1e-9:
                        w *= 0.5
                if origin and a == 0:
                    w *= 0.5
                e = complex(g.real, g.imag) * (w * ea[c] * eb[r])
                F[ty, a % Lx] += e
                F[my, (-a) % Lx] += e.conjugate()
                n += 1
            for i in range(3):
                zs[i] *= rot[i]
    return n
