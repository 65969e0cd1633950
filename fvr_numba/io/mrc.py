"""MRC/CCP4 maps (``.mrc``, ``.map``, ``.rec``) through mrcfile (the ``[mrc]`` extra): modes 0,
1, 2, 6 and 12, the voxel size as spacing, MAPC/MAPR/MAPS axis orders applied."""

from __future__ import annotations

import os
import struct

import numpy as np

from ..errors import UnsupportedFormatError, VolumeError
from ._common import DEFAULT_MAX_VOXELS, Header, _bound, _canonical, _check_shape, _finish, _problem, _spacing


def mrc_magic(head: bytes) -> bool:
    """Whether a file's first bytes carry the MRC2014 ``MAP`` stamp at byte 208.

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return len(head) >= 212 and head[208:212] == b"MAP "


_MRC_MODES = {0: "i1", 1: "i2", 2: "f4", 6: "u2", 12: "f2"}


def _layout(fh, max_voxels: int, problems: list | None = None):
    """((nz, ny, nx), dtype as stored, nbytes) from the 1024-byte header, checked against the
    limit and the file's size."""
    what = ".mrc"
    head = fh.read(1024)
    if len(head) < 1024:
        raise VolumeError(f"{what}: truncated header ({len(head)} of 1024 bytes)")
    stamp = head[212]
    endian = ">" if stamp == 0x11 else "<"
    nx, ny, nz, mode = struct.unpack(endian + "4i", head[:16])
    (nsymbt,) = struct.unpack(endian + "i", head[92:96])
    if mode not in _MRC_MODES:
        raise VolumeError(f"{what}: unsupported MRC mode {mode} (supported: 0, 1, 2, 6, 12)")
    dtype = np.dtype(endian + _MRC_MODES[mode])
    nbytes = _check_shape((nz, ny, nx), dtype, max_voxels, what)
    if nsymbt < 0 or nsymbt > 1 << 28:
        raise VolumeError(f"{what}: invalid extended header size {nsymbt}")
    size = os.fstat(fh.fileno()).st_size
    if size < 1024 + nsymbt + nbytes:
        msg = f"{what}: truncated: header declares {nx}x{ny}x{nz} mode {mode} ({nbytes:,} bytes) but the file has {size:,} bytes"
        _problem(problems, VolumeError(msg))
    return (nz, ny, nx), dtype, nbytes


def mrc_header(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None) -> Header:
    """An MRC map's 1024-byte header, checked as :func:`read_mrc` checks it.

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the voxel size (not read here).

    Returns
    -------
    Header
        The stored (z, y, x) shape, dtype and the bytes :func:`read_mrc` holds at its peak.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_mrc` for the header and the file's size.
    """
    problems = []
    with open(path, "rb") as fh:
        shape, dtype, nbytes = _layout(fh, max_voxels, problems)
    # mrcfile's bytes and array, our copy, its copies onto the axis order and the native byte order
    copies = 3 + (not dtype.isnative) + 1
    bound = _bound(nbytes, nbytes // dtype.itemsize, copies, floats=dtype.kind == "f")
    return Header(shape, dtype.newbyteorder("="), bound, problems[0] if problems else None)


def read_mrc(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    """An MRC/CCP4 map -> ``(volume, meta)``.

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted, checked from the header before the data are read.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the voxel size (whose own value is then not checked).

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), its axes put in x, y, z order when MAPC/MAPR/MAPS say otherwise
        (``meta["reoriented"]``).
    meta : dict
        ``format`` ("mrc"), ``spacing`` (the voxel size in the file's unit, usually Å; (1, 1, 1)
        when the cell is unset), ``dtype`` and ``reoriented``.

    Raises
    ------
    UnsupportedFormatError
        mrcfile is not installed.
    VolumeError
        A truncated header or file, an unsupported mode, an invalid extended header size, voxel
        size or axis order, or a file mrcfile cannot read.
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    what = ".mrc"
    try:
        from mrcfile.mrcinterpreter import MrcInterpreter
    except ImportError:
        raise UnsupportedFormatError(
            "MRC needs the mrcfile package: pip install mrcfile "
            "(or, in the project's folder, .venv/bin/pip install -e '.[mrc]')"
        ) from None
    with open(path, "rb") as fh:
        _shape, dtype, _nbytes = _layout(fh, max_voxels)
        fh.seek(0)
        try:
            mrc = MrcInterpreter(iostream=fh, permissive=True)
            if mrc.data is None:
                raise ValueError("no data block")
            arr = np.array(mrc.data)
            vs = mrc.voxel_size
            vs = [float(vs.z), float(vs.y), float(vs.x)]
            axes = (int(mrc.header.mapc), int(mrc.header.mapr), int(mrc.header.maps))
        except VolumeError:
            raise
        except Exception as exc:
            raise VolumeError(f"{what}: unreadable MRC file ({exc})") from None
    if arr.ndim != 3:
        raise VolumeError(f"{what}: expected a 3D volume, got shape {arr.shape}")
    if spacing is None:
        # the voxel size (cell / grid, in the file's unit, usually Å) is 0 when the cell is unset
        spacing = (1.0, 1.0, 1.0) if all(v == 0 for v in vs) else _spacing(vs, what, "the voxel size")
    meta = {"format": "mrc", "spacing": spacing, "dtype": str(dtype.newbyteorder("=")), "reoriented": ""}
    if axes != (1, 2, 3) and axes != (0, 0, 0):  # 0, 0, 0: unset, taken as the standard order
        if sorted(axes) != [1, 2, 3]:
            raise VolumeError(f"{what}: MAPC/MAPR/MAPS {axes} is not an order of the axes 1, 2, 3")
        # columns, rows and sections run along the physical axes MAPC, MAPR, MAPS; the voxel
        # size (and so the spacing) is already given per physical axis
        D = np.zeros((3, 3))
        for i, a in enumerate(axes):
            D[a - 1, i] = 1.0
        arr, _, meta["reoriented"] = _canonical(arr, D, what, "MAPC/MAPR/MAPS")
    meta["frame"] = None  # the map's axes, not a patient frame
    return _finish(arr, what), meta
