"""Numba kernels.  Private ``@njit`` functions only; the public wrappers live one level up."""
