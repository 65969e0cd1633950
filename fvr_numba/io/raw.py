"""Headerless ``.raw`` files: the caller gives the layout (``shape=z,y,x``, dtype, byte order)
and the file's size must match it exactly."""

from __future__ import annotations

import os

import numpy as np

from ..errors import VolumeError
from ..parsing import parse_dtype, parse_shape
from ._common import DEFAULT_MAX_VOXELS, Header, _bound, _check_shape, _finish, _problem, _read_into


def _layout(path, shape, dtype, byteorder, max_voxels: int, what: str, problems: list | None = None):
    if shape is None:
        raise VolumeError(f"{what}: a raw file needs shape=z,y,x (and dtype, byteorder)")
    shape = parse_shape(shape)
    dt = parse_dtype(dtype, byteorder)
    nbytes = _check_shape(shape, dt, max_voxels, what)
    size = os.path.getsize(path)
    if size != nbytes:
        msg = f"{what}: file has {size:,} bytes but shape {shape} of {dt.name} ({byteorder}-endian) needs exactly {nbytes:,}"
        _problem(problems, VolumeError(msg))
    return shape, dt, nbytes


def raw_header(
    path, *, shape=None, dtype="uint16", byteorder: str = "little", max_voxels: int = DEFAULT_MAX_VOXELS
) -> Header:
    """A ``.raw`` file's layout checked against its size, as :func:`read_raw` checks it.

    Parameters
    ----------
    path : str or path-like
        The file.
    shape : str or sequence
        (z, y, x); required.
    dtype : str
        The voxels' type.
    byteorder : {"little", "big"}
        The voxels' byte order.
    max_voxels : int
        The most voxels accepted.

    Returns
    -------
    Header
        The shape, dtype and the bytes :func:`read_raw` holds at its peak.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_raw`.
    """
    problems = []
    shape, dt, nbytes = _layout(path, shape, dtype, byteorder, max_voxels, ".raw", problems)
    bound = _bound(nbytes, nbytes // dt.itemsize, 1 + (not dt.isnative), floats=dt.kind == "f")
    return Header(shape, dt.newbyteorder("="), bound, problems[0] if problems else None)


def read_raw(path, *, shape, dtype="uint16", byteorder: str = "little", max_voxels: int = DEFAULT_MAX_VOXELS):
    """A headerless file of ``shape`` voxels -> ``(volume, meta)``; spacing (1, 1, 1).

    Parameters
    ----------
    path : str or path-like
        The file.
    shape : str or sequence
        (z, y, x), as :func:`~fvr_numba.parsing.parse_shape` reads it; required.
    dtype : str
        The voxels' type, as :func:`~fvr_numba.parsing.parse_dtype` reads it.
    byteorder : {"little", "big"}
        The voxels' byte order.
    max_voxels : int
        The most voxels accepted.

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), native byte order.
    meta : dict
        ``format`` ("raw"), ``spacing`` (1.0, 1.0, 1.0) and ``dtype``.

    Raises
    ------
    VolumeError
        No or a malformed shape, dtype or byte order, or a file size other than exactly what
        the layout needs.
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    what = ".raw"
    shape, dt, nbytes = _layout(path, shape, dtype, byteorder, max_voxels, what)
    with open(path, "rb") as fh:
        buf = _read_into(fh, nbytes, what)
    arr = np.frombuffer(buf, dtype=dt).reshape(shape)
    return _finish(arr, what), {"format": "raw", "spacing": (1.0, 1.0, 1.0), "dtype": dt.name}
