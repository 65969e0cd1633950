"""Plumbing shared by the readers (private): size and dtype checks before anything is
allocated, bounded reads and decompression, the final volume checks, orientation onto LPS,
header spacing checks; zip archives are :mod:`~fvr_numba.io._zip`'s (re-exported here).

Every failure is a :class:`~fvr_numba.errors.VolumeError` naming the file's problem (``what``
is the reader's label for the file, e.g. ``".nrrd"`` or ``"DICOM .zip"``).
"""

from __future__ import annotations

import bz2
import io
import lzma
import math
import os
import zlib
from dataclasses import dataclass

import numpy as np

from ..errors import VolumeError, VolumeTooLargeError
from ..validate import check_volume
from ._zip import MAX_ZIP_ENTRIES, _zip_entries, name_label, open_zip  # noqa: F401 - re-exported


# ---------------------------------------------------------------------------- what a header says
@dataclass(frozen=True)
class Header:
    """What a volume file's header says before its data are read (each format module's
    ``*_header`` function gives one; :func:`~fvr_numba.io.read_header` and
    :func:`~fvr_numba.io.predict_read_bytes` loop over the format table's rows for it).

    Attributes
    ----------
    shape : tuple of int or None
        The stored (z, y, x) when the header gives it (a reader that reorients the axes onto
        LPS may permute them; the voxel count is the same); None when only reading tells.
    dtype : numpy.dtype or None
        The stored voxel type in native byte order, when the header gives it.
    read_bytes : int
        An upper bound of the bytes reading the file holds at its peak: the data as stored or
        inflated plus every copy the reader makes (byte order, axis order, rescaling, checks).
    error : VolumeError or None
        What the reader will refuse about the data, seen from the header and the file's size
        (a body shorter than the header declares): :func:`~fvr_numba.io.predict_read_bytes`
        raises it, :func:`~fvr_numba.io.read_header` still answers the header's shape.
    """

    shape: tuple[int, int, int] | None
    dtype: np.dtype | None
    read_bytes: int
    error: VolumeError | None = None


def _problem(problems: list | None, exc: VolumeError) -> None:
    """Raise ``exc``, or keep it in ``problems`` when the caller collects them (a header reader)."""
    if problems is None:
        raise exc
    problems.append(exc)


#: Bytes a reader holds besides its arrays (headers, a zip's directory, read buffers).
READ_OVERHEAD = 4 << 20


def _bound(nbytes: int, voxels: int, copies: int, *, floats: bool = True, extra: int = 0) -> int:
    """The peak bound of a reader holding ``copies`` arrays of ``nbytes`` at once, plus the
    finiteness check's boolean arrays (floats), ``extra`` and :data:`READ_OVERHEAD`."""
    return int(copies * nbytes + (2 * voxels if floats else 0) + extra + READ_OVERHEAD)


# ---------------------------------------------------------------------------- limits, sizes, reads
#: Voxel limit when the caller gives none (the service passes FVR_MAX_VOXELS).
DEFAULT_MAX_VOXELS = 1 << 27
_CHUNK = 1 << 20


def _check_shape(shape, dtype: np.dtype, max_voxels: int, what: str) -> int:
    """Validate a declared shape before allocating; returns the byte count it needs."""
    shape = tuple(shape)
    _check_dtype(dtype, what)
    if len(shape) != 3:
        raise VolumeError(f"{what}: expected a 3D volume, the header declares {len(shape)}D shape {shape}")
    if any((not isinstance(n, (int, np.integer))) or n <= 0 for n in shape):
        raise VolumeError(f"{what}: invalid shape {shape} (every size must be a positive integer)")
    count = math.prod(int(n) for n in shape)
    if count > max_voxels:
        raise VolumeTooLargeError(f"{what}: shape {shape} has {count:,} voxels, more than the limit of {max_voxels:,}")
    return count * dtype.itemsize


def _check_dtype(dtype: np.dtype, what: str) -> None:
    if dtype.hasobject:
        raise VolumeError(f"{what}: object arrays (pickles) are not accepted")
    if dtype.fields is not None or dtype.subdtype is not None:
        raise VolumeError(f"{what}: structured dtype {dtype} is not a scalar volume")
    if dtype.kind == "c":
        raise VolumeError(f"{what}: complex dtype {dtype} is not supported; give a real volume")
    if dtype.kind not in "biuf":
        raise VolumeError(f"{what}: dtype {dtype} is not numeric")


def _read_into(fh, nbytes: int, what: str) -> bytearray:
    """Exactly ``nbytes`` from ``fh`` (the caller has checked they may exist)."""
    buf = bytearray(nbytes)
    view = memoryview(buf)
    got = 0
    while got < nbytes:
        n = fh.readinto(view[got : got + _CHUNK])
        if not n:
            raise VolumeError(f"{what}: truncated: expected {nbytes:,} bytes of voxels, found {got:,}")
        got += n
    return buf


def _remaining(fh) -> int | None:
    try:
        pos = fh.tell()
        end = fh.seek(0, os.SEEK_END)
        fh.seek(pos)
        return end - pos
    except (OSError, AttributeError, io.UnsupportedOperation):
        return None


class _Bounded:
    """Decompress a stream (gzip/zlib, bzip2 or lzma/xz, multi-member) but never produce more
    than the caller asks for: ``read(limit)`` is the bound that defuses decompression bombs.
    ``lzma`` takes ``lzma_format`` and ``lzma_filters`` as :class:`lzma.LZMADecompressor` does."""

    def __init__(self, fh, kind: str, what: str, *, lzma_format=None, lzma_filters=None):
        self.fh, self.kind, self.what = fh, kind, what
        self.lzma = (lzma.FORMAT_AUTO if lzma_format is None else lzma_format, lzma_filters)
        self.pending = b""
        self.done = False
        self._new()

    def _new(self):
        if self.kind == "gzip":
            self.d = zlib.decompressobj(wbits=47)
        elif self.kind == "lzma":
            fmt, filters = self.lzma
            self.d = lzma.LZMADecompressor(format=fmt, filters=filters if fmt == lzma.FORMAT_RAW else None)
        else:
            self.d = bz2.BZ2Decompressor()
        self.fed = False

    def _input(self) -> bytes:
        if self.pending:
            data, self.pending = self.pending, b""
            return data
        return self.fh.read(_CHUNK)

    def _piece(self, want: int) -> bytes:
        """At most ``want`` (<= 1 MiB) more bytes; b"" at the end of the stream."""
        while not self.done:
            if self.kind == "gzip":
                data = self.d.unconsumed_tail or self._input()
                if not data:
                    self.done = True
                    break
                piece = self.d.decompress(data, want)
            else:
                data = self._input() if self.d.needs_input else b""
                if self.d.needs_input and not data:
                    self.done = True
                    break
                piece = self.d.decompress(data, max_length=want)
            self.fed = True
            if self.d.eof:
                rest = self.d.unused_data
                if not rest.strip(b"\0"):
                    rest = self.fh.read(_CHUNK)
                    if not rest.strip(b"\0"):
                        self.done = True  # end of the last member (zero padding allowed)
                if not self.done:
                    self._new()
                    self.pending = rest
            if piece:
                return piece
        return b""

    def readinto(self, buf) -> int:
        """Fill ``buf`` (fewer bytes only at the end of the stream); returns how many."""
        view = memoryview(buf).cast("B")
        got = 0
        try:
            while got < len(view):
                piece = self._piece(min(len(view) - got, _CHUNK))
                if not piece:
                    break
                view[got : got + len(piece)] = piece
                got += len(piece)
        except (zlib.error, lzma.LZMAError, OSError, EOFError, ValueError) as exc:
            raise VolumeError(f"{self.what}: corrupt compressed data ({exc})") from None
        return got

    def read(self, limit: int) -> bytes:
        """Up to ``limit`` decompressed bytes (fewer only at the end of the stream)."""
        buf = bytearray(min(limit, _CHUNK))
        out = []
        while limit > 0:
            n = self.readinto(memoryview(buf)[: min(limit, _CHUNK)])
            if not n:
                break
            out.append(bytes(buf[:n]))
            limit -= n
        return b"".join(out)


_BOMB = "the compressed data hold more than the header's shape allows (a decompression bomb?)"


def _exact_decompressed(fh, kind: str, nbytes: int, what: str) -> bytearray:
    """Exactly ``nbytes`` inflated from ``fh`` (into one buffer of that size), and nothing more."""
    stream = _Bounded(fh, kind, what)
    data = bytearray(nbytes)
    got = stream.readinto(data)
    if got < nbytes:
        raise VolumeError(f"{what}: truncated: expected {nbytes:,} bytes of voxels, the compressed data hold {got:,}")
    if stream.read(1):
        raise VolumeError(f"{what}: {_BOMB}")
    return data


def _finish(arr: np.ndarray, what: str) -> np.ndarray:
    """Native byte order, C order, and the core's volume checks as VolumeError."""
    if arr.dtype.byteorder not in ("=", "|"):
        arr = arr.astype(arr.dtype.newbyteorder("="))
    arr = np.ascontiguousarray(arr)
    try:
        check_volume(arr)
    except (TypeError, ValueError) as exc:
        raise VolumeError(f"{what}: {exc}") from None
    return arr


# ---------------------------------------------------------------------------- orientation, spacing
#: Largest |cosine| between two index axes' directions still taken as perpendicular.
SHEAR_TOL = 1e-3


def _check_perpendicular(unit: np.ndarray, what: str, source: str) -> None:
    """Refuse a sheared grid: the unit axis vectors (columns of ``unit``) must be perpendicular
    (a gantry tilt, say, cannot be rendered without resampling)."""
    cos = np.abs(unit.T @ unit - np.eye(unit.shape[1]))
    if cos.max() > SHEAR_TOL:
        angle = math.degrees(math.asin(min(1.0, float(cos.max()))))
        raise VolumeError(
            f"{what}: the {source} axes are not perpendicular (sheared by {angle:.2f} degrees, "
            f"e.g. a gantry tilt); resample the volume to a rectangular grid first"
        )


def _canonical(arr: np.ndarray, directions, what: str, source: str):
    """Reorder and flip the axes of ``arr`` (z, y, x memory order) so that its index axes x, y, z
    run along +x, +y, +z of the physical frame ``directions`` is given in (LPS for patients).

    ``directions[:, i]`` is the physical step of index axis i (i = x, y, z; the NIfTI affine's
    first three columns).  Each index axis goes to the physical axis it is closest to (greatest
    component first), so a volume stored flipped or in another axis order -- radiological LAS,
    LPS, sagittal slices -- comes out in one right-handed voxel frame and is never rendered as
    its mirror image.  An oblique but rectangular grid keeps its (rigid) rotation; a sheared
    grid is refused.  Returns (array, (dz, dy, dx) step lengths, label), the label saying what
    was done ("" when nothing)."""
    D = np.asarray(directions, dtype=np.float64)
    lengths = np.linalg.norm(D, axis=0)
    if not np.all(np.isfinite(D)) or np.any(lengths <= 0):
        raise VolumeError(f"{what}: {source} has a zero or non-finite axis: {D.T.tolist()}")
    unit = D / lengths
    _check_perpendicular(unit, what, source)
    target = [-1, -1, -1]  # physical axis of each index axis
    free = [0, 1, 2]
    for i in sorted(range(3), key=lambda k: -np.abs(unit[:, k]).max()):
        p = max(free, key=lambda q: abs(unit[q, i]))
        target[i] = p
        free.remove(p)
    xyz = arr.transpose(2, 1, 0)  # index order x, y, z
    perm = [target.index(p) for p in range(3)]  # index axis that lands on physical axis p
    out = xyz.transpose(perm)
    flips = [p for p in range(3) if unit[p, perm[p]] < 0]
    for p in flips:
        out = np.flip(out, axis=p)
    steps = lengths[perm]  # along the new x, y, z
    done = []
    if perm != [0, 1, 2]:
        done.append("axes " + "".join("xyz"[i] for i in perm) + " -> xyz")
    if flips:
        done.append("flipped " + ", ".join("xyz"[p] for p in flips))
    return np.ascontiguousarray(out.transpose(2, 1, 0)), (steps[2], steps[1], steps[0]), "; ".join(done)


#: x, y, z sign of each anatomical frame relative to LPS (DICOM's patient frame, the one the
#: readers return): NIfTI's world is RAS; NRRD names its space.
_TO_LPS = {"RAS": (-1.0, -1.0, 1.0), "LAS": (1.0, -1.0, 1.0), "LPS": (1.0, 1.0, 1.0)}


def _spacing(values, what: str, source: str = "spacing") -> tuple[float, float, float]:
    """A header's (dz, dy, dx): refuses zero, negative or non-finite values with a clear message."""
    try:
        sp = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise VolumeError(f"{what}: malformed {source} {values!r}") from None
    if len(sp) != 3:
        raise VolumeError(f"{what}: {source} needs 3 values for a 3D volume, got {len(sp)}")
    bad = [v for v in sp if not (math.isfinite(v) and v > 0)]
    if bad:
        shown = ", ".join(f"{v:g}" for v in sp)
        raise VolumeError(
            f"{what}: invalid voxel spacing ({shown}) from {source}: every spacing must be a "
            f"positive number; override it with spacing=z,y,x if the header is wrong"
        )
    return sp
