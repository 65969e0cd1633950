"""Brick layout of stored spectra.

A (Nz, Ny, Nx) array (each N a multiple of ``BRICK``) is stored flat, brick after brick in
C order, and C order inside each BRICK^3 brick.  The flat index of (iz, iy, ix) is
``offsets_z[iz] + offsets_y[iy] + offsets_x[ix]`` (separable), which the slice kernel uses.
"""
from __future__ import annotations

import numpy as np

BRICK = 4


def offsets(N: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Nz, Ny, Nx = N
    B = BRICK
    nbx, nby = Nx // B, Ny // B
    b3 = B * B * B
    iz, iy, ix = np.arange(Nz), np.arange(Ny), np.arange(Nx)
    oz = (iz // B) * (nby * nbx * b3) + (iz % B) * B * B
    oy = (iy // B) * (nbx * b3) + (iy % B) * B
    ox = (ix // B) * b3 + (ix % B)
    return oz.astype(np.int64), oy.astype(np.int64), ox.astype(np.int64)


def to_bricks(a: np.ndarray) -> np.ndarray:
    Nz, Ny, Nx = a.shape
    B = BRICK
    if Nz % B or Ny % B or Nx % B:
        raise ValueError(f"brick layout needs multiples of {B}, got {a.shape}")
    v = a.reshape(Nz // B, B, Ny // B, B, Nx // B, B).transpose(0, 2, 4, 1, 3, 5)
    return np.ascontiguousarray(v).reshape(-1)


def from_bricks(flat: np.ndarray, N: tuple) -> np.ndarray:
    Nz, Ny, Nx = N
    B = BRICK
    v = np.asarray(flat).reshape(Nz // B, Ny // B, Nx // B, B, B, B).transpose(0, 3, 1, 4, 2, 5)
    return np.ascontiguousarray(v).reshape(Nz, Ny, Nx)
