"""Parsers for a volume's layout as people type it (CLI options, HTTP query parameters):
shape ``z,y,x``, a raw dtype and byte order, spacing ``dz,dy,dx``.  Their errors are
:class:`~fvr_numba.errors.VolumeError`; :mod:`fvr_numba.io` re-exports them."""
from __future__ import annotations

import math
import re

import numpy as np

from .errors import VolumeError


def parse_shape(text) -> tuple[int, int, int]:
    """``"93,64,64"`` (or ``93x64x64``) -> (93, 64, 64): a (z, y, x) shape of positive ints.

    Parameters
    ----------
    text : str or sequence
        Three sizes z, y, x separated by commas, ``x``, ``×`` or spaces, or a tuple/list of them.

    Returns
    -------
    tuple of int
        (z, y, x), each positive.

    Raises
    ------
    VolumeError
        Not three positive integers.
    """
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = [p for p in re.split(r"[,x× ]+", str(text).strip()) if p]
    try:
        shape = tuple(int(p) for p in parts)
    except (TypeError, ValueError):
        raise VolumeError(f"shape must be three positive integers z,y,x, got {text!r}") from None
    if len(shape) != 3 or any(n <= 0 for n in shape):
        raise VolumeError(f"shape must be three positive integers z,y,x, got {text!r}")
    return shape


_RAW_DTYPES = {
    "uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2", "uint32": "u4", "int32": "i4",
    "uint64": "u8", "int64": "i8", "float32": "f4", "float64": "f8", "float16": "f2",
    "u1": "u1", "i1": "i1", "u2": "u2", "i2": "i2", "u4": "u4", "i4": "i4", "u8": "u8",
    "i8": "i8", "f4": "f4", "f8": "f8", "f2": "f2", "uchar": "u1", "short": "i2", "ushort": "u2",
    "float": "f4", "double": "f8",
}


def parse_dtype(name, byteorder: str = "little") -> np.dtype:
    """A raw file's dtype from its name (``uint16``, ``float32``, ...) and byte order.

    Parameters
    ----------
    name : str
        ``uint8`` ... ``float64``, a numpy code (``u2``, ``f4``, ...) or a C name (``ushort``,
        ``float``, ``double``, ...); case and surrounding blanks are ignored.
    byteorder : {"little", "big"}
        The file's byte order.

    Returns
    -------
    numpy.dtype
        The dtype with an explicit byte order.

    Raises
    ------
    VolumeError
        An unknown dtype name or byte order.
    """
    key = str(name).strip().lower()
    if key not in _RAW_DTYPES:
        raise VolumeError(f"dtype must be one of {sorted(k for k in _RAW_DTYPES if len(k) > 2)}, got {name!r}")
    if byteorder not in ("little", "big"):
        raise VolumeError(f"byteorder must be 'little' or 'big', got {byteorder!r}")
    return np.dtype(("<" if byteorder == "little" else ">") + _RAW_DTYPES[key])


def parse_spacing(text) -> tuple[float, float, float]:
    """``"2,1,1"`` (or a sequence) -> (dz, dy, dx): three finite positive numbers (mm).

    Parameters
    ----------
    text : str or sequence
        Three spacings z, y, x separated by commas, ``x``, ``×`` or spaces, or a tuple/list.

    Returns
    -------
    tuple of float
        (dz, dy, dx), each finite, positive and below 1e9.

    Raises
    ------
    VolumeError
        Not three such numbers.
    """
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = [p for p in re.split(r"[,x× ]+", str(text).strip()) if p]
    try:
        sp = tuple(float(p) for p in parts)
    except (TypeError, ValueError):
        raise VolumeError(f"spacing must be three positive numbers z,y,x (mm), got {text!r}") from None
    if len(sp) != 3 or not all(math.isfinite(v) and 0 < v < 1e9 for v in sp):
        raise VolumeError(f"spacing must be three positive numbers z,y,x (mm), got {text!r}")
    return sp
