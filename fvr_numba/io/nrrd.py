"""NRRD files (``.nrrd``; a detached ``.nhdr`` header is read from inside a slice archive by
:mod:`fvr_numba.io.stacks`).

Encodings raw, gzip, bzip2 and ascii, either endianness; ``spacings`` or ``space directions``
(the index axes are put onto LPS for an anatomical space, else onto the space's own x, y, z;
a sheared grid is refused).  Compressed data are inflated with a bound: reading stops at what
the header's sizes allow.
"""

from __future__ import annotations

import math
import os
import re

import numpy as np

from ..errors import VolumeError
from ._common import (
    _TO_LPS,
    DEFAULT_MAX_VOXELS,
    Header,
    _bound,
    _canonical,
    _check_perpendicular,
    _check_shape,
    _exact_decompressed,
    _finish,
    _read_into,
    _remaining,
    _spacing,
)

#: NRRD ``space`` names -> the anatomical frame (:data:`~fvr_numba.io._common._TO_LPS`).
_NRRD_SPACES = {
    "right-anterior-superior": "RAS",
    "ras": "RAS",
    "left-anterior-superior": "LAS",
    "las": "LAS",
    "left-posterior-superior": "LPS",
    "lps": "LPS",
}

_NRRD_TYPES = {}
for _names, _code in (
    (("signed char", "int8", "int8_t"), "i1"),
    (("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    (("short", "short int", "signed short", "signed short int", "int16", "int16_t"), "i2"),
    (("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    (("int", "signed int", "int32", "int32_t"), "i4"),
    (("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    (("longlong", "long long", "long long int", "signed long long", "signed long long int", "int64", "int64_t"), "i8"),
    (("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"), "u8"),
    (("float",), "f4"),
    (("double",), "f8"),
):
    for _n in _names:
        _NRRD_TYPES[_n] = _code


def _nrrd_header(fh, what: str, detached: bool = False) -> dict:
    """The header's fields (keys lower-cased).  A detached header (``.nhdr``) may end at the end
    of its file, and ``data file: LIST`` takes the lines after it as the data files' names
    (``fields["data file list"]``)."""
    magic = fh.readline(64)
    if not re.match(rb"^NRRD000[1-5]\r?\n$", magic):
        raise VolumeError(f"{what}: not a NRRD file (bad magic line)")
    fields = {}
    listing = None
    total = len(magic)
    while True:
        line = fh.readline(4096)
        total += len(line)
        if total > 1 << 16:
            raise VolumeError(f"{what}: header too long")
        if not line and detached:
            break
        if not line:
            raise VolumeError(f"{what}: truncated header (no blank line before the data)")
        text = line.decode("latin-1").rstrip("\r\n")
        if text == "":
            break
        if listing is not None:
            listing.append(text.strip())
            continue
        if text.startswith("#"):
            continue
        if ":=" in text:
            continue  # key/value pairs carry no layout information
        if ": " not in text:
            raise VolumeError(f"{what}: malformed header line {text[:60]!r}")
        key, value = text.split(": ", 1)
        key = key.strip().lower()
        fields[key] = value.strip()
        if key in ("data file", "datafile") and value.split()[:1] == ["LIST"]:
            listing = fields["data file list"] = []
    return fields


def _nrrd_vectors(text: str):
    out = []
    for tok in re.findall(r"\([^)]*\)|none", text):
        if tok == "none":
            out.append(None)
        else:
            out.append([float(v) for v in tok.strip("()").split(",")])
    return out


def _nrrd_spacing(h: dict, what: str) -> tuple[float, float, float]:
    """(dz, dy, dx) from ``space directions`` (the lengths of the axis vectors, which must be
    perpendicular: a sheared grid, e.g. a gantry tilt, cannot be rendered without resampling) or
    ``spacings``; (1, 1, 1) when the header has neither."""
    if "space directions" in h:
        try:
            vecs = _nrrd_vectors(h["space directions"])
        except ValueError:
            raise VolumeError(f"{what}: malformed space directions {h['space directions'][:80]!r}") from None
        if len(vecs) != 3 or any(v is None for v in vecs):
            raise VolumeError(
                f"{what}: space directions must give a vector for each of the 3 axes, "
                f"got {h['space directions'][:80]!r}"
            )
        if len({len(v) for v in vecs}) != 1 or not all(math.isfinite(c) for v in vecs for c in v):
            raise VolumeError(f"{what}: malformed space directions {h['space directions'][:80]!r}")
        a = np.array(vecs, dtype=np.float64)
        lengths = np.linalg.norm(a, axis=1)
        sp = _spacing(lengths[::-1], what, "space directions")
        _check_perpendicular((a / lengths[:, None]).T, what, "space directions")
        return sp
    if "spacings" in h:
        parts = h["spacings"].split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise VolumeError(f"{what}: malformed spacings {h['spacings'][:80]!r}") from None
        return _spacing(vals[::-1], what, "spacings")
    return (1.0, 1.0, 1.0)


def _nrrd_layout(h: dict, max_voxels: int, what: str):
    """(shape (z, y, x), dtype as stored, nbytes) from a header's fields, checked."""
    t = h["type"].lower()
    if t not in _NRRD_TYPES:
        raise VolumeError(f"{what}: unsupported type {h['type']!r}")
    code = _NRRD_TYPES[t]
    endian = h.get("endian", "little").lower()
    if endian not in ("little", "big"):
        raise VolumeError(f"{what}: endian must be little or big, got {endian!r}")
    dtype = np.dtype(("<" if endian == "little" else ">") + code)
    try:
        dim = int(h["dimension"])
        sizes = [int(s) for s in h["sizes"].split()]
    except ValueError:
        raise VolumeError(f"{what}: malformed dimension/sizes") from None
    if len(sizes) != dim:
        raise VolumeError(f"{what}: dimension {dim} but {len(sizes)} sizes")
    shape = tuple(reversed(sizes))  # NRRD lists the fastest axis first
    return shape, dtype, _check_shape(shape, dtype, max_voxels, what)


def _required(h: dict, what: str) -> None:
    for key in ("type", "dimension", "sizes", "encoding"):
        if key not in h:
            raise VolumeError(f"{what}: header lacks the required field {key!r}")


def nrrd_header(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None) -> Header:
    """A ``.nrrd`` file's header, checked as :func:`read_nrrd` checks it (the data are not read).

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the header's (whose own spacing is then not checked).

    Returns
    -------
    Header
        The shape (as stored), dtype and the bytes :func:`read_nrrd` holds at its peak.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_nrrd` for the header (and, for raw data, a file shorter than it declares).
    """
    what = ".nrrd"
    with open(path, "rb") as fh:
        h = _nrrd_header(fh, what)
        _required(h, what)
        if "data file" in h or "datafile" in h:
            raise VolumeError(f"{what}: detached data files are not supported here; send a single .nrrd")
        shape, dtype, nbytes = _nrrd_layout(h, max_voxels, what)
        if spacing is None:
            _nrrd_spacing(h, what)
        enc = h["encoding"].lower()
        left = _remaining(fh)
    error = None
    if enc == "raw" and left is not None and left < nbytes:
        sizes = list(reversed(shape))
        error = VolumeError(f"{what}: truncated: header declares sizes {sizes} {dtype} ({nbytes:,} bytes)")
    voxels = nbytes // dtype.itemsize
    # the data, their copy onto LPS, a native-order copy; ascii data are read as text and floats first
    copies = 1 + ("space directions" in h) + (not dtype.isnative)
    text = 40 * voxels + nbytes if enc in ("ascii", "text", "txt") else 0
    return Header(
        shape, dtype.newbyteorder("="), _bound(nbytes, voxels, copies, floats=dtype.kind == "f", extra=text), error
    )


def nrrd_magic(head: bytes) -> bool:
    """Whether a file's first bytes are a NRRD file's (``NRRD000`` and the version).

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return head.startswith(b"NRRD000")


def read_nrrd(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    """A ``.nrrd`` file (attached data) -> ``(volume, meta)``: :func:`read_nrrd_stream` on it.

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted, checked from the header before anything is read.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the header's (whose own spacing is then not checked).

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), onto LPS when ``space directions`` are given (``meta["reoriented"]``).
    meta : dict
        ``format`` ("nrrd"), ``spacing``, ``dtype`` and ``reoriented``.

    Raises
    ------
    VolumeError
        As :func:`read_nrrd_stream`; a header naming detached data files is refused.
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    with open(path, "rb") as fh:
        return read_nrrd_stream(fh, ".nrrd", max_voxels=max_voxels, spacing=spacing)


def read_nrrd_stream(fh, what: str, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None, data_files=None):
    """A NRRD from an open binary stream.  A header naming detached data files needs
    ``data_files(h) -> stream`` that finds them (the slice-stack reader resolves them inside an
    uploaded archive, :mod:`fvr_numba.io.stacks`); without it they are refused — never opened as
    paths.

    Parameters
    ----------
    fh : binary file object
        The header, followed by the data unless they are detached.
    what : str
        The label that starts every message (``".nrrd"``, ``"slice stack (.nhdr)"``).
    max_voxels : int
        The most voxels accepted, checked from the header before anything is read.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the header's (whose own spacing is then not checked).
    data_files : callable, optional
        ``data_files(header_fields) -> binary stream`` of the detached data files, for a
        detached header (which may then end at the end of ``fh``); without it a header naming
        data files is refused, with it one that names none is.

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), onto LPS when ``space directions`` are given (``meta["reoriented"]``).
    meta : dict
        ``format`` ("nrrd"), ``spacing``, ``dtype`` and ``reoriented``.

    Raises
    ------
    VolumeError
        A bad magic line or header, a missing required field, an unsupported type, endianness
        or encoding, not 3D, invalid spacing or space directions (also a sheared grid),
        truncated or corrupt data, or compressed data holding more than the sizes allow.
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    given = spacing
    h = _nrrd_header(fh, what, detached=data_files is not None)
    _required(h, what)
    if "data file" in h or "datafile" in h:
        if data_files is None:
            raise VolumeError(
                f"{what}: detached data files are not supported here; send a single .nrrd, "
                "or an archive (.zip, .tar.gz) holding the .nhdr and its data files"
            )
        fh = data_files(h)
    elif data_files is not None:
        raise VolumeError(f"{what}: a detached header must name its data files (data file: ...)")
    shape, dtype, nbytes = _nrrd_layout(h, max_voxels, what)
    sizes = list(reversed(shape))
    spacing = given if given is not None else _nrrd_spacing(h, what)
    enc = h["encoding"].lower()
    try:
        line_skip = int(h.get("line skip", h.get("lineskip", "0")))
        byte_skip = int(h.get("byte skip", h.get("byteskip", "0")))
    except ValueError:
        raise VolumeError(f"{what}: malformed line/byte skip") from None
    if line_skip < 0 or byte_skip < -1 or line_skip > 1 << 16 or byte_skip > 1 << 30:
        raise VolumeError(f"{what}: invalid line/byte skip")
    for _ in range(line_skip):
        fh.readline(1 << 16)
    if enc == "raw":
        left = _remaining(fh)
        if byte_skip == -1:
            if left is None or left < nbytes:
                raise VolumeError(f"{what}: truncated")
            fh.seek(left - nbytes, os.SEEK_CUR)
            left = nbytes
        elif byte_skip:
            fh.seek(byte_skip, os.SEEK_CUR)
            left = None if left is None else left - byte_skip
        if left is not None and left < nbytes:
            raise VolumeError(
                f"{what}: truncated: header declares sizes {sizes} {dtype} ({nbytes:,} bytes) "
                f"but only {max(left, 0):,} bytes follow"
            )
        buf = _read_into(fh, nbytes, what)
    elif enc in ("gzip", "gz", "bzip2", "bz2"):
        if byte_skip > 0:
            fh.seek(byte_skip, os.SEEK_CUR)
        kind = "gzip" if enc in ("gzip", "gz") else "bzip2"
        buf = _exact_decompressed(fh, kind, nbytes, what)
    elif enc in ("ascii", "text", "txt"):
        limit = max(64, 32 * (nbytes // dtype.itemsize))
        text = fh.read(limit + 1)
        if len(text) > limit:
            raise VolumeError(f"{what}: ascii data larger than the declared sizes allow")
        try:
            vals = np.array(text.split(), dtype=np.float64)
        except ValueError:
            raise VolumeError(f"{what}: ascii data hold non-numbers") from None
        if vals.size != nbytes // dtype.itemsize:
            raise VolumeError(f"{what}: ascii data hold {vals.size} values, sizes need {nbytes // dtype.itemsize}")
        buf = vals.astype(dtype).tobytes()
    else:
        raise VolumeError(f"{what}: unsupported encoding {h['encoding']!r} (raw, gzip, bzip2, ascii)")
    arr = np.frombuffer(buf, dtype=dtype).reshape(shape)
    meta = {"format": "nrrd", "spacing": spacing, "dtype": str(arr.dtype.newbyteorder("=")), "reoriented": ""}
    vecs = _nrrd_vectors(h["space directions"]) if "space directions" in h else None  # checked above
    if vecs is not None and len(vecs[0]) == 3:
        # index axes onto LPS for an anatomical space, else onto the space's own x, y, z
        vecs = np.array(vecs, dtype=np.float64)
        frame = _NRRD_SPACES.get(h.get("space", "").strip().lower(), "LPS")
        arr, steps, meta["reoriented"] = _canonical(arr, np.diag(_TO_LPS[frame]) @ vecs.T, what, "space directions")
        if given is None:
            meta["spacing"] = _spacing(steps, what, "space directions")
    meta["frame"] = "LPS" if vecs is not None and h.get("space", "").strip().lower() in _NRRD_SPACES else None
    return _finish(arr, what), meta
