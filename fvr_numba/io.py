"""Volume readers: ``.npy``, ``.npz``, ``.nrrd``, ``.raw``, ``.nii``/``.nii.gz``, ``.mrc``,
a DICOM series uploaded as a ``.zip`` of slices, and slice stacks (archives of image or raw
slices, detached NRRD headers, multi-page TIFF: :mod:`fvr_numba.stacks`).

Every reader returns ``(volume, meta)``: a 3D numpy array in memory order (z, y, x) and a dict
with ``format``, ``spacing`` (dz, dy, dx) and ``dtype`` (the file's own dtype).  A header that
states the voxel axes' directions (NIfTI sform/qform, NRRD ``space directions``, DICOM
ImageOrientationPatient, MRC MAPC/MAPR/MAPS) has the array reordered and flipped so its axes
run along +x, +y, +z of one patient frame, DICOM's LPS (x to the patient's left, y posterior,
z superior; NIfTI's RAS and the other NRRD spaces are converted) (:func:`_canonical`;
``meta["reoriented"]`` says what was done, ``meta["frame"]`` is ``"LPS"`` for them and None for
volumes without a patient frame): a volume stored radiologically, sagittally or in
another container is then never rendered as its mirror image, and the same scan gives the
same views from DICOM, NIfTI or NRRD.  Spacing comes
from the header (NRRD ``spacings``/``space directions``, NIfTI ``pixdim`` in mm, MRC voxel size,
DICOM ``PixelSpacing`` and the slice positions); a header whose spacing is zero, negative or not
a number is refused (:class:`VolumeError`) rather than silently replaced by 1.

The readers are written for untrusted input (the HTTP service feeds them uploads):

* sizes are checked *before* anything is allocated: a header that claims a huge shape over a
  tiny body is reported as truncated, a shape over ``max_voxels`` as too large;
* pickles are never loaded (``.npy`` object arrays are refused from the header alone);
* compressed data (``.nrrd`` gzip/bzip2, ``.nii.gz``, ``.npz`` members) is decompressed with a
  bound: reading stops once the output reaches what the header's shape allows;
* every problem raises :class:`VolumeError` (a ``ValueError``) with a message naming the file's
  problem; :class:`UnsupportedFormatError` and :class:`VolumeTooLargeError` are subclasses the
  service maps to 415 and 413.

File names are only ever used to pick a reader by their suffix, never as paths.
"""
from __future__ import annotations

import bz2
import io
import math
import os
import re
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

#: Voxel limit when the caller gives none (the service passes FVR_MAX_VOXELS).
DEFAULT_MAX_VOXELS = 1 << 27
#: Formats that :func:`read_volume` knows, by the name the service and the CLI use.
FORMATS = ("npy", "npz", "nrrd", "raw", "nii", "nii.gz", "mrc", "dicom", "stack", "tiff", "atlas")
_CHUNK = 1 << 20


class VolumeError(ValueError):
    """The file is not a usable 3D volume (corrupt, truncated, wrong shape or dtype)."""


class UnsupportedFormatError(VolumeError):
    """The file's format is not one we read (or its optional reader is not installed)."""


class VolumeTooLargeError(VolumeError):
    """The volume has more voxels than allowed."""


# ---------------------------------------------------------------------------- helpers
def parse_shape(text) -> tuple[int, int, int]:
    """``"93,64,64"`` (or ``93x64x64``) -> (93, 64, 64): a (z, y, x) shape of positive ints."""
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
    """A raw file's dtype from its name (``uint16``, ``float32``, ...) and byte order."""
    key = str(name).strip().lower()
    if key not in _RAW_DTYPES:
        raise VolumeError(f"dtype must be one of {sorted(k for k in _RAW_DTYPES if len(k) > 2)}, got {name!r}")
    if byteorder not in ("little", "big"):
        raise VolumeError(f"byteorder must be 'little' or 'big', got {byteorder!r}")
    return np.dtype(("<" if byteorder == "little" else ">") + _RAW_DTYPES[key])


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
        raise VolumeTooLargeError(
            f"{what}: shape {shape} has {count:,} voxels, more than the limit of {max_voxels:,}"
        )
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
        n = fh.readinto(view[got:got + _CHUNK])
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
    """Decompress a stream (gzip/zlib or bzip2, multi-member) but never produce more than the
    caller asks for: ``read(limit)`` is the bound that defuses decompression bombs."""

    def __init__(self, fh, kind: str, what: str):
        self.fh, self.kind, self.what = fh, kind, what
        self.pending = b""
        self.done = False
        self._new()

    def _new(self):
        self.d = zlib.decompressobj(wbits=47) if self.kind == "gzip" else bz2.BZ2Decompressor()
        self.fed = False

    def _input(self) -> bytes:
        if self.pending:
            data, self.pending = self.pending, b""
            return data
        return self.fh.read(_CHUNK)

    def read(self, limit: int) -> bytes:
        """Up to ``limit`` decompressed bytes (fewer only at the end of the stream)."""
        out = bytearray()
        try:
            while len(out) < limit and not self.done:
                want = limit - len(out)
                if self.kind == "gzip":
                    data = self.d.unconsumed_tail or self._input()
                    if not data:
                        self.done = True
                        break
                    out += self.d.decompress(data, want)
                    self.fed = True
                else:
                    data = self._input() if self.d.needs_input else b""
                    if self.d.needs_input and not data:
                        self.done = True
                        break
                    out += self.d.decompress(data, max_length=want)
                    self.fed = True
                if self.d.eof:
                    rest = self.d.unused_data
                    if not rest.strip(b"\0"):
                        rest = self.fh.read(_CHUNK)
                        if not rest.strip(b"\0"):
                            self.done = True  # end of the last member (zero padding allowed)
                            break
                    self._new()
                    self.pending = rest
        except (zlib.error, OSError, EOFError, ValueError) as exc:
            raise VolumeError(f"{self.what}: corrupt compressed data ({exc})") from None
        return bytes(out)


_BOMB = "the compressed data hold more than the header's shape allows (a decompression bomb?)"


def _exact_decompressed(fh, kind: str, nbytes: int, what: str) -> bytes:
    stream = _Bounded(fh, kind, what)
    data = stream.read(nbytes)
    if len(data) < nbytes:
        raise VolumeError(f"{what}: truncated: expected {nbytes:,} bytes of voxels, the compressed data hold {len(data):,}")
    if stream.read(1):
        raise VolumeError(f"{what}: {_BOMB}")
    return data


def _finish(arr: np.ndarray, what: str) -> np.ndarray:
    """Native byte order, C order, and the core's volume checks as VolumeError."""
    from .validate import check_volume

    if arr.dtype.byteorder not in ("=", "|"):
        arr = arr.astype(arr.dtype.newbyteorder("="))
    arr = np.ascontiguousarray(arr)
    try:
        check_volume(arr)
    except (TypeError, ValueError) as exc:
        raise VolumeError(f"{what}: {exc}") from None
    return arr


#: Largest |cosine| between two index axes' directions still taken as perpendicular.
SHEAR_TOL = 1e-3


def _check_perpendicular(unit: np.ndarray, what: str, source: str) -> None:
    """Refuse a sheared grid: the unit axis vectors (columns of ``unit``) must be perpendicular
    (a gantry tilt, say, cannot be rendered without resampling)."""
    cos = np.abs(unit.T @ unit - np.eye(unit.shape[1]))
    if cos.max() > SHEAR_TOL:
        angle = math.degrees(math.asin(min(1.0, float(cos.max()))))
        raise VolumeError(f"{what}: the {source} axes are not perpendicular (sheared by {angle:.2f} degrees, "
                          f"e.g. a gantry tilt); resample the volume to a rectangular grid first")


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
_NRRD_SPACES = {"right-anterior-superior": "RAS", "ras": "RAS", "left-anterior-superior": "LAS", "las": "LAS",
                "left-posterior-superior": "LPS", "lps": "LPS"}


def parse_spacing(text) -> tuple[float, float, float]:
    """``"2,1,1"`` (or a sequence) -> (dz, dy, dx): three finite positive numbers (mm)."""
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
        raise VolumeError(f"{what}: invalid voxel spacing ({shown}) from {source}: every spacing must be a "
                          f"positive number; override it with spacing=z,y,x if the header is wrong")
    return sp


# ---------------------------------------------------------------------------- .npy / .npz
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
    except (ValueError, SyntaxError, TypeError, EOFError, KeyError, struct.error, OSError, ImportError,
            AttributeError) as exc:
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
    what = ".npy"
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        arr = _read_npy_stream(fh, size, max_voxels, what)
    return _finish(arr, what), {"format": "npy", "spacing": (1.0, 1.0, 1.0), "dtype": str(arr.dtype)}


def read_npz(path, *, array: str | None = None, max_voxels: int = DEFAULT_MAX_VOXELS):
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
    return _finish(arr, what), {"format": "npz", "spacing": (1.0, 1.0, 1.0), "dtype": str(arr.dtype),
                                "array": info.filename[:-4]}


# ---------------------------------------------------------------------------- .nrrd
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
            raise VolumeError(f"{what}: space directions must give a vector for each of the 3 axes, "
                              f"got {h['space directions'][:80]!r}")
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


def read_nrrd(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    with open(path, "rb") as fh:
        return read_nrrd_stream(fh, ".nrrd", max_voxels=max_voxels, spacing=spacing)


def read_nrrd_stream(fh, what: str, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None, data_files=None):
    """A NRRD from an open binary stream.  A header naming detached data files needs
    ``data_files(h) -> stream`` that finds them (the slice-stack reader resolves them inside an
    uploaded archive, :mod:`fvr_numba.stacks`); without it they are refused — never opened as
    paths."""
    given = spacing
    h = _nrrd_header(fh, what, detached=data_files is not None)
    for key in ("type", "dimension", "sizes", "encoding"):
        if key not in h:
            raise VolumeError(f"{what}: header lacks the required field {key!r}")
    if "data file" in h or "datafile" in h:
        if data_files is None:
            raise VolumeError(f"{what}: detached data files are not supported here; send a single .nrrd, "
                              "or an archive (.zip, .tar.gz) holding the .nhdr and its data files")
        fh = data_files(h)
    elif data_files is not None:
        raise VolumeError(f"{what}: a detached header must name its data files (data file: ...)")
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
    nbytes = _check_shape(shape, dtype, max_voxels, what)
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


# ---------------------------------------------------------------------------- .raw
def read_raw(path, *, shape, dtype="uint16", byteorder: str = "little", max_voxels: int = DEFAULT_MAX_VOXELS):
    what = ".raw"
    if shape is None:
        raise VolumeError(f"{what}: a raw file needs shape=z,y,x (and dtype, byteorder)")
    shape = parse_shape(shape)
    dt = parse_dtype(dtype, byteorder)
    nbytes = _check_shape(shape, dt, max_voxels, what)
    size = os.path.getsize(path)
    if size != nbytes:
        raise VolumeError(
            f"{what}: file has {size:,} bytes but shape {shape} of {dt.name} ({byteorder}-endian) "
            f"needs exactly {nbytes:,}"
        )
    with open(path, "rb") as fh:
        buf = _read_into(fh, nbytes, what)
    arr = np.frombuffer(buf, dtype=dt).reshape(shape)
    return _finish(arr, what), {"format": "raw", "spacing": (1.0, 1.0, 1.0), "dtype": dt.name}


# ---------------------------------------------------------------------------- NIfTI
def _nifti_header_info(head: bytes, what: str):
    """(header class, image class, vox_offset, nbytes) from the first bytes of a NIfTI file."""
    try:
        import nibabel as nib
    except ImportError:
        raise UnsupportedFormatError("NIfTI needs the optional extra: pip install 'fvr-numba[nifti]'") from None
    if len(head) >= 348 and head[344:348] in (b"n+1\0",):
        hcls, icls, hsize = nib.Nifti1Header, nib.Nifti1Image, 348
    elif len(head) >= 540 and head[4:12] == b"n+2\0\r\n\x1a\n":
        hcls, icls, hsize = nib.Nifti2Header, nib.Nifti2Image, 540
    elif len(head) >= 348 and head[344:348] == b"ni1\0":
        raise VolumeError(f"{what}: a .hdr/.img NIfTI pair is not supported; send a single .nii")
    else:
        raise VolumeError(f"{what}: not a NIfTI-1/2 single file (bad magic or truncated header)")
    try:
        # nibabel's check silently turns zero/negative pixdim into 1/abs: read them unchecked first
        raw = hcls.from_fileobj(io.BytesIO(head[:hsize]), check=False)
        pixdim = [float(v) for v in raw["pixdim"][1:4]]
        units = int(raw["xyzt_units"]) & 0x07
        hdr = hcls.from_fileobj(io.BytesIO(head[:hsize]), check=True)
        shape = tuple(int(n) for n in hdr.get_data_shape())
        dtype = np.dtype(hdr.get_data_dtype())
        vox_offset = int(hdr["vox_offset"])
    except Exception as exc:  # nibabel raises many types for bad headers
        raise VolumeError(f"{what}: invalid NIfTI header ({exc})") from None
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    return hcls, icls, vox_offset, shape, dtype, (pixdim, units)


#: NIfTI xyzt_units spatial codes -> millimetres per unit (0 = unknown: taken as mm)
_NIFTI_MM = {0: 1.0, 1: 1000.0, 2: 1.0, 3: 1e-3}


def _nifti_spacing(pixdim, units, what):
    """(dz, dy, dx) in mm from pixdim[1:4] (x, y, z) and the spatial unit code."""
    if len(pixdim) < 3:
        raise VolumeError(f"{what}: the header lacks pixdim for 3 axes")
    sp = _spacing(pixdim[:3][::-1], what, "pixdim")
    k = _NIFTI_MM.get(units, 1.0)
    return tuple(v * k for v in sp)


def read_nifti(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    what = ".nii"
    given = spacing
    with open(path, "rb") as fh:
        magic = fh.read(2)
        fh.seek(0)
        gz = magic == b"\x1f\x8b"
        if gz:
            what = ".nii.gz"
            stream = _Bounded(fh, "gzip", what)
            head = stream.read(540)
        else:
            stream = None
            head = fh.read(540)
        _, icls, vox_offset, shape, dtype, (pixdim, units) = _nifti_header_info(head, what)
        if len(shape) != 3:
            raise VolumeError(f"{what}: expected a 3D volume, the header declares shape {shape}")
        nbytes = _check_shape(shape, dtype, max_voxels, what)
        if vox_offset < len(head) and vox_offset < 348 or vox_offset > 1 << 24:
            raise VolumeError(f"{what}: invalid vox_offset {vox_offset}")
        total = vox_offset + nbytes
        if gz:
            rest = stream.read(total - len(head)) if total > len(head) else b""
            data = (head + rest)[:total]
            if len(data) == total and len(head) <= total and stream.read(1):
                raise VolumeError(f"{what}: {_BOMB}")
        else:
            size = os.fstat(fh.fileno()).st_size
            if size < total:
                raise VolumeError(
                    f"{what}: truncated: header declares shape {shape} {dtype} ({nbytes:,} bytes at "
                    f"offset {vox_offset}) but the file has {size:,} bytes"
                )
            fh.seek(0)
            data = bytes(_read_into(fh, total, what))
        if len(data) < total:
            raise VolumeError(f"{what}: truncated: expected {total:,} bytes, the file holds {len(data):,}")
    if spacing is None:
        spacing = _nifti_spacing(pixdim, units, what)
    try:
        img = icls.from_bytes(data)
        arr = np.asanyarray(img.dataobj)
    except Exception as exc:
        raise VolumeError(f"{what}: unreadable NIfTI data ({exc})") from None
    while arr.ndim > 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 3:
        raise VolumeError(f"{what}: expected a 3D volume, got shape {arr.shape}")
    arr = np.asarray(arr).transpose(2, 1, 0)  # nibabel gives (x, y, z)
    meta = {"format": "nii.gz" if gz else "nii", "spacing": spacing, "dtype": str(dtype.newbyteorder("=")),
            "reoriented": ""}
    hdr = img.header
    if int(hdr["sform_code"]) > 0 or int(hdr["qform_code"]) > 0:
        # the voxel-to-world affine is given (sform preferred, as nibabel does; its world is
        # RAS): voxels in LPS order; without either code the NIfTI standard's i * pixdim frame
        # is taken as is
        D = np.diag(_TO_LPS["RAS"]) @ img.affine[:3, :3]
        arr, steps, meta["reoriented"] = _canonical(arr, D, what, "affine")
        if given is None:
            meta["spacing"] = tuple(v * _NIFTI_MM.get(units, 1.0) for v in _spacing(steps, what, "affine"))
    meta["frame"] = "LPS" if int(hdr["sform_code"]) > 0 or int(hdr["qform_code"]) > 0 else None
    return _finish(arr, what), meta


# ---------------------------------------------------------------------------- MRC
_MRC_MODES = {0: "i1", 1: "i2", 2: "f4", 6: "u2", 12: "f2"}


def read_mrc(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    what = ".mrc"
    try:
        from mrcfile.mrcinterpreter import MrcInterpreter
    except ImportError:
        raise UnsupportedFormatError("MRC needs the optional extra: pip install 'fvr-numba[mrc]'") from None
    with open(path, "rb") as fh:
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
            raise VolumeError(
                f"{what}: truncated: header declares {nx}x{ny}x{nz} mode {mode} ({nbytes:,} bytes) "
                f"but the file has {size:,} bytes"
            )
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


# ---------------------------------------------------------------------------- DICOM series (.zip)
#: Most entries a zip may list (read from its end record before the central directory is parsed).
MAX_ZIP_ENTRIES = 20000
#: Header bytes allowed for a whole series on top of its pixels (4 bytes a voxel) when inflating.
_DICOM_HEADER_BYTES = 32 << 20
_DICOM_SKIP = ("__macosx/", "dicomdir")
#: Tolerances: relative slice/pixel spacing, direction cosines, and the sine of a tilt angle.
DICOM_SPACING_TOL = 1e-2
DICOM_TILT_TOL = 1e-2


def _zip_entries(fh, what: str) -> int:
    """The entry count from a zip's end record, before zipfile parses (and allocates) the
    whole central directory."""
    try:
        end = zipfile._EndRecData(fh)  # handles zip64; private but stable since Python 2
    except AttributeError:  # pragma: no cover - a future Python without it: zipfile still bounds
        return 0
    except (OSError, struct.error, ValueError):
        end = None
    if not end:
        raise VolumeError(f"{what}: not a valid zip archive (no end of central directory)")
    return int(end[zipfile._ECD_ENTRIES_TOTAL])


def open_zip(fh, what: str) -> zipfile.ZipFile:
    """A zip archive opened for reading, its entry count bounded first (:data:`MAX_ZIP_ENTRIES`);
    every failure a :class:`VolumeError`."""
    entries = _zip_entries(fh, what)
    if entries > MAX_ZIP_ENTRIES:
        raise VolumeError(f"{what}: the archive lists {entries:,} entries, more than {MAX_ZIP_ENTRIES:,}")
    fh.seek(0)
    try:
        return zipfile.ZipFile(fh)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError) as exc:
        raise VolumeError(f"{what}: not a valid zip archive ({exc})") from None


def name_label(name: str) -> str:
    """An archive member's name made safe to show in a message (it is never used as a path)."""
    base = re.split(r"[\\/]", name.rstrip("/"))[-1]
    base = "".join(ch for ch in base if ch.isprintable())[:60]
    return repr(base or "?")


def _member_label(info) -> str:
    return name_label(info.filename)


def _dicom_floats(ds, keyword: str, n: int, label: str, what: str):
    try:
        value = ds.get(keyword)
        if value is None or value == "":
            return None
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            value = [value]
        vals = [float(v) for v in value]
    except (TypeError, ValueError, AttributeError, KeyError):
        raise VolumeError(f"{what}: slice {label}: malformed {keyword} {str(value)[:60]!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise VolumeError(f"{what}: slice {label}: {keyword} needs {n} finite numbers, got {str(value)[:60]!r}")
    return vals


def _dicom_slice(ds, label: str, what: str) -> dict:
    """The geometry and pixel layout of one slice, checked; its pixels are decoded later."""
    try:
        rows, cols = int(ds.Rows), int(ds.Columns)
    except (AttributeError, TypeError, ValueError):
        raise VolumeError(f"{what}: slice {label}: missing or malformed Rows/Columns") from None
    if rows <= 0 or cols <= 0:
        raise VolumeError(f"{what}: slice {label}: invalid size {rows}x{cols}")
    spp = int(ds.get("SamplesPerPixel", 1) or 1)
    if spp != 1:
        raise VolumeError(f"{what}: slice {label}: {spp} samples per pixel (colour); only greyscale series are volumes")
    frames = ds.get("NumberOfFrames", 1)
    try:
        frames = int(frames or 1)
    except (TypeError, ValueError):
        frames = 1
    if frames != 1:
        raise VolumeError(f"{what}: slice {label}: a multi-frame image ({frames} frames); upload a series of single-frame slices")
    ipp = _dicom_floats(ds, "ImagePositionPatient", 3, label, what)
    iop = _dicom_floats(ds, "ImageOrientationPatient", 6, label, what)
    ps = _dicom_floats(ds, "PixelSpacing", 2, label, what)
    if ipp is None or iop is None:
        raise VolumeError(f"{what}: slice {label} lacks ImagePositionPatient/ImageOrientationPatient, "
                          f"so the slices cannot be ordered in space")
    if ps is None:
        raise VolumeError(f"{what}: slice {label} lacks PixelSpacing")
    if not all(v > 0 for v in ps):
        raise VolumeError(f"{what}: slice {label}: PixelSpacing {ps[0]:g}\\{ps[1]:g} must be positive")
    tilt = _dicom_floats(ds, "GantryDetectorTilt", 1, label, what)
    if tilt is not None and abs(tilt[0]) > 1e-3:
        raise VolumeError(f"{what}: slice {label}: gantry tilt of {tilt[0]:g} degrees; a tilted series is a "
                          f"sheared grid: resample it to a rectangular grid first")
    slope = _dicom_floats(ds, "RescaleSlope", 1, label, what)
    intercept = _dicom_floats(ds, "RescaleIntercept", 1, label, what)
    slope = 1.0 if slope is None else slope[0]
    intercept = 0.0 if intercept is None else intercept[0]
    if slope == 0:
        raise VolumeError(f"{what}: slice {label}: RescaleSlope is 0")
    return {"ds": ds, "label": label, "size": (rows, cols), "ipp": np.array(ipp), "iop": np.array(iop),
            "ps": (ps[0], ps[1]), "slope": slope, "intercept": intercept,
            "series": str(ds.get("SeriesInstanceUID", "")), "number": ds.get("InstanceNumber")}


def _dicom_geometry(slices: list, what: str):
    """Sort the slices along the slice normal; returns (order, (dz, dy, dx), LPS directions of
    the index axes x, y, z as columns)."""
    sizes = sorted({s["size"] for s in slices})
    if len(sizes) > 1:
        shown = ", ".join(f"{r}x{c}" for r, c in sizes[:4])
        raise VolumeError(f"{what}: slices of different sizes ({shown} rows x columns): not one volume")
    iop = slices[0]["iop"]
    r, c = iop[:3], iop[3:]
    nr, nc = float(np.linalg.norm(r)), float(np.linalg.norm(c))
    if not (abs(nr - 1) < 1e-2 and abs(nc - 1) < 1e-2):
        raise VolumeError(f"{what}: ImageOrientationPatient {list(iop)} is not two unit vectors")
    r, c = r / nr, c / nc
    if abs(float(r @ c)) > 1e-3:
        angle = 90.0 - math.degrees(math.acos(max(-1.0, min(1.0, abs(float(r @ c))))))
        raise VolumeError(f"{what}: ImageOrientationPatient rows and columns are not perpendicular "
                          f"(off by {angle:.2f} degrees): a sheared image grid")
    for s in slices[1:]:
        if np.abs(s["iop"] - iop).max() > 1e-3:
            raise VolumeError(f"{what}: slice {s['label']} has a different ImageOrientationPatient "
                              f"({list(s['iop'])} vs {list(iop)}): not one volume")
    ps0 = slices[0]["ps"]
    for s in slices[1:]:
        if any(abs(a - b) > DICOM_SPACING_TOL * b for a, b in zip(s["ps"], ps0)):
            raise VolumeError(f"{what}: slice {s['label']} has PixelSpacing {s['ps']} but the others {ps0}")
    normal = np.cross(r, c)
    pos = np.array([s["ipp"] for s in slices])
    depth = pos @ normal
    order = np.argsort(depth, kind="stable")
    depth, pos = depth[order], pos[order]
    steps = np.diff(depth)
    if steps.min() <= 1e-4 * max(1.0, float(np.abs(depth).max())):
        k = int(np.argmin(steps))
        raise VolumeError(f"{what}: slices {slices[order[k]]['label']} and {slices[order[k + 1]]['label']} lie at the "
                          f"same position ({depth[k]:.4g} mm along the slice normal): duplicates or several series")
    dz = float(np.median(steps))
    if np.abs(steps - dz).max() > DICOM_SPACING_TOL * dz + 1e-3:
        raise VolumeError(f"{what}: non-uniform slice spacing (steps from {steps.min():.4g} to {steps.max():.4g} mm "
                          f"along the slice normal; missing slices?): resample to a uniform grid first")
    moves = np.diff(pos, axis=0)
    lateral = np.linalg.norm(moves - np.outer(moves @ normal, normal), axis=1)
    if lateral.max() > DICOM_TILT_TOL * dz + 1e-3:
        angle = math.degrees(math.atan2(float(lateral.max()), dz))
        raise VolumeError(f"{what}: the slice positions step {angle:.2f} degrees off the slice normal (a gantry "
                          f"tilt): a sheared grid; resample it to a rectangular grid first")
    dy, dx = ps0  # PixelSpacing is (between rows, between columns)
    # the patient-frame (LPS) step of each index axis: x along a row, y down the columns, z
    # along the normal (in the sorted order)
    directions = np.column_stack([r * dx, c * dy, normal * dz])
    return order, _spacing((dz, dy, dx), what, "PixelSpacing and the slice positions"), directions


def read_dicom_zip(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, max_bytes: int | None = None, spacing=None):
    """A DICOM series uploaded as a ``.zip`` of single-frame slices -> ``(volume, meta)``.

    Slices are sorted by ImagePositionPatient projected on the slice normal (the cross product of
    ImageOrientationPatient's row and column directions); the spacing is (the uniform step
    between positions, PixelSpacing's row spacing, its column spacing) in mm; values are
    ``stored * RescaleSlope + RescaleIntercept`` (Hounsfield units for CT), int16 when that is
    exact, else float32.  The stacked axes (2 along the rows' direction, 1 along the columns',
    0 along the normal) are then put onto LPS by nearest axes (an axial series stays as stored;
    ``meta["reoriented"]``).  Directories and members that are not DICOM images (no ``DICM``
    preamble, ``DICOMDIR``, reports without pixels) are ignored; member names are never paths.

    The archive is bounded before anything is inflated: at most :data:`MAX_ZIP_ENTRIES` entries;
    of a member that is not DICOM only its first 132 bytes are ever inflated; the DICOM members'
    declared sizes must add up to at most ``max_bytes`` (default: 4 bytes per allowed voxel plus
    32 MiB of headers), checked before each is inflated, and zipfile never inflates a member past
    its declared size, so a zip bomb ends there; the slices' voxels are counted as they come.
    """
    what = "DICOM .zip"
    try:
        import pydicom
    except ImportError:
        raise UnsupportedFormatError("DICOM needs the optional extra: pip install 'fvr-numba[dicom]'") from None
    import warnings

    with open(path, "rb") as fh:
        zf = open_zip(fh, what)
        with zf:
            members = []
            for info in zf.infolist():
                low = info.filename.replace("\\", "/").lower()
                base = low.rstrip("/").rsplit("/", 1)[-1]
                if info.is_dir() or info.file_size == 0 or base.startswith("._") or base == "dicomdir" \
                        or any(part + "/" in _DICOM_SKIP for part in low.split("/")[:-1]):
                    continue
                members.append(info)
            if not members:
                raise VolumeError(f"{what}: the archive holds no files (a DICOM series is a .zip of its slice files)")
            if max_bytes is None:
                max_bytes = 4 * int(max_voxels) + _DICOM_HEADER_BYTES
            slices, skipped, kept, voxels = [], 0, 0, 0
            for info in members:
                label = _member_label(info)
                if info.flag_bits & 0x1:
                    raise VolumeError(f"{what}: member {label} is encrypted")
                try:
                    with zf.open(info) as mf:
                        head = mf.read(132)
                        preamble = head[128:132] == b"DICM"
                        if not preamble and head[:2] not in (b"\x08\x00", b"\x02\x00"):
                            skipped += 1  # not DICOM (a readme, a thumbnail, ...): never inflated further
                            continue
                        # what is kept is bounded by the members' declared sizes, checked before
                        # inflating (zipfile never yields more than a member declares)
                        kept += int(info.file_size)
                        if kept > max_bytes:
                            raise VolumeTooLargeError(
                                f"{what}: the DICOM members inflate to more than {max_bytes:,} bytes, the limit "
                                f"for {max_voxels:,} voxels (FVR_MAX_VOXELS; a decompression bomb?)")
                        data = head + mf.read(info.file_size + 1 - len(head))
                except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, ValueError) as exc:
                    if isinstance(exc, VolumeError):
                        raise
                    raise VolumeError(f"{what}: corrupt archive member {label} ({exc})") from None
                if len(data) != info.file_size:
                    raise VolumeError(f"{what}: member {label} holds more or fewer bytes than its header says")
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        ds = pydicom.dcmread(io.BytesIO(data), force=not preamble)
                except Exception as exc:  # pydicom raises many types for bad files (InvalidDicomError, ...)
                    if not preamble:
                        skipped += 1
                        continue
                    raise VolumeError(f"{what}: member {label} is not a readable DICOM file ({exc})") from None
                del data
                if "PixelData" not in ds:
                    skipped += 1  # DICOMDIR, structured reports, presentation states
                    continue
                sl = _dicom_slice(ds, label, what)
                voxels += sl["size"][0] * sl["size"][1]
                if voxels > max_voxels:
                    raise VolumeTooLargeError(f"{what}: the slices hold more than the limit of {max_voxels:,} voxels")
                slices.append(sl)
    if not slices:
        raise VolumeError(f"{what}: the archive holds no DICOM image slices ({skipped} other file(s))")
    series = {s["series"] for s in slices}
    if len(series) > 1:
        raise VolumeError(f"{what}: the archive holds {len(series)} series (SeriesInstanceUID); upload one at a time")
    if len(slices) < 2:
        raise VolumeError(f"{what}: a volume needs at least 2 slices, the archive holds {len(slices)}")
    rows, cols = slices[0]["size"]
    _check_shape((len(slices), rows, cols), np.dtype("f4"), max_voxels, what)
    order, _, directions = _dicom_geometry(slices, what)
    modality = str(slices[0]["ds"].get("Modality", ""))[:16]
    # integer rescale of (at most) 16-bit pixels stays integer (int16 when it fits: CT in HU)
    integral = all(float(s["slope"]).is_integer() and float(s["intercept"]).is_integer()
                   and int(s["ds"].get("BitsAllocated", 16) or 16) <= 16 for s in slices)
    out = np.empty((len(slices), rows, cols), dtype=np.float32 if not integral else np.int32)
    for k, i in enumerate(order):
        s = slices[i]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                px = s["ds"].pixel_array
        except Exception as exc:
            ts = getattr(getattr(s["ds"], "file_meta", None), "TransferSyntaxUID", None)
            hint = f" (transfer syntax {ts.name}; decompress the series first)" if ts is not None and ts.is_compressed else ""
            raise VolumeError(f"{what}: slice {s['label']}: cannot decode the pixels{hint}: {exc}") from None
        if px.shape != (rows, cols):
            raise VolumeError(f"{what}: slice {s['label']}: pixel data of shape {px.shape}, expected {(rows, cols)}")
        if integral:
            out[k] = px.astype(np.int64) * int(s["slope"]) + int(s["intercept"])
        else:
            out[k] = px.astype(np.float64) * s["slope"] + s["intercept"]
        s["ds"] = None  # free the slice's bytes as we go
    if integral:
        lo, hi = (int(out.min()), int(out.max())) if out.size else (0, 0)
        out = out.astype(np.int16 if -32768 <= lo and hi <= 32767 else np.int32)
    # onto LPS by nearest axes: an axial series stays as it is, sagittal and coronal ones are
    # turned so every series of a patient gives the same views
    out, steps, reoriented = _canonical(out, directions, what, "ImageOrientationPatient")
    meta = {"format": "dicom", "spacing": spacing if spacing is not None else _spacing(steps, what, "PixelSpacing"),
            "dtype": str(out.dtype), "slices": len(slices), "skipped": skipped, "modality": modality,
            "reoriented": reoriented}
    meta["frame"] = "LPS"
    return _finish(out, what), meta


# ---------------------------------------------------------------------------- dispatch
def detect_format(name: str | None, head: bytes = b"") -> str:
    """The format from a file name's suffix, else from the first bytes; raises
    :class:`UnsupportedFormatError`.  The name is only matched, never used as a path."""
    from .stacks import ARCHIVE_SUFFIXES

    n = (name or "").lower().strip()
    for suffix, fmt in ((".nii.gz", "nii.gz"), (".npy", "npy"), (".npz", "npz"), (".nrrd", "nrrd"),
                        (".nhdr", "nrrd"), (".raw", "raw"), (".nii", "nii"), (".mrc", "mrc"),
                        (".map", "mrc"), (".rec", "mrc"), (".zip", "dicom"), (".tif", "tiff"),
                        (".tiff", "tiff")) + tuple((s, "stack") for s in ARCHIVE_SUFFIXES):
        if n.endswith(suffix):
            return fmt
    if n.endswith((".dcm", ".dicom", ".ima")):
        raise UnsupportedFormatError("a single DICOM file is one slice: upload the whole series as a .zip of its slices")
    if n.endswith((".png", ".bmp", ".pgm", ".pnm", ".ppm", ".jpg", ".jpeg")) or head.startswith(b"\x89PNG"):
        return "atlas"  # a single image: its slices as tiles (it needs shape=z,y,x)
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"PK\x03\x04"):
        return "npz"
    if head.startswith(b"NRRD000"):
        return "nrrd"
    if head.startswith(b"\x1f\x8b"):
        return "nii.gz"
    if len(head) >= 348 and head[344:348] == b"n+1\0" or head[4:12] == b"n+2\0\r\n\x1a\n":
        return "nii"
    if len(head) >= 212 and head[208:212] == b"MAP ":
        return "mrc"
    if head.startswith((b"II*\0", b"MM\0*")):
        return "tiff"
    if len(head) >= 262 and head[257:262] == b"ustar" or head.startswith((b"BZh", b"\xfd7zXZ\0")):
        return "stack"
    shown = name if name and len(name) <= 80 else (name[:77] + "..." if name else "(no name)")
    raise UnsupportedFormatError(
        f"unsupported file {shown!r}: expected .npy, .npz, .nrrd, .raw, .nii, .nii.gz, .mrc, .tif, a .zip of "
        "DICOM slices, or a .zip/.tar(.gz) of slices"
    )


def _zip_kind(path) -> str:
    """A zip's kind: ``npz`` when it holds ``.npy`` members, ``stack`` when it holds slices or a
    ``.nhdr`` (:func:`fvr_numba.stacks.zip_holds_stack`), else ``dicom``."""
    from .stacks import zip_holds_stack

    try:
        with open(path, "rb") as fh:
            if _zip_entries(fh, "zip") > MAX_ZIP_ENTRIES:
                return "dicom"  # its reader refuses it with the reason
            fh.seek(0)
            with zipfile.ZipFile(fh) as zf:
                if any(n.endswith(".npy") for n in zf.namelist()):
                    return "npz"
                return "stack" if zip_holds_stack(zf) else "dicom"
    except (VolumeError, zipfile.BadZipFile, OSError, ValueError, EOFError, RuntimeError, NotImplementedError):
        return "npz"


def _gzip_kind(path) -> str:
    """A gzip stream without a telling name: ``stack`` when it holds a tar, else ``nii.gz``."""
    try:
        with open(path, "rb") as fh:
            head = zlib.decompressobj(wbits=47).decompress(fh.read(1 << 16), 512)
    except (zlib.error, OSError):
        return "nii.gz"
    return "stack" if head[257:262] == b"ustar" else "nii.gz"


def sniff_format(path, name: str | None) -> str:
    """:func:`detect_format` from the name and the file's first bytes; a zip whose name does
    not say npz is sniffed (npz, slice stack or DICOM series), and so is a gzip stream whose
    name says neither .nii.gz nor an archive (a tar inside: a slice stack)."""
    with open(path, "rb") as fh:
        head = fh.read(1024)
    fmt = detect_format(name, head)
    n = (name or "").lower().strip()
    if fmt == "npz" and not n.endswith(".npz") or fmt == "dicom" and n.endswith(".zip"):
        fmt = _zip_kind(path)
    elif fmt == "nii.gz" and not n.endswith(".nii.gz"):
        fmt = _gzip_kind(path)
    return fmt


def read_volume(path, *, name: str | None = None, fmt: str | None = None, shape=None,
                dtype="uint16", byteorder: str = "little", array: str | None = None,
                max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None, max_bytes: int | None = None):
    """Read a volume file -> ``(volume (z, y, x), meta)``.

    ``name`` (default: the path's name) picks the reader by suffix, or ``fmt`` names it
    (one of :data:`FORMATS`).  ``.raw`` needs ``shape`` (z, y, x), ``dtype`` and ``byteorder``
    (so do raw slices in an archive); ``.npz`` takes the first array or the one named ``array``;
    a ``.zip`` is a DICOM series or a slice stack, a ``.tar(.gz)`` a slice stack, a ``.tif``
    a multi-page TIFF, and a single image (or a one-page TIFF) an atlas of z tiles of y x x
    given ``shape`` (:mod:`fvr_numba.stacks`).
    ``spacing`` (dz, dy, dx) replaces the file's voxel spacing (a header whose own spacing is
    invalid is then accepted); ``max_bytes`` bounds a DICOM archive's inflated size.
    """
    path = Path(path)
    if spacing is not None:
        spacing = parse_spacing(spacing)
    if fmt is None:
        fmt = sniff_format(path, name if name is not None else path.name)
    if fmt not in FORMATS:
        raise UnsupportedFormatError(f"unknown format {fmt!r}; expected one of {FORMATS}")
    max_voxels = int(max_voxels)
    if fmt == "npy":
        vol, meta = read_npy(path, max_voxels=max_voxels)
    elif fmt == "npz":
        vol, meta = read_npz(path, array=array, max_voxels=max_voxels)
    elif fmt == "nrrd":
        vol, meta = read_nrrd(path, max_voxels=max_voxels, spacing=spacing)
    elif fmt == "raw":
        vol, meta = read_raw(path, shape=shape, dtype=dtype, byteorder=byteorder, max_voxels=max_voxels)
    elif fmt in ("nii", "nii.gz"):
        vol, meta = read_nifti(path, max_voxels=max_voxels, spacing=spacing)
    elif fmt == "mrc":
        vol, meta = read_mrc(path, max_voxels=max_voxels, spacing=spacing)
    elif fmt == "stack":
        from .stacks import read_stack

        vol, meta = read_stack(path, shape=shape, dtype=dtype, byteorder=byteorder, max_voxels=max_voxels,
                               max_bytes=max_bytes, spacing=spacing)
    elif fmt == "atlas":
        from .stacks import read_atlas

        vol, meta = read_atlas(path, shape=shape, max_voxels=max_voxels, spacing=spacing)
    elif fmt == "tiff":
        from .stacks import read_tiff

        vol, meta = read_tiff(path, shape=shape, max_voxels=max_voxels, spacing=spacing)
    else:
        vol, meta = read_dicom_zip(path, max_voxels=max_voxels, max_bytes=max_bytes, spacing=spacing)
    if spacing is not None:
        meta["spacing"] = spacing
    meta.setdefault("frame", None)  # npy, npz, raw, slice stacks, TIFF, atlases: no patient frame
    return vol, meta


# ---------------------------------------------------------------------------- demo
DEMO_PATH = Path(__file__).resolve().parent / "data" / "headsq_quarter.npz"


def load_demo():
    """The built-in demo: VTK's ``headsq`` quarter CT head, int16 (93, 64, 64), spacing
    (1.5, 3.2, 3.2) mm (z, y, x).  See ``fvr_numba/data/README.md`` for its provenance."""
    with np.load(DEMO_PATH, allow_pickle=False) as z:
        vol = z["volume"]
        spacing = tuple(float(s) for s in z["spacing"])
    return vol, {"format": "npz", "spacing": spacing, "dtype": str(vol.dtype), "name": "headsq (demo CT head)"}
