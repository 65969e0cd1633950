"""NumPy's ``.npy`` files and ``.npz`` archives of them.

Pickles are never loaded: an object array is refused from the header alone, before any data is
read.  An ``.npz`` member's header is checked against the member's declared size before its
data are inflated, and it is inflated with a bound (:func:`~fvr_numba.io.open_zip`: never past
its declared size, whatever its compression method).
"""

from __future__ import annotations

import os
import re
import struct
import zipfile

import numpy as np

from ..errors import VolumeError
from ._common import (
    DEFAULT_MAX_VOXELS,
    Header,
    _bound,
    _check_shape,
    _finish,
    _problem,
    _read_into,
    name_label,
    open_zip,
)


def npy_magic(head: bytes) -> bool:
    """Whether a file's first bytes are a ``.npy`` file's.

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return head.startswith(b"\x93NUMPY")


def npz_in_zip(zf: zipfile.ZipFile) -> bool:
    """Whether an open zip is an ``.npz``: it holds ``.npy`` members.

    Parameters
    ----------
    zf : zipfile.ZipFile
        The open archive.

    Returns
    -------
    bool
    """
    return any(n.endswith(".npy") for n in zf.namelist())


def _npz_member(zf, array, what: str):
    """The ``.npy`` member of an open ``.npz`` to read: the one named ``array``, else the first."""
    members = [i for i in zf.infolist() if i.filename.endswith(".npy") and not i.is_dir()]
    if not members:
        listed = ", ".join(name_label(i.filename) for i in zf.infolist()[:5]) or "nothing"
        raise VolumeError(f"{what}: the archive holds no .npy array (it holds {listed})")
    names = [m.filename[:-4] for m in members]
    if array is None:
        return members[0]
    if array not in names:
        raise VolumeError(f"{what}: no array named {array!r}; the archive holds {names[:20]}")
    return members[names.index(array)]


def _npy_header(fh, what: str):
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh, max_header_size=1 << 16)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh, max_header_size=1 << 16)
        elif version == (3, 0):  # a UTF-8 header; numpy keeps its reader private (moved in numpy 2)
            fmt = np.lib.format
            reader = getattr(fmt, "_read_array_header", None)
            if reader is None:
                from numpy.lib import _format_impl as fmt  # numpy >= 2

                reader = fmt._read_array_header
            shape, fortran, dtype = reader(fh, version, max_header_size=1 << 16)
        else:
            raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]} (1.0, 2.0 and 3.0 are read)")
    except (
        ValueError,
        SyntaxError,
        TypeError,
        EOFError,
        KeyError,
        struct.error,
        OSError,
        ImportError,
        AttributeError,
    ) as exc:
        raise VolumeError(f"{what}: not a valid .npy header ({_reason(exc)})") from None
    return shape, fortran, np.dtype(dtype)


def _reason(exc) -> str:
    """An exception's text fit for a message: numpy's header parser reports the AST node it
    refused (``<ast.Call object at 0x7f...>``), shown here as what it is."""
    text = str(exc)
    text = re.sub(r"<ast\.(\w+) object at 0x[0-9a-fA-F]+>", r"a Python expression (\1), not a literal", text)
    return re.sub(r" at 0x[0-9a-fA-F]+", "", text)[:200]


def _npy_layout(fh, available: int | None, max_voxels: int, what: str, problems: list | None = None):
    """(shape, fortran, dtype, nbytes) of the ``.npy`` at ``fh``, checked against the limit and
    the ``available`` bytes (from where the stream started) before anything is read."""
    shape, fortran, dtype = _npy_header(fh, what)
    nbytes = _check_shape(shape, dtype, max_voxels, what)
    if available is not None:
        left = available - fh.tell()
        if left < nbytes:
            msg = (
                f"{what}: truncated: header declares shape {tuple(shape)} {dtype} ({nbytes:,} bytes) "
                f"but only {max(left, 0):,} bytes follow"
            )
            _problem(problems, VolumeError(msg))
    return tuple(shape), fortran, dtype, nbytes


def _npy_bound(shape, fortran: bool, dtype: np.dtype, nbytes: int, problems: list) -> Header:
    # the bytes read, a native-order copy, a C-order copy (each only when needed), the checks
    copies = 1 + (not dtype.isnative) + bool(fortran)
    bound = _bound(nbytes, nbytes // dtype.itemsize, copies, floats=dtype.kind == "f")
    return Header(shape, dtype.newbyteorder("="), bound, problems[0] if problems else None)


def _read_npy_stream(fh, available: int | None, max_voxels: int, what: str) -> np.ndarray:
    shape, fortran, dtype, nbytes = _npy_layout(fh, available, max_voxels, what)
    buf = _read_into(fh, nbytes, what)
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return arr


def npy_header(path, *, max_voxels: int = DEFAULT_MAX_VOXELS) -> Header:
    """A ``.npy`` file's header, checked as :func:`read_npy` checks it (nothing else is read).

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted.

    Returns
    -------
    Header
        Its shape, dtype and the bytes :func:`read_npy` holds at its peak.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_npy` for the header and the file's size.
    """
    problems = []
    with open(path, "rb") as fh:
        layout = _npy_layout(fh, os.fstat(fh.fileno()).st_size, max_voxels, ".npy", problems)
    return _npy_bound(*layout, problems)


def npz_header(path, *, array: str | None = None, max_voxels: int = DEFAULT_MAX_VOXELS) -> Header:
    """An ``.npz`` member's header (its first bytes inflated, with a bound), checked as
    :func:`read_npz` checks it.

    Parameters
    ----------
    path : str or path-like
        The archive.
    array : str, optional
        The member (default the first).
    max_voxels : int
        The most voxels accepted.

    Returns
    -------
    Header
        The member's shape, dtype and the bytes :func:`read_npz` holds at its peak.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_npz` for the archive, the member's header and its declared size.
    """
    what = ".npz"
    with open_zip(path, what) as zf:
        info = _npz_member(zf, array, what)
        what = f".npz member {name_label(info.filename)}"
        with zf.open(info) as fh:
            # the member's declared size (from where its header ends) bounds what follows
            layout = _npy_layout(fh, info.file_size, max_voxels, what, problems := [])
    return _npy_bound(*layout, problems)


def read_npy(path, *, max_voxels: int = DEFAULT_MAX_VOXELS):
    """A ``.npy`` file -> ``(volume, meta)``; spacing (1, 1, 1).

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted, checked from the header before anything is read.

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), native byte order, C order.
    meta : dict
        ``format`` ("npy"), ``spacing`` (1.0, 1.0, 1.0) and ``dtype``.

    Raises
    ------
    VolumeError
        Not a valid ``.npy``, a pickled, structured, complex or non-numeric array, not 3D, a
        body shorter than the header declares, or values the core refuses (NaN, ...).
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    what = ".npy"
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        arr = _read_npy_stream(fh, size, max_voxels, what)
    return _finish(arr, what), {"format": "npy", "spacing": (1.0, 1.0, 1.0), "dtype": str(arr.dtype)}


def read_npz(path, *, array: str | None = None, max_voxels: int = DEFAULT_MAX_VOXELS):
    """One array of an ``.npz`` archive -> ``(volume, meta)``; spacing (1, 1, 1).

    Parameters
    ----------
    path : str or path-like
        The archive.
    array : str, optional
        The member to read (its name without ``.npy``); default the first.
    max_voxels : int
        The most voxels accepted, checked from the member's header before it is inflated.

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), native byte order, C order.
    meta : dict
        ``format`` ("npz"), ``spacing`` (1.0, 1.0, 1.0), ``dtype`` and ``array`` (the member read).

    Raises
    ------
    VolumeError
        Not a valid zip, more than :data:`~fvr_numba.io.MAX_ZIP_ENTRIES` entries, no ``.npy``
        member or none named ``array``, an encrypted or corrupt member, or the member's problems
        as for :func:`read_npy`.
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    what = ".npz"
    with open_zip(path, what) as zf:
        info = _npz_member(zf, array, what)
        what = f".npz member {name_label(info.filename)}"
        with zf.open(info) as fh:  # inflated with a bound: never past the member's declared size
            shape, fortran, dtype, nbytes = _npy_layout(fh, info.file_size, max_voxels, what)
            buf = _read_into(fh, nbytes, what)
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return _finish(arr, what), {
        "format": "npz",
        "spacing": (1.0, 1.0, 1.0),
        "dtype": str(arr.dtype),
        "array": info.filename[:-4],
    }
