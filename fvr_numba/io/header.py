"""A volume's shape and dtype from its header alone, without reading the voxels.

:func:`read_header` answers for the formats whose header says it (``.npy``, ``.npz``, ``.raw``
with its layout, ``.nrrd``, NIfTI, MRC, zarr / OME-Zarr) and returns None for the others (a
DICOM series, slice stacks, TIFF and atlases: their size is known once their slices are read).
The service uses it to refuse or queue an upload before reading it, ``fvr info`` to predict
the preparation's cost before anything is computed.  The readers make the same checks again
(and more), so a header this function could not parse is simply None here and the reader's
error later.
"""
from __future__ import annotations

import math
import struct
import zipfile
from pathlib import Path

import numpy as np

from ..errors import VolumeError
from ..parsing import parse_dtype, parse_shape

#: Formats :func:`read_header` answers for.
HEADER_FORMATS = ("npy", "npz", "raw", "nrrd", "nii", "nii.gz", "mrc", "zarr")


def read_header(path, *, name: str | None = None, fmt: str | None = None, shape=None, dtype="uint16",
                byteorder: str = "little", array: str | None = None, max_voxels: int | None = None) -> dict | None:
    """``{"format", "shape", "dtype", "voxels"}`` of a volume file from its header, or None.

    Parameters
    ----------
    path : str or path-like
        The file (or a zarr store directory).
    name : str, optional
        The name whose suffix picks the format (an upload's file name); default the path's.
    fmt : str, optional
        The format, one of :func:`~fvr_numba.io.format_names`, instead of sniffing.
    shape : str or sequence, optional
        (z, y, x) of a ``.raw`` file (without it a ``.raw`` gives None).
    dtype : str
        The ``.raw`` voxels' type.
    byteorder : {"little", "big"}
        The ``.raw`` voxels' byte order.
    array : str, optional
        The ``.npz`` member (default the first) or the zarr group's array.
    max_voxels : int, optional
        For OME-Zarr: the level :func:`~fvr_numba.io.read_volume` would read is the finest within it.

    Returns
    -------
    dict or None
        ``shape`` is the (z, y, x) of the stored array (a reader that reorients the axes onto
        LPS may permute them; the voxel count is the same), ``dtype`` the stored type in native
        byte order, ``voxels`` their count.  None for formats whose header does not tell (see
        :data:`HEADER_FORMATS`) and for headers this function cannot parse.

    Raises
    ------
    Nothing of the file's: a header that cannot be parsed (or an unknown format) gives None, and
    reading the file then reports what is wrong with it.
    """
    from .formats import sniff_format

    try:
        if fmt is None:
            fmt = sniff_format(path, name if name is not None else Path(path).name)
        got = _READERS[fmt](path, shape=shape, dtype=dtype, byteorder=byteorder, array=array,
                            max_voxels=max_voxels) if fmt in _READERS else None
    except (VolumeError, OSError, ValueError, TypeError, KeyError, IndexError, struct.error, zipfile.BadZipFile,
            EOFError, ImportError):
        return None
    if got is None:
        return None
    shp, dt = got
    shp = tuple(int(n) for n in shp)
    if len(shp) != 3 or min(shp) < 1:
        return None
    dt = np.dtype(dt)
    if dt.fields is not None or dt.subdtype is not None or dt.kind not in "biuf":
        return None  # the reader says what is wrong with it
    return {"format": fmt, "shape": list(shp), "dtype": str(dt.newbyteorder("=")), "voxels": int(math.prod(shp))}


def _npy(path, **_):
    from .npy import _npy_header

    with open(path, "rb") as fh:
        shp, _fortran, dt = _npy_header(fh, ".npy")
    return shp, dt


def _npz(path, *, array=None, **_):
    from .npy import _npy_header

    with zipfile.ZipFile(path) as zf:
        members = [i for i in zf.infolist() if i.filename.endswith(".npy") and not i.is_dir()]
        names = [m.filename[:-4] for m in members]
        if not members or (array is not None and array not in names):
            return None
        info = members[names.index(array)] if array is not None else members[0]
        with zf.open(info) as fh:
            shp, _fortran, dt = _npy_header(fh, ".npz")
    return shp, dt


def _raw(path, *, shape=None, dtype="uint16", byteorder="little", **_):
    if shape is None:
        return None
    return parse_shape(shape), parse_dtype(dtype, byteorder)


def _nrrd(path, **_):
    from .nrrd import _NRRD_TYPES, _nrrd_header

    with open(path, "rb") as fh:
        h = _nrrd_header(fh, ".nrrd")
    if "data file" in h or "datafile" in h:
        return None
    code = _NRRD_TYPES[h["type"].lower()]
    sizes = [int(s) for s in h["sizes"].split()]
    if int(h["dimension"]) != len(sizes):
        return None
    return tuple(reversed(sizes)), np.dtype(code)


def _nifti(path, **_):
    from ._common import _Bounded
    from .nifti import _nifti_header_info

    with open(path, "rb") as fh:
        gz = fh.read(2) == b"\x1f\x8b"
        fh.seek(0)
        head = _Bounded(fh, "gzip", ".nii.gz").read(540) if gz else fh.read(540)
    info = _nifti_header_info(head, ".nii")
    shp, dt = info[3], info[4]
    return tuple(reversed(shp)), dt  # NIfTI's axes are x, y, z


def _mrc(path, **_):
    with open(path, "rb") as fh:
        head = fh.read(1024)
    if len(head) < 1024:
        return None
    endian = ">" if head[212] == 0x11 else "<"
    nx, ny, nz, mode = struct.unpack(endian + "4i", head[:16])
    modes = {0: "i1", 1: "i2", 2: "f4", 6: "u2", 12: "f2"}
    if mode not in modes:
        return None
    return (nz, ny, nx), np.dtype(modes[mode])


def _zarr(path, *, array=None, max_voxels=None, **_):
    from ._common import DEFAULT_MAX_VOXELS
    from .zarr import read_zarr

    vol, _meta = read_zarr(path, array=array, max_voxels=max_voxels or DEFAULT_MAX_VOXELS, lazy=True)
    return vol.shape, vol.dtype


_READERS = {"npy": _npy, "npz": _npz, "raw": _raw, "nrrd": _nrrd, "nii": _nifti, "nii.gz": _nifti,
            "mrc": _mrc, "zarr": _zarr}
