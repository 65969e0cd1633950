"""What a volume file's header says, without reading its data: a loop over the format table.

Each row of :data:`~fvr_numba.io.formats.TABLE` carries its format's header reader
(``Format.header``, in the format's own module), which gives a :class:`~fvr_numba.io.Header`:
the shape and dtype when the header tells them, and an upper bound of the bytes reading the
file will hold at its peak.  :func:`read_header` answers the shape and dtype for the formats
whose header gives them (:data:`HEADER_FORMATS`; None for the others and for files it cannot
parse -- the reader then says what is wrong), :func:`predict_read_bytes` the peak bound for
every format, raising the reader's own errors.  The service uses both to refuse, queue or
reserve memory for an upload before reading it, ``fvr info`` to predict the preparation's cost
before anything is computed.
"""

from __future__ import annotations

import math
import struct
import zipfile
from pathlib import Path

import numpy as np

from ..errors import VolumeError, VolumeTooLargeError
from ._common import DEFAULT_MAX_VOXELS, READ_OVERHEAD, Header
from .formats import TABLE, resolve_row, row_params

#: Formats :func:`read_header` answers for (the rows whose header gives the shape and dtype).
HEADER_FORMATS = tuple(row.name for row in TABLE if row.header is not None and row.header_shape)

#: :func:`predict_read_bytes`'s keywords and defaults (those of :func:`~fvr_numba.io.read_volume`).
_DEFAULTS = {
    "fmt": None,
    "shape": None,
    "dtype": "uint16",
    "byteorder": "little",
    "array": None,
    "max_voxels": DEFAULT_MAX_VOXELS,
    "spacing": None,
    "max_bytes": None,
    "level": None,
    "lazy": False,
}


def _header(path, name, kw: dict) -> tuple[str, Header | None]:
    """(format, its row's Header, or None for a row without a header reader)."""
    unknown = set(kw) - set(_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown reader keywords {sorted(unknown)}; expected some of {sorted(_DEFAULTS)}")
    given = {**_DEFAULTS, **kw}
    if given["spacing"] is not None:
        from ..parsing import parse_spacing

        given["spacing"] = parse_spacing(given["spacing"])
    given["name"] = name if name is not None else Path(path).name
    row = resolve_row(path, name, given.pop("fmt"))
    max_voxels = int(given["max_voxels"] if given["max_voxels"] is not None else DEFAULT_MAX_VOXELS)
    if row.header is None:
        return row.name, None
    return row.name, row.header(path, max_voxels=max_voxels, **row_params(row, given))


def predict_read_bytes(path, *, name: str | None = None, **reader_kw) -> int:
    """An upper bound of the bytes reading a file will hold at its peak (the data as stored or
    inflated plus the copies the reader makes), from its headers alone: nothing is inflated but
    a header's first bytes, with a bound.

    Parameters
    ----------
    path : str or path-like
        The file (or a zarr store directory).
    name : str, optional
        As for :func:`~fvr_numba.io.read_volume`: the name whose suffix picks the reader.
    **reader_kw
        :func:`~fvr_numba.io.read_volume`'s keywords (``fmt``, ``shape``, ``dtype``,
        ``byteorder``, ``array``, ``max_voxels``, ``spacing``, ``max_bytes``, ``level``,
        ``lazy``), with its defaults.

    Returns
    -------
    int
        Bytes.  Exact formats (npy, raw, NRRD, NIfTI, MRC, zarr) count their arrays' copies;
        archives (DICOM, slice stacks) their members' declared sizes and the volume their
        directory and first slice's header imply; a compressed tar, which cannot be listed
        without inflating it, its byte budget and the largest volume the voxel limit allows.

    Raises
    ------
    TypeError
        A keyword :func:`~fvr_numba.io.read_volume` does not take.
    UnsupportedFormatError
        As :func:`~fvr_numba.io.read_volume` (an unknown format, a missing optional library).
    VolumeError
        What the header shows is wrong, with the reader's message (truncated, malformed,
        corrupt, an archive over its entry or byte limits, ...).
    VolumeTooLargeError
        The header declares more voxels than ``max_voxels``.
    OSError
        The file cannot be opened.
    """
    _fmt, h = _header(path, name, dict(reader_kw))
    if h is None:  # a row without a header reader: the most a volume within the limit may take
        max_voxels = int(reader_kw.get("max_voxels") or DEFAULT_MAX_VOXELS)
        return 2 * 8 * max_voxels + READ_OVERHEAD
    if h.error is not None:
        raise h.error
    return int(h.read_bytes)


def read_header(
    path,
    *,
    name: str | None = None,
    fmt: str | None = None,
    shape=None,
    dtype="uint16",
    byteorder: str = "little",
    array: str | None = None,
    max_voxels: int | None = None,
) -> dict | None:
    """``{"format", "shape", "dtype", "voxels"}`` of a volume file from its header, or None.

    Parameters
    ----------
    path : str or path-like
        The file (or a zarr store directory).
    name : str, optional
        As for :func:`~fvr_numba.io.read_volume`: the name whose suffix picks the reader.
    fmt : str, optional
        The format, instead of sniffing.
    shape : str or sequence, optional
        The (z, y, x) of a ``.raw`` file.
    dtype : str
        A ``.raw`` file's voxel type.
    byteorder : {"little", "big"}
        A ``.raw`` file's byte order.
    array : str, optional
        The ``.npz`` member.
    max_voxels : int, optional
        For OME-Zarr: the level :func:`~fvr_numba.io.read_volume` would read is the finest within
        it (default :data:`~fvr_numba.io.DEFAULT_MAX_VOXELS`); a shape over it is still answered
        (the caller compares ``voxels`` with its limit).

    Returns
    -------
    dict or None
        ``shape`` is the (z, y, x) of the stored array (a reader that reorients the axes onto
        LPS may permute them; the voxel count is the same), ``dtype`` the stored type in native
        byte order, ``voxels`` their count.  None for formats whose header does not tell (see
        :data:`HEADER_FORMATS`) and for headers this function cannot parse.

    Raises
    ------
    Nothing
        A file it cannot read gives None: :func:`~fvr_numba.io.read_volume` then says what is
        wrong with it.
    """
    kw = {"fmt": fmt, "shape": shape, "dtype": dtype, "byteorder": byteorder, "array": array, "lazy": True}
    kw["max_voxels"] = max_voxels if max_voxels is not None else DEFAULT_MAX_VOXELS
    try:
        try:
            fmt, h = _header(path, name, kw)
        except VolumeTooLargeError:  # the caller compares the voxels with its own limit
            fmt, h = _header(path, name, {**kw, "max_voxels": 1 << 62})
    except (
        VolumeError,
        OSError,
        ValueError,
        TypeError,
        KeyError,
        IndexError,
        struct.error,
        zipfile.BadZipFile,
        EOFError,
        ImportError,
    ):
        return None
    if h is None or h.shape is None or h.dtype is None:
        return None
    shp = tuple(int(n) for n in h.shape)
    if len(shp) != 3 or min(shp) < 1:
        return None
    dt = np.dtype(h.dtype)
    if dt.fields is not None or dt.subdtype is not None or dt.kind not in "biuf":
        return None  # the reader says what is wrong with it
    return {"format": fmt, "shape": list(shp), "dtype": str(dt.newbyteorder("=")), "voxels": int(math.prod(shp))}
