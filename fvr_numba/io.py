"""Volume readers: ``.npy``, ``.npz``, ``.nrrd``, ``.raw``, ``.nii``/``.nii.gz`` and ``.mrc``.

Every reader returns ``(volume, meta)``: a 3D numpy array in memory order (z, y, x) and a dict
with ``format``, ``spacing`` (dz, dy, dx) and ``dtype`` (the file's own dtype).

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
FORMATS = ("npy", "npz", "nrrd", "raw", "nii", "nii.gz", "mrc")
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


def _spacing(values, what: str) -> tuple[float, float, float]:
    try:
        sp = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        return (1.0, 1.0, 1.0)
    if len(sp) != 3 or not all(math.isfinite(s) and s > 0 for s in sp):
        return (1.0, 1.0, 1.0)
    return sp


# ---------------------------------------------------------------------------- .npy / .npz
def _npy_header(fh, what: str):
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh, max_header_size=1 << 16)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh, max_header_size=1 << 16)
        else:
            shape, fortran, dtype = np.lib.format._read_array_header(fh, version, max_header_size=1 << 16)
    except (ValueError, SyntaxError, TypeError, EOFError, KeyError, struct.error, OSError) as exc:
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


def _nrrd_header(fh, what: str) -> dict:
    magic = fh.readline(64)
    if not re.match(rb"^NRRD000[1-5]\r?\n$", magic):
        raise VolumeError(f"{what}: not a NRRD file (bad magic line)")
    fields = {}
    total = len(magic)
    while True:
        line = fh.readline(4096)
        total += len(line)
        if total > 1 << 16:
            raise VolumeError(f"{what}: header too long")
        if not line:
            raise VolumeError(f"{what}: truncated header (no blank line before the data)")
        text = line.decode("latin-1").rstrip("\r\n")
        if text == "":
            break
        if text.startswith("#"):
            continue
        if ":=" in text:
            continue  # key/value pairs carry no layout information
        if ": " not in text:
            raise VolumeError(f"{what}: malformed header line {text[:60]!r}")
        key, value = text.split(": ", 1)
        fields[key.strip().lower()] = value.strip()
    return fields


def _nrrd_vectors(text: str):
    out = []
    for tok in re.findall(r"\([^)]*\)|none", text):
        if tok == "none":
            out.append(None)
        else:
            out.append([float(v) for v in tok.strip("()").split(",")])
    return out


def read_nrrd(path, *, max_voxels: int = DEFAULT_MAX_VOXELS):
    what = ".nrrd"
    with open(path, "rb") as fh:
        h = _nrrd_header(fh, what)
        for key in ("type", "dimension", "sizes", "encoding"):
            if key not in h:
                raise VolumeError(f"{what}: header lacks the required field {key!r}")
        if "data file" in h or "datafile" in h:
            raise VolumeError(f"{what}: detached data files are not supported; send a single .nrrd")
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
        # spacing, fastest axis first
        sp = None
        try:
            if "spacings" in h:
                sp = [float(s) for s in h["spacings"].split()]
            elif "space directions" in h:
                vecs = _nrrd_vectors(h["space directions"])
                sp = [math.sqrt(sum(c * c for c in v)) if v else 1.0 for v in vecs]
        except ValueError:
            sp = None
        spacing = _spacing(reversed(sp), what) if sp and len(sp) == 3 else (1.0, 1.0, 1.0)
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
    return _finish(arr, what), {"format": "nrrd", "spacing": spacing, "dtype": str(arr.dtype.newbyteorder("="))}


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
        hdr = hcls.from_fileobj(io.BytesIO(head[:hsize]), check=True)
        shape = tuple(int(n) for n in hdr.get_data_shape())
        dtype = np.dtype(hdr.get_data_dtype())
        vox_offset = int(hdr["vox_offset"])
    except Exception as exc:  # nibabel raises many types for bad headers
        raise VolumeError(f"{what}: invalid NIfTI header ({exc})") from None
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    return hcls, icls, vox_offset, shape, dtype


def read_nifti(path, *, max_voxels: int = DEFAULT_MAX_VOXELS):
    what = ".nii"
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
        _, icls, vox_offset, shape, dtype = _nifti_header_info(head, what)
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
    try:
        img = icls.from_bytes(data)
        arr = np.asanyarray(img.dataobj)
        zooms = img.header.get_zooms()
    except Exception as exc:
        raise VolumeError(f"{what}: unreadable NIfTI data ({exc})") from None
    while arr.ndim > 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 3:
        raise VolumeError(f"{what}: expected a 3D volume, got shape {arr.shape}")
    arr = np.asarray(arr).transpose(2, 1, 0)  # nibabel gives (x, y, z)
    spacing = _spacing(list(zooms[:3])[::-1], what)
    return _finish(arr, what), {"format": "nii.gz" if gz else "nii", "spacing": spacing, "dtype": str(dtype.newbyteorder("="))}


# ---------------------------------------------------------------------------- MRC
_MRC_MODES = {0: "i1", 1: "i2", 2: "f4", 6: "u2", 12: "f2"}


def read_mrc(path, *, max_voxels: int = DEFAULT_MAX_VOXELS):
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
            spacing = _spacing([float(vs.z), float(vs.y), float(vs.x)], what)
        except VolumeError:
            raise
        except Exception as exc:
            raise VolumeError(f"{what}: unreadable MRC file ({exc})") from None
    if arr.ndim != 3:
        raise VolumeError(f"{what}: expected a 3D volume, got shape {arr.shape}")
    return _finish(arr, what), {"format": "mrc", "spacing": spacing, "dtype": str(dtype.newbyteorder("="))}


# ---------------------------------------------------------------------------- dispatch
def detect_format(name: str | None, head: bytes = b"") -> str:
    """The format from a file name's suffix, else from the first bytes; raises
    :class:`UnsupportedFormatError`.  The name is only matched, never used as a path."""
    n = (name or "").lower().strip()
    for suffix, fmt in ((".nii.gz", "nii.gz"), (".npy", "npy"), (".npz", "npz"), (".nrrd", "nrrd"),
                        (".nhdr", "nrrd"), (".raw", "raw"), (".nii", "nii"), (".mrc", "mrc"),
                        (".map", "mrc"), (".rec", "mrc")):
        if n.endswith(suffix):
            return fmt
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
    shown = name if name and len(name) <= 80 else (name[:77] + "..." if name else "(no name)")
    raise UnsupportedFormatError(
        f"unsupported file {shown!r}: expected .npy, .npz, .nrrd, .raw, .nii, .nii.gz or .mrc"
    )


def read_volume(path, *, name: str | None = None, fmt: str | None = None, shape=None,
                dtype="uint16", byteorder: str = "little", array: str | None = None,
                max_voxels: int = DEFAULT_MAX_VOXELS):
    """Read a volume file -> ``(volume (z, y, x), meta)``.

    ``name`` (default: the path's name) picks the reader by suffix, or ``fmt`` names it
    (one of :data:`FORMATS`).  ``.raw`` needs ``shape`` (z, y, x), ``dtype`` and ``byteorder``;
    ``.npz`` takes the first array or the one named ``array``.
    """
    path = Path(path)
    if fmt is None:
        with open(path, "rb") as fh:
            head = fh.read(1024)
        fmt = detect_format(name if name is not None else path.name, head)
    if fmt not in FORMATS:
        raise UnsupportedFormatError(f"unknown format {fmt!r}; expected one of {FORMATS}")
    max_voxels = int(max_voxels)
    if fmt == "npy":
        return read_npy(path, max_voxels=max_voxels)
    if fmt == "npz":
        return read_npz(path, array=array, max_voxels=max_voxels)
    if fmt == "nrrd":
        return read_nrrd(path, max_voxels=max_voxels)
    if fmt == "raw":
        return read_raw(path, shape=shape, dtype=dtype, byteorder=byteorder, max_voxels=max_voxels)
    if fmt in ("nii", "nii.gz"):
        return read_nifti(path, max_voxels=max_voxels)
    return read_mrc(path, max_voxels=max_voxels)


# ---------------------------------------------------------------------------- demo
DEMO_PATH = Path(__file__).resolve().parent / "data" / "headsq_quarter.npz"


def load_demo():
    """The built-in demo: VTK's ``headsq`` quarter CT head, int16 (93, 64, 64), spacing
    (1.5, 3.2, 3.2) mm (z, y, x).  See ``fvr_numba/data/README.md`` for its provenance."""
    with np.load(DEMO_PATH, allow_pickle=False) as z:
        vol = z["volume"]
        spacing = tuple(float(s) for s in z["spacing"])
    return vol, {"format": "npz", "spacing": spacing, "dtype": str(vol.dtype), "name": "headsq (demo CT head)"}
