"""NumPy's ``.npy`` files and ``.npz`` archives of them.

Pickles are never loaded: an object array is refused from the header alone, before any data is
read.  An ``.npz`` member's header is checked against the member's declared size before its
data are inflated (zipfile never yields more than a member declares).
"""

from __future__ import annotations

import os
import struct
import zipfile
import zlib

import numpy as np

from ..errors import VolumeError
from ._common import DEFAULT_MAX_VOXELS, MAX_ZIP_ENTRIES, _check_shape, _finish, _read_into, _zip_entries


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
        raise VolumeError(f"{what}: not a valid .npy header ({exc})") from None
    return shape, fortran, np.dtype(dtype)


def _read_npy_stream(fh, available: int | None, max_voxels: int, what: str) -> np.ndarray:
    shape, fortran, dtype = _npy_header(fh, what)
    nbytes = _check_shape(shape, dtype, max_voxels, what)
    if available is not None:
        left = available - fh.tell() if hasattr(fh, "tell") else None
        if left is not None and left < nbytes:
            raise VolumeError(
                f"{what}: truncated: header declares shape {tuple(shape)} {dtype} ({nbytes:,} bytes) "
                f"but only {max(left, 0):,} bytes follow"
            )
    buf = _read_into(fh, nbytes, what)
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return arr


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
    with open(path, "rb") as fh:
        if _zip_entries(fh, what) > MAX_ZIP_ENTRIES:
            raise VolumeError(f"{what}: the archive lists more than {MAX_ZIP_ENTRIES:,} entries")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise VolumeError(f"{what}: not a valid zip archive ({exc})") from None
    with zf:
        members = [i for i in zf.infolist() if i.filename.endswith(".npy") and not i.is_dir()]
        if not members:
            raise VolumeError(f"{what}: the archive holds no .npy array")
        names = [m.filename[:-4] for m in members]
        if array is not None:
            if array not in names:
                raise VolumeError(f"{what}: no array named {array!r}; the archive holds {names[:20]}")
            info = members[names.index(array)]
        else:
            info = members[0]
        what = f".npz member {info.filename!r}"
        if info.flag_bits & 0x1:
            raise VolumeError(f"{what}: encrypted members are not supported")
        try:
            with zf.open(info) as fh:
                # zipfile never yields more than the member's declared size: check it first
                shape, fortran, dtype = _npy_header(fh, what)
                nbytes = _check_shape(shape, dtype, max_voxels, what)
                header_len = fh.tell()
                if info.file_size - header_len < nbytes:
                    raise VolumeError(
                        f"{what}: truncated: header declares shape {tuple(shape)} {dtype} "
                        f"({nbytes:,} bytes) but the member holds {max(info.file_size - header_len, 0):,}"
                    )
                buf = _read_into(fh, nbytes, what)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
            raise VolumeError(f"{what}: corrupt archive member ({exc})") from None
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return _finish(arr, what), {
        "format": "npz",
        "spacing": (1.0, 1.0, 1.0),
        "dtype": str(arr.dtype),
        "array": info.filename[:-4],
    }
