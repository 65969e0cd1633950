"""Storage layout of spectra: x-rows with a periodic halo.

A fftshifted (Nz, Ny, Nx) spectrum is stored flat in C order with each x-row extended by
``halo`` periodic copies of its first values (row stride ``Nx + halo``), plus ``LANES`` values
of tail padding.  A large-filter sample then reads each of its W x W rows as one contiguous run
of W values starting anywhere in [0, Nx) without wrapping (halo = W - 1), which the vector
gather in :mod:`fvr_numba.kernels.simd` loads in one instruction.  Flat index of (iz, iy, ix):
``(iz * Ny + iy) * stride + ix``.
"""

from __future__ import annotations

import numpy as np

#: Values per vector row load in the slice kernel (and so the widest filter and the tail padding).
LANES = 8


def halo_for(width: int) -> int:
    return max(int(width) - 1, 0)


def to_rows(a: np.ndarray, halo: int) -> np.ndarray:
    Nz, Ny, Nx = a.shape
    out = np.empty(Nz * Ny * (Nx + halo) + LANES, dtype=a.dtype)
    body = out[: Nz * Ny * (Nx + halo)].reshape(Nz, Ny, Nx + halo)
    body[:, :, :Nx] = a
    if halo:
        body[:, :, Nx:] = a[:, :, :halo]
    out[Nz * Ny * (Nx + halo) :] = 0
    return out


def from_rows(flat: np.ndarray, N: tuple, halo: int) -> np.ndarray:
    Nz, Ny, Nx = N
    return np.ascontiguousarray(np.asarray(flat)[: Nz * Ny * (Nx + halo)].reshape(Nz, Ny, Nx + halo)[:, :, :Nx])
