"""Shared input checks: one vocabulary of errors for the core, the CLI and the service.

Wrong type -> ``TypeError``; wrong shape or value -> ``ValueError``.  Each message names the
parameter and what was expected.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np


def check_volume_layout(shape, dtype) -> tuple[tuple[int, ...], np.dtype]:
    """Check a volume's dtype (real numeric or bool) and shape (3D, at least 2 per axis) without
    reading its values; returns (shape, dtype).  TypeError for the dtype, ValueError for the shape."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise TypeError(f"volume has non-numeric dtype {dtype}") from None
    if dt == np.dtype(object):
        raise TypeError("volume has dtype object; expected a real numeric dtype (uint8 ... float64)")
    if dt.kind == "c":
        raise TypeError(f"volume has complex dtype {dt}; expected a real numeric dtype")
    if not (np.issubdtype(dt, np.number) or dt == np.bool_):
        raise TypeError(f"volume has non-numeric dtype {dt}")
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3:
        raise ValueError(f"volume must be 3D (z, y, x), got {len(shape)}D with shape {shape}")
    if int(np.prod(shape)) == 0:
        raise ValueError(f"volume is empty (shape {shape})")
    if min(shape) < 2:
        raise ValueError(f"every volume dimension must be at least 2, got shape {shape}")
    return shape, dt


def as_array(volume) -> np.ndarray:
    """``volume`` as an ndarray (TypeError naming its type when numpy cannot take it)."""
    if isinstance(volume, np.ndarray):
        return volume
    try:
        return np.asarray(volume)
    except Exception as exc:  # pragma: no cover - numpy's own message is fine
        raise TypeError(f"volume must be array-like, got {type(volume).__name__}") from exc


def check_volume(volume) -> np.ndarray:
    """Return ``volume`` as an ndarray after checking that it is a finite, real, 3D array."""
    arr = as_array(volume)
    check_volume_layout(arr.shape, arr.dtype)
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        bad = "NaN" if np.isnan(arr).any() else "Inf"
        raise ValueError(f"volume contains {bad} values; replace them before preparing")
    return arr


def check_real(name: str, value, *, lo=None, hi=None, lo_open=False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Real, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v}")
    return v


def check_size(size, default) -> tuple[int, int]:
    if size is None:
        return default
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        size = (int(size), int(size))
    try:
        my, mx = size
    except (TypeError, ValueError):
        raise TypeError(f"size must be an int or a (rows, columns) pair, got {size!r}") from None
    out = []
    for v in (my, mx):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"size entries must be integers, got {size!r}")
        if not 1 <= int(v) <= 8192:
            raise ValueError(f"size entries must be between 1 and 8192 pixels, got {size!r}")
        out.append(int(v))
    return out[0], out[1]


def check_vector3(name: str, value, *, nonneg=False, nonzero=False) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three finite numbers, got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be three finite numbers, got {value!r}")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    if nonzero and not np.any(arr != 0):
        raise ValueError(f"{name} must not be the zero vector")
    return arr


def check_spacing(spacing) -> tuple[float, float, float]:
    """Voxel spacing (dz, dy, dx): three finite positive numbers."""
    try:
        vals = tuple(spacing)
    except TypeError:
        raise TypeError(f"spacing must be (dz, dy, dx), got {spacing!r}") from None
    if len(vals) != 3:
        raise ValueError(f"spacing must be (dz, dy, dx), got {spacing!r}")
    return tuple(check_real("spacing", s, lo=0.0, lo_open=True) for s in vals)
