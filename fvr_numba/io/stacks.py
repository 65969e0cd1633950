"""Volumes stored as a stack of 2D slices: an archive (``.zip``, ``.tar``, ``.tar.gz``/``.tgz``,
``.tar.bz2``, ``.tar.xz``) of image slices, of headerless raw slices or of a detached NRRD
header with its data files; multi-page TIFF files; and atlases (one image tiled with slices).

Most classic volume datasets are published this way (the CThead as 113 raw big-endian slices,
the GE engine as 128 PNGs, VTK's headsq as a ``.nhdr`` over 93 raw files), and so are
microscopy and many CT exports; this module lets them be uploaded, rendered from the command
line or read from Python as they come, without a conversion script.

* **Image slices** (PNG, TIFF, BMP, PNM, JPEG through Pillow, already a dependency): 8 and
  16-bit greyscale, 32-bit integer and float; a colour slice is accepted only when its channels
  are equal (a grey image saved as RGB), since a volume holds one value per voxel.
* **Raw slices** (no header): every member one slice of ``shape=z,y,x`` (z = the number of
  slices) in ``dtype`` and ``byteorder``, as for a ``.raw`` file.
* **A detached NRRD header** (``.nhdr``) names its data files (``data file: NAME``, the
  ``FORMAT MIN MAX STEP`` pattern or ``LIST``); they are looked up *inside* the archive,
  relative to the header, never on the server's disk.
* **An atlas** (one PNG/TIFF/... holding the slices as tiles, row by row): ``shape=z,y,x``
  gives the tiles (:func:`read_atlas`).

Slices are ordered by their names in natural order (``slice.2`` before ``slice.10``), so
unpadded numbering works; array axis 0 is that order, axis 1 an image's rows (top first),
axis 2 its columns.  Image and raw stacks carry no spacing: (1, 1, 1) unless given (the NRRD
header's is read).  Members that are not slices are ignored only when they are obviously not
data (text, JSON, XML, HTML, PDF, ``__MACOSX/``, ``._*``, ``.DS_Store``, ``Thumbs.db``);
anything else is an error naming the member, so a stray file never becomes a slice.

Bounds, as for the other readers (the service feeds uploads here): at most
:data:`fvr_numba.io.MAX_ZIP_ENTRIES` entries; the members' declared sizes must add up to at
most ``max_bytes`` (default 8 bytes per allowed voxel plus 32 MiB), checked before each member
is read (a zip member is inflated with a bound, :func:`~fvr_numba.io.open_zip`, and tar never
reads a member past its declared size, so an archive bomb ends there); each image's size is read from its header and the voxels counted before it is decoded.
Links and devices in a tar are skipped; member names are only matched, never used as paths.
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import io as _io
import lzma
import math
import os
import re
import tarfile
import zipfile
import zlib

import numpy as np

from ..errors import VolumeError, VolumeTooLargeError
from ..parsing import parse_dtype, parse_shape
from ._common import DEFAULT_MAX_VOXELS, MAX_ZIP_ENTRIES, Header, _bound, _check_shape, _finish, name_label, open_zip
from .nrrd import read_nrrd_stream

#: Suffixes read as image slices (Pillow).
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".pgm", ".pnm", ".ppm", ".jpg", ".jpeg")
#: Archive suffixes of the stack reader (a ``.zip`` is sniffed: npz, DICOM series or stack).
ARCHIVE_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2", ".tbz", ".tar.xz", ".txz")
#: Suffixes of a TIFF file (:func:`read_tiff`; a one-page TIFF is an atlas).
TIFF_SUFFIXES = (".tif", ".tiff")
#: Suffixes of a single image read as an atlas (:func:`read_atlas`).
ATLAS_SUFFIXES = tuple(s for s in IMAGE_SUFFIXES if s not in TIFF_SUFFIXES)
_IGNORED_SUFFIXES = (".txt", ".md", ".json", ".xml", ".html", ".htm", ".pdf", ".csv", ".rtf", ".ini", ".db")
_IGNORED_NAMES = (".ds_store", "thumbs.db", "desktop.ini")
_HEADER_BYTES = 32 << 20
_DICOM_PROBE = 64  # members looked at for a DICM preamble when telling a zip's kind
_WHAT = "slice stack"


_label = name_label


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _ignored(name: str) -> bool:
    low = name.replace("\\", "/").lower()
    parts = low.split("/")
    base = parts[-1]
    return (
        base.startswith("._") or base in _IGNORED_NAMES or base.endswith(_IGNORED_SUFFIXES) or "__macosx" in parts[:-1]
    )


def _budget(max_voxels: int, max_bytes: int | None) -> int:
    return 8 * int(max_voxels) + _HEADER_BYTES if max_bytes is None else int(max_bytes)


def _zip_data(info) -> bool:
    """A zip member that can hold data: a non-empty file that is not obvious clutter."""
    return not info.is_dir() and info.file_size > 0 and not _ignored(info.filename)


def _zip_members(fh, budget: int) -> list[tuple[str, bytes]]:
    zf = open_zip(fh, _WHAT)
    out, used = [], 0
    with zf:
        for info in filter(_zip_data, zf.infolist()):
            if info.flag_bits & 0x1:
                raise VolumeError(f"{_WHAT}: member {_label(info.filename)} is encrypted")
            used += info.file_size
            if used > budget:
                raise VolumeTooLargeError(
                    f"{_WHAT}: the members hold more than {budget:,} bytes, more than the voxel limit allows"
                )
            out.append((info.filename, zf.read(info)))  # bounded: never past its declared size
    return out


class _Capped:
    """A read-only stream that refuses to give more than ``limit`` bytes: tarfile reads pax and
    GNU long-name headers whole, whatever size they claim, so a small compressed tar could
    otherwise make it allocate gigabytes."""

    def __init__(self, f, limit: int):
        self.f, self.left = f, int(limit)

    def read(self, n=-1):
        data = self.f.read(self.left + 1 if n is None or n < 0 else min(n, self.left + 1))
        self.left -= len(data)
        if self.left < 0:
            raise VolumeTooLargeError(
                f"{_WHAT}: the archive unpacks to more than the voxel limit allows (a decompression bomb?)"
            )
        return data


def _decompressed(fh):
    """The tar stream inside gzip, bzip2 or xz (by magic bytes), or the file itself."""
    head = fh.read(6)
    fh.seek(0)
    if head.startswith(b"\x1f\x8b"):
        return gzip.GzipFile(fileobj=fh, mode="rb")
    if head.startswith(b"BZh"):
        return bz2.BZ2File(fh)
    if head.startswith(b"\xfd7zXZ\0"):
        return lzma.LZMAFile(fh)
    return fh


def _tar_members(fh, budget: int) -> list[tuple[str, bytes]]:
    out, used, seen = [], 0, 0
    # members' data within the budget, plus their 512-byte headers and a little room for pax records
    # (a pax bomb can therefore make tarfile hold no more than an archive at the voxel limit would)
    stream = _Capped(_decompressed(fh), budget + 1024 * MAX_ZIP_ENTRIES + (1 << 20))
    try:
        with tarfile.open(fileobj=stream, mode="r|") as tf:
            for ti in tf:
                seen += 1
                if seen > MAX_ZIP_ENTRIES:
                    raise VolumeError(f"{_WHAT}: the archive holds more than {MAX_ZIP_ENTRIES:,} entries")
                if not ti.isfile() or ti.size == 0 or _ignored(ti.name):
                    continue  # directories, links, devices
                used += ti.size
                if used > budget:
                    raise VolumeTooLargeError(
                        f"{_WHAT}: the members hold more than {budget:,} bytes, more than the voxel limit allows"
                    )
                data = tf.extractfile(ti).read()
                if len(data) != ti.size:
                    raise VolumeError(f"{_WHAT}: member {_label(ti.name)} is truncated")
                out.append((ti.name, data))
    except (tarfile.TarError, OSError, EOFError, ValueError, zlib.error, lzma.LZMAError) as exc:
        if isinstance(exc, VolumeError):
            raise
        raise VolumeError(f"{_WHAT}: not a valid tar archive, or a corrupt one ({exc})"[:300]) from None
    return out


def archive_members(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, max_bytes: int | None = None):
    """The archive's data members as (name, bytes), in archive order, bounded (module doc).

    Parameters
    ----------
    path : str or path-like
        A zip or a tar, plain or gzip/bzip2/xz-compressed (told by its first bytes).
    max_voxels : int
        The voxel limit the default byte budget is derived from.
    max_bytes : int, optional
        The most bytes the members may hold (default 8 per allowed voxel + 32 MiB).

    Returns
    -------
    list of (str, bytes)
        The non-empty files that are not obvious clutter (text, ``__MACOSX/``, ...).

    Raises
    ------
    VolumeError
        A corrupt archive, too many entries, an encrypted or truncated member, or no data
        members.
    VolumeTooLargeError
        Members over the byte budget, or an archive that unpacks to more than it allows.
    """
    budget = _budget(max_voxels, max_bytes)
    with open(path, "rb") as fh:
        head = fh.read(4)
        fh.seek(0)
        members = _zip_members(fh, budget) if head == b"PK\x03\x04" else _tar_members(fh, budget)
    if not members:
        raise VolumeError(
            f"{_WHAT}: the archive holds no slice files (image or raw slices, a .nhdr "
            "with its data files, or a DICOM series)"
        )
    return members


# ---------------------------------------------------------------------------- images
def _pixels(im, label: str, what: str = _WHAT) -> np.ndarray:
    """One decoded frame as a 2D array of its own dtype (grey only)."""
    mode = im.mode
    if mode in ("L", "I", "F") or mode.startswith("I;16"):
        a = np.asarray(im)
    elif mode == "1":
        a = np.asarray(im).astype(np.uint8)
    elif mode in ("LA", "La"):
        a = np.asarray(im)[..., 0]
    elif mode in ("P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr", "LAB", "HSV"):
        c = np.asarray(im.convert("RGB"))
        if not (np.array_equal(c[..., 0], c[..., 1]) and np.array_equal(c[..., 0], c[..., 2])):
            raise VolumeError(
                f"{what}: {label} is a colour image ({mode}); a volume holds one value "
                "per voxel: save the slices as greyscale"
            )
        a = c[..., 0]
    else:
        raise VolumeError(f"{what}: {label} has the unsupported image mode {mode!r}")
    if a.ndim != 2:
        raise VolumeError(f"{what}: {label} is not a 2D image")
    if a.dtype.byteorder not in ("=", "|"):
        a = a.astype(a.dtype.newbyteorder("="))
    return a


def _open_image(data: bytes, label: str, what: str = _WHAT):
    from PIL import Image

    try:
        im = Image.open(_io.BytesIO(data))
        im.size  # noqa: B018 - the header is parsed
        return im
    except Image.DecompressionBombError as exc:
        raise VolumeTooLargeError(f"{what}: {label}: {exc}") from None
    except Exception as exc:  # Pillow raises many kinds for a corrupt file
        raise VolumeError(f"{what}: {label} is not a readable image ({type(exc).__name__})") from None


class _Stacker:
    """Slices of one size and dtype into a preallocated (z, y, x) volume, voxels counted
    against the limit before each slice is decoded."""

    def __init__(self, count: int, max_voxels: int, what: str = _WHAT):
        self.count, self.max_voxels, self.what = count, int(max_voxels), what
        self.vol = None
        self.k = 0

    def size(self, h: int, w: int, label: str):
        if self.vol is None:
            if self.count * h * w > self.max_voxels:
                raise VolumeTooLargeError(
                    f"{self.what}: {self.count} slices of {h} x {w} = {self.count * h * w:,} "
                    f"voxels, more than the limit of {self.max_voxels:,}"
                )
        elif (h, w) != self.vol.shape[1:]:
            raise VolumeError(
                f"{self.what}: {label} is {h} x {w}, the first is {self.vol.shape[1]} x {self.vol.shape[2]}"
            )

    def add(self, a: np.ndarray, label: str):
        if self.vol is None:
            self.vol = np.empty((self.count,) + a.shape, a.dtype)
        elif a.dtype != self.vol.dtype:
            raise VolumeError(f"{self.what}: {label} is {a.dtype}, the first is {self.vol.dtype}")
        self.vol[self.k] = a
        self.k += 1


def _frames(im, label: str, what: str = _WHAT):
    try:
        n = int(getattr(im, "n_frames", 1))
    except Exception:
        raise VolumeError(f"{what}: {label} is not a readable image") from None
    return n


def _decode(im, label: str, what: str = _WHAT) -> np.ndarray:
    from PIL import Image

    try:
        im.load()
    except Image.DecompressionBombError as exc:
        raise VolumeTooLargeError(f"{what}: {label}: {exc}") from None
    except Exception as exc:
        raise VolumeError(f"{what}: {label} is corrupt ({type(exc).__name__}: {exc})"[:300]) from None
    return _pixels(im, label, what)


def _image_stack(members, max_voxels: int) -> np.ndarray:
    st = _Stacker(len(members), max_voxels)
    for name, data in members:
        label = f"slice {_label(name)}"
        im = _open_image(data, label)
        if _frames(im, label) > 1:
            raise VolumeError(f"{_WHAT}: {label} has several frames: upload a multi-page TIFF on its own")
        st.size(im.size[1], im.size[0], label)
        st.add(_decode(im, label), label)
    return st.vol


def read_tiff(path, *, shape=None, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    """A multi-page TIFF (one page a slice) -> ``(volume, meta)``; spacing (1, 1, 1) unless given.
    A one-page TIFF is an atlas (:func:`read_atlas`, it needs ``shape``); ``shape`` is ignored
    for more pages (they say the layout themselves).

    Parameters
    ----------
    path : str or path-like
        The file.
    shape : str or sequence, optional
        (z, y, x) of the tiles when the TIFF has one page (an atlas).
    max_voxels : int
        The most voxels accepted, checked before each page is decoded.
    spacing : tuple of float, optional
        (dz, dy, dx); default (1, 1, 1).

    Returns
    -------
    volume : numpy.ndarray
        3D (z = the pages, y, x).
    meta : dict
        ``format`` ("tiff"), ``spacing``, ``dtype``, ``slices`` and ``reoriented`` (""); a
        one-page TIFF gives :func:`read_atlas`'s.

    Raises
    ------
    VolumeError
        Not a (readable) TIFF, colour pages, pages of different sizes or dtypes, a missing page,
        or for one page without ``shape`` the atlas's errors.
    VolumeTooLargeError
        More voxels than ``max_voxels`` (or an image Pillow takes for a decompression bomb).
    """
    what = "TIFF"
    im = _open_file_image(path, "the file", what)
    if im.format != "TIFF":
        raise VolumeError(f"{what}: not a TIFF file")
    n = _frames(im, "the file", what)
    if n == 1:
        return _atlas(im, shape, max_voxels, spacing)
    st = _Stacker(n, max_voxels, what)
    for k in range(n):
        label = f"page {k + 1}"
        try:
            im.seek(k)
        except EOFError:
            raise VolumeError(f"{what}: {label} is missing (truncated file)") from None
        st.size(im.size[1], im.size[0], label)
        st.add(_decode(im, label, what), label)
    vol = _finish(st.vol, what)
    return vol, {
        "format": "tiff",
        "spacing": spacing if spacing is not None else (1.0, 1.0, 1.0),
        "dtype": str(vol.dtype),
        "slices": n,
        "reoriented": "",
    }


def read_atlas(path, *, shape=None, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    """One 2D image holding the slices as tiles (an atlas or mosaic, as WebGL volume renderers
    and some scanners store them) -> ``(volume, meta)``: ``shape=z,y,x`` gives the tile size
    (y x x) and count; tile k is at tile row k // columns, column k % columns; spare tiles after
    the z-th are ignored.  Spacing (1, 1, 1) unless given.

    Parameters
    ----------
    path : str or path-like
        The image (PNG, TIFF, BMP, PNM, JPEG).
    shape : str or sequence
        (z, y, x): z tiles of y x x; required.
    max_voxels : int
        The most voxels accepted (and the image may hold at most twice as many pixels).
    spacing : tuple of float, optional
        (dz, dy, dx); default (1, 1, 1).

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x).
    meta : dict
        ``format`` ("atlas"), ``spacing``, ``dtype``, ``slices``, ``tiles`` ([rows, columns])
        and ``reoriented`` ("").

    Raises
    ------
    VolumeError
        No ``shape``, an image that does not hold z whole tiles, several frames, colour, or an
        unreadable image.
    VolumeTooLargeError
        More voxels than ``max_voxels``, or an image too large for the limit.
    """
    return _atlas(_open_file_image(path, "the image", "atlas"), shape, max_voxels, spacing)


def _open_file_image(path, label: str, what: str):
    with open(path, "rb") as fh:
        return _open_image(fh.read(), label, what)


def _atlas_layout(im, shape, max_voxels: int):
    """(nz, ny, nx) of an atlas image's tiles, checked against its size and the limit."""
    what = "atlas"
    if shape is None:
        raise VolumeError(
            f"{what}: a single image is one slice; an atlas needs shape=z,y,x (z tiles of y x x, "
            "row by row) to be read as a volume. Slices can also come as a .zip/.tar.gz or a "
            "multi-page TIFF"
        )
    shape = parse_shape(shape)
    _check_shape(shape, np.dtype(np.uint8), max_voxels, what)
    nz, ny, nx = shape
    w, h = im.size
    if w % nx or h % ny or (w // nx) * (h // ny) < nz:
        raise VolumeError(
            f"{what}: a {w} x {h} image does not hold {nz} tiles of {ny} x {nx} ({w // nx} x {h // ny} whole tiles fit)"
        )
    if w * h > 2 * int(max_voxels):
        raise VolumeTooLargeError(f"{what}: the {w} x {h} image is larger than the voxel limit allows")
    if _frames(im, "the image", what) > 1:
        raise VolumeError(
            f"{what}: the image has several frames (a multi-page TIFF is read page by page without shape)"
        )
    return nz, ny, nx


def _atlas(im, shape, max_voxels: int, spacing):
    """The volume of an opened atlas image (:func:`read_atlas`)."""
    what = "atlas"
    nz, ny, nx = _atlas_layout(im, shape, max_voxels)
    w, h = im.size
    a = _decode(im, "the image", what)
    cols, rows = w // nx, h // ny
    vol = a.reshape(rows, ny, cols, nx).transpose(0, 2, 1, 3).reshape(rows * cols, ny, nx)[:nz]
    vol = _finish(vol, what)
    return vol, {
        "format": "atlas",
        "spacing": spacing if spacing is not None else (1.0, 1.0, 1.0),
        "dtype": str(vol.dtype),
        "slices": nz,
        "tiles": [rows, cols],
        "reoriented": "",
    }


# ---------------------------------------------------------------------------- headers (no pixels decoded)
#: numpy item size of a Pillow image mode as :func:`_pixels` returns it (colour: one channel).
_MODE_BYTES = {"I": 4, "F": 4, "I;16": 2, "I;16B": 2, "I;16L": 2, "I;16N": 2}


def _image_bytes(mode: str) -> int:
    return _MODE_BYTES.get(mode, 4 if mode.startswith("I;32") else 1)


def _slice_temps(h: int, w: int, mode: str) -> int:
    """What decoding one slice holds besides the volume: Pillow's image and numpy's copy of it
    (for colour modes an RGB conversion, its copy and its comparisons)."""
    item = _image_bytes(mode)
    grey = mode in ("1", "L", "I", "F") or mode.startswith("I;")
    return (2 * item if grey else 9) * h * w


def _lazy_image(path, what: str):
    from PIL import Image

    try:
        im = Image.open(path)
        im.size  # noqa: B018 - the header is parsed
        return im
    except Image.DecompressionBombError as exc:
        raise VolumeTooLargeError(f"{what}: {exc}") from None
    except Exception as exc:  # Pillow raises many kinds for a corrupt file
        raise VolumeError(f"{what}: the file is not a readable image ({type(exc).__name__})") from None


def tiff_header(path, *, shape=None, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None) -> Header:
    """A multi-page TIFF's pages (their directories only; no page is decoded), checked as
    :func:`read_tiff` checks them; a one-page TIFF is an atlas (:func:`atlas_header`).

    Parameters
    ----------
    path : str or path-like
        The file.
    shape : str or sequence, optional
        An atlas's (z, y, x) when the TIFF has one page.
    max_voxels : int
        The most voxels accepted.
    spacing : tuple of float, optional
        Not read here.

    Returns
    -------
    Header
        ``shape`` (pages, rows, columns of the first page) and ``dtype`` None (a page may still
        differ); ``read_bytes``: the file, the volume and a page's temporaries.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        Not a readable TIFF, more voxels than ``max_voxels``; for one page as :func:`atlas_header`.
    """
    what = "TIFF"
    with _lazy_image(path, what) as im:
        if im.format != "TIFF":
            raise VolumeError(f"{what}: not a TIFF file")
        n = _frames(im, "the file", what)
        if n == 1:
            return _atlas_bound(path, im, shape, max_voxels)
        w, h = im.size
        if n * h * w > max_voxels:
            raise VolumeTooLargeError(
                f"{what}: {n} slices of {h} x {w} = {n * h * w:,} voxels, more than the limit of {max_voxels:,}"
            )
        item = _image_bytes(im.mode)
        temps = _slice_temps(h, w, im.mode)
    size = os.path.getsize(path)
    return Header(None, None, _bound(n * h * w * item, n * h * w, 1, extra=size + temps))


def _atlas_bound(path, im, shape, max_voxels: int) -> Header:
    nz, ny, nx = _atlas_layout(im, shape, max_voxels)
    w, h = im.size
    item = _image_bytes(im.mode)
    # the file, the decoded image and its tiles' copy, colour temporaries
    extra = os.path.getsize(path) + 2 * w * h * item + _slice_temps(h, w, im.mode)
    return Header((nz, ny, nx), None, _bound(0, nz * ny * nx, 0, extra=extra))


def atlas_header(path, *, shape=None, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None) -> Header:
    """An atlas image's header (its size; nothing decoded), checked as :func:`read_atlas` checks it.

    Parameters
    ----------
    path : str or path-like
        The image.
    shape : str or sequence
        (z, y, x): z tiles of y x x; required.
    max_voxels : int
        The most voxels accepted.
    spacing : tuple of float, optional
        Not read here.

    Returns
    -------
    Header
        ``shape`` the tiles' (z, y, x), ``dtype`` None, ``read_bytes`` the file, the decoded
        image, its tiles' copy and the checks.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_atlas` (no shape, tiles that do not fit, too large, several frames).
    """
    with _lazy_image(path, "atlas") as im:
        return _atlas_bound(path, im, shape, max_voxels)


def _zip_listing(path, budget: int):
    """[(name, declared size)] of a zip's data members, and a reader of one member's first bytes."""
    with open_zip(path, _WHAT) as zf:
        infos = list(filter(_zip_data, zf.infolist()))
        for info in infos:
            if info.flag_bits & 0x1:
                raise VolumeError(f"{_WHAT}: member {_label(info.filename)} is encrypted")
        if sum(int(i.file_size) for i in infos) > budget:
            raise VolumeTooLargeError(
                f"{_WHAT}: the members hold more than {budget:,} bytes, more than the voxel limit allows"
            )
        listing = [(i.filename, int(i.file_size)) for i in infos]
        by_name = {i.filename: i for i in infos}

        def first_bytes(name: str, n: int) -> bytes:
            with zf.open(by_name[name]) as mf:
                return mf.read(n)

        yield listing, first_bytes


def _tar_listing(path, budget: int):
    """As :func:`_zip_listing` for a plain tar (its headers are read by seeking; a compressed
    tar cannot be listed without inflating it: None)."""
    with open(path, "rb") as fh:
        head = fh.read(6)
    if head.startswith((b"\x1f\x8b", b"BZh", b"\xfd7zXZ\0")):
        yield None, None
        return
    try:
        tf = tarfile.open(path, mode="r:")
    except (tarfile.TarError, OSError, EOFError, ValueError) as exc:
        raise VolumeError(f"{_WHAT}: not a valid tar archive, or a corrupt one ({exc})"[:300]) from None
    with tf:
        listing, by_name = [], {}
        for seen, ti in enumerate(tf):
            if seen >= MAX_ZIP_ENTRIES:
                raise VolumeError(f"{_WHAT}: the archive holds more than {MAX_ZIP_ENTRIES:,} entries")
            if ti.isfile() and ti.size and not _ignored(ti.name):
                listing.append((ti.name, int(ti.size)))
                by_name[ti.name] = ti
        if sum(n for _, n in listing) > budget:
            raise VolumeTooLargeError(
                f"{_WHAT}: the members hold more than {budget:,} bytes, more than the voxel limit allows"
            )

        def first_bytes(name: str, n: int) -> bytes:
            return tf.extractfile(by_name[name]).read(n)

        yield listing, first_bytes


def _stack_volume(listing, first_bytes, shape, dtype, byteorder, max_voxels: int):
    """(volume bytes, voxels, one slice's temporaries, extra copies) of a listed archive."""
    members = sorted((m for m in listing), key=lambda m: _natural_key(m[0]))
    if not members:
        raise VolumeError(
            f"{_WHAT}: the archive holds no slice files (image or raw slices, a .nhdr with its data files)"
        )
    headers = [n for n, _ in members if n.lower().endswith(".nhdr")]
    if len(headers) > 1:
        raise VolumeError(f"{_WHAT}: the archive holds {len(headers)} .nhdr headers; send one volume at a time")
    total = sum(n for _, n in members)
    if headers:  # the data files joined, then read as a NRRD (its copies: nrrd_header's three)
        return 3 * total, total, 0, total
    images = [m for m in members if m[0].lower().endswith(IMAGE_SUFFIXES)]
    if images:
        name, size = images[0]
        data = first_bytes(name, size)  # one slice, within the budget
        im = _open_image(data, f"slice {_label(name)}")
        w, h = im.size
        voxels = len(images) * h * w
        if voxels > max_voxels:
            raise VolumeTooLargeError(
                f"{_WHAT}: {len(images)} slices of {h} x {w} = {voxels:,} voxels, more than the limit of {max_voxels:,}"
            )
        return voxels * _image_bytes(im.mode), voxels, _slice_temps(h, w, im.mode) + size, 0
    if shape is None:
        return 0, 0, 0, 0  # the reader asks for the layout once it has read the members
    shape = parse_shape(shape)
    dt = parse_dtype(dtype, byteorder)
    nbytes = _check_shape(shape, dt, max_voxels, _WHAT)
    # a volume of integers needs no finiteness check (its booleans are counted as voxels)
    return nbytes * (1 + (not dt.isnative)), nbytes // dt.itemsize if dt.kind == "f" else 0, 0, 0


def stack_header(
    path,
    *,
    shape=None,
    dtype="uint16",
    byteorder: str = "little",
    max_voxels: int = DEFAULT_MAX_VOXELS,
    max_bytes: int | None = None,
    spacing=None,
) -> Header:
    """What a slice archive says before its slices are read: no shape (the slices say it), and
    the bytes :func:`read_stack` holds at its peak, from a zip's directory or a plain tar's
    headers and the first image slice's header.  A compressed tar cannot be listed without
    inflating it: its bound is the byte budget plus the largest volume the limit allows.

    Parameters
    ----------
    path : str or path-like
        The archive.
    shape : str or sequence, optional
        (z, y, x) of raw slices.
    dtype : str
        The raw slices' voxel type.
    byteorder : {"little", "big"}
        The raw slices' byte order.
    max_voxels : int
        The most voxels accepted.
    max_bytes : int, optional
        The most bytes the members may hold (default 8 per allowed voxel + 32 MiB).
    spacing : tuple of float, optional
        Not read here.

    Returns
    -------
    Header
        ``shape`` and ``dtype`` None; ``read_bytes``: the members (all held while the slices are
        stacked), the volume, its native-order copy, one slice's temporaries and the checks.

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_stack` for what the directory tells: a corrupt archive, too many entries,
        an encrypted member, members over the budget, no slice files, several ``.nhdr``, more
        voxels than ``max_voxels``, a bad raw layout.
    """
    budget = _budget(max_voxels, max_bytes)
    with open(path, "rb") as fh:
        is_zip = fh.read(4) == b"PK\x03\x04"
    lister = contextlib.contextmanager(_zip_listing if is_zip else _tar_listing)
    with lister(path, budget) as (listing, first_bytes):
        if listing is None:  # a compressed tar: the budget and the largest volume the limit allows
            if shape is None:
                vol = 8 * int(max_voxels)
            else:
                vol = 2 * _check_shape(parse_shape(shape), parse_dtype(dtype, byteorder), max_voxels, _WHAT)
            return Header(None, None, _bound(vol, int(max_voxels), 1, extra=budget))
        vol, voxels, temps, copies = _stack_volume(listing, first_bytes, shape, dtype, byteorder, max_voxels)
    members = sum(n for _, n in listing)
    return Header(None, None, _bound(vol, voxels, 1, extra=members + temps + copies + 64 * len(listing)))


# ---------------------------------------------------------------------------- raw slices
def _roughness(a: np.ndarray) -> float:
    a = a.astype(np.float64)
    return float(np.abs(np.diff(a, axis=1)).mean() / (np.abs(a - a.mean()).mean() + 1e-30))


def _byteorder_guess(data: bytes, dt: str, side: int) -> str | None:
    """The byte order under which a slice of 16-bit values looks like an image: read in the
    wrong order, neighbouring values are unrelated (high and low bytes swap) — or, for 8-bit
    values stored in 16 bits, every value is a multiple of 256."""
    vals = {
        o: np.frombuffer(data, np.dtype(dt).newbyteorder("<" if o == "little" else ">")).reshape(side, side)
        for o in ("little", "big")
    }
    for o, other in (("little", "big"), ("big", "little")):
        if vals[other].any() and not np.any(vals[other] & 0xFF):
            return o
    r = {o: _roughness(v) for o, v in vals.items()}
    lo, hi = sorted(r, key=r.get)
    return lo if r[lo] < 0.5 * r[hi] else None


def _guess_layout(members) -> tuple[str, dict | None]:
    """A hint for raw slices of equal size (text, and the guess as a dict for
    :attr:`VolumeError.layout`): square slices of 16, 8, 32 or 64-bit values, and the byte order
    under which the middle slice is smooth."""
    sizes = {len(d) for _, d in members}
    if len(sizes) != 1:
        return "", None
    size = sizes.pop()
    for dt in ("uint16", "uint8", "float32", "float64"):
        item = np.dtype(dt).itemsize
        side = int(round(math.sqrt(size / item)))
        if size % item == 0 and side * side * item == size and side >= 2:
            # the busiest of a few slices spread over the stack (an end slice may be empty)
            probe = max(
                (members[k][1] for k in range(0, len(members), max(1, len(members) // 9))),
                key=lambda d: len(d) - d.count(0),
            )
            order = _byteorder_guess(probe, dt, side) if dt == "uint16" else None
            text = (
                f"; {len(members)} files of {size:,} bytes: as square {dt} slices that is, e.g., "
                f"shape={len(members)},{side},{side} dtype={dt}" + (f" byteorder={order}" if order else "")
            )
            return text, {"shape": [len(members), side, side], "dtype": dt, "byteorder": order}
    return f"; {len(members)} files of {size:,} bytes each", None


def _raw_stack(members, shape, dtype, byteorder, max_voxels: int) -> np.ndarray:
    if shape is None:
        hint, guess = _guess_layout(members)
        raise VolumeError(
            f"{_WHAT}: the archive holds {len(members)} files that are not images (e.g. {_label(members[0][0])}): "
            "raw slices need shape=z,y,x (z = the number of slices), dtype and byteorder" + hint,
            layout=guess,
        )
    shape = parse_shape(shape)
    dt = parse_dtype(dtype, byteorder)
    _check_shape(shape, dt, max_voxels, _WHAT)
    if shape[0] != len(members):
        raise VolumeError(
            f"{_WHAT}: shape={shape[0]},{shape[1]},{shape[2]} needs {shape[0]} slices, the archive holds {len(members)}"
        )
    need = shape[1] * shape[2] * dt.itemsize
    vol = np.empty(shape, dt)
    for k, (name, data) in enumerate(members):
        if len(data) != need:
            raise VolumeError(
                f"{_WHAT}: slice {_label(name)} has {len(data):,} bytes; {shape[1]} x {shape[2]} "
                f"{dt.name} ({byteorder}-endian) needs exactly {need:,}"
            )
        vol[k] = np.frombuffer(data, dt).reshape(shape[1:])
    return vol


# ---------------------------------------------------------------------------- detached NRRD
_PATTERN = re.compile(r"^[^%]*%0?\d{0,2}d[^%]*$")


def _nrrd_names(h: dict) -> list[str]:
    spec = h.get("data file", h.get("datafile", "")).strip()
    parts = spec.split()
    if parts[:1] == ["LIST"]:
        names = [n for n in h.get("data file list", []) if n]
        if not names:
            raise VolumeError(f"{_WHAT}: data file: LIST names no files")
        return names
    if len(parts) in (4, 5) and "%" in parts[0]:
        fmt = parts[0]
        if not _PATTERN.match(fmt):
            raise VolumeError(f"{_WHAT}: data file pattern {fmt[:60]!r} must hold one %d")
        try:
            lo, hi, step = int(parts[1]), int(parts[2]), int(parts[3])
        except ValueError:
            raise VolumeError(f"{_WHAT}: malformed data file pattern {spec[:80]!r}") from None
        if step == 0 or (hi - lo) * step < 0 or abs(hi - lo) // abs(step) + 1 > MAX_ZIP_ENTRIES:
            raise VolumeError(f"{_WHAT}: data file pattern {spec[:80]!r} does not give 1 to {MAX_ZIP_ENTRIES:,} files")
        return [fmt % i for i in range(lo, hi + (1 if step > 0 else -1), step)]
    if not spec:
        raise VolumeError(f"{_WHAT}: empty data file field")
    return [spec]


def _detached_nrrd(members, header_name: str, max_voxels: int, spacing):
    """The volume of a ``.nhdr`` whose data files are members of the same archive."""
    base = header_name.replace("\\", "/").rsplit("/", 1)[0] + "/" if "/" in header_name else ""
    by_name = {n.replace("\\", "/"): d for n, d in members}
    found = []

    def data_files(h):
        names = _nrrd_names(h)
        found.extend(names)
        if len(names) > 1 and (
            h.get("line skip", h.get("lineskip", "0")) != "0" or h.get("byte skip", h.get("byteskip", "0")) != "0"
        ):
            raise VolumeError(f"{_WHAT}: line or byte skips with several data files are not supported")
        chunks = []
        for n in names:
            key = n.replace("\\", "/")
            if key.startswith("/") or ".." in key.split("/"):
                raise VolumeError(f"{_WHAT}: data file {_label(n)} must be a name inside the archive")
            data = by_name.get(base + key)
            if data is None:
                raise VolumeError(
                    f"{_WHAT}: data file {_label(n)} named by {_label(header_name)} is not in the archive"
                )
            chunks.append(data)
        return _io.BytesIO(b"".join(chunks))

    vol, meta = read_nrrd_stream(
        _io.BytesIO(by_name[header_name.replace("\\", "/")]),
        f"{_WHAT} (.nhdr)",
        max_voxels=max_voxels,
        spacing=spacing,
        data_files=data_files,
    )
    return vol, meta, len(found)


# ---------------------------------------------------------------------------- the reader
def read_stack(
    path,
    *,
    shape=None,
    dtype="uint16",
    byteorder: str = "little",
    max_voxels: int = DEFAULT_MAX_VOXELS,
    max_bytes: int | None = None,
    spacing=None,
):
    """An archive of slices -> ``(volume (z, y, x), meta)`` (module doc).  ``shape``,
    ``dtype`` and ``byteorder`` are for raw slices; ``spacing`` (dz, dy, dx) replaces the
    stack's (1, 1, 1) or the NRRD header's.

    Parameters
    ----------
    path : str or path-like
        A ``.zip``, ``.tar``, ``.tar.gz``/``.tgz``, ``.tar.bz2`` or ``.tar.xz`` (told by its
        first bytes).
    shape : str or sequence, optional
        (z, y, x) of raw slices (z = the number of slices); needed for them.
    dtype : str
        The raw slices' voxel type.
    byteorder : {"little", "big"}
        The raw slices' byte order.
    max_voxels : int
        The most voxels accepted.
    max_bytes : int, optional
        The most bytes the members may hold (default 8 per allowed voxel + 32 MiB).
    spacing : tuple of float, optional
        (dz, dy, dx); default (1, 1, 1), or the detached NRRD header's.

    Returns
    -------
    volume : numpy.ndarray
        3D (z = the slices in natural name order, y, x).
    meta : dict
        ``format`` ("stack"), ``kind`` ("image slices", "raw slices" or "detached NRRD"),
        ``slices``, ``dtype``, ``spacing`` and ``reoriented``.

    Raises
    ------
    VolumeError
        A corrupt or empty archive, too many entries, several ``.nhdr`` headers, image slices
        mixed with other files, raw slices without a matching layout (the message suggests
        one), a detached header's data file missing or outside the archive, or a slice's own
        problems (colour, size, dtype, frames).
    VolumeTooLargeError
        More voxels than ``max_voxels``, members over ``max_bytes``, or an archive that
        unpacks to more than the limit allows.
    """
    members = archive_members(path, max_voxels=max_voxels, max_bytes=max_bytes)
    headers = [n for n, _ in members if n.lower().endswith(".nhdr")]
    if len(headers) > 1:
        raise VolumeError(f"{_WHAT}: the archive holds {len(headers)} .nhdr headers; send one volume at a time")
    if headers:
        vol, meta, files = _detached_nrrd(members, headers[0], max_voxels, spacing)
        meta.update(format="stack", kind="detached NRRD", slices=files)
        return vol, meta
    members = sorted(members, key=lambda m: _natural_key(m[0]))
    images = [m for m in members if m[0].lower().endswith(IMAGE_SUFFIXES)]
    if images and len(images) != len(members):
        other = next(m[0] for m in members if not m[0].lower().endswith(IMAGE_SUFFIXES))
        raise VolumeError(f"{_WHAT}: the archive mixes image slices with other files (e.g. {_label(other)})")
    if images:
        vol, kind = _image_stack(images, max_voxels), "image slices"
    else:
        vol, kind = _raw_stack(members, shape, dtype, byteorder, max_voxels), "raw slices"
    vol = _finish(vol, _WHAT)
    return vol, {
        "format": "stack",
        "kind": kind,
        "slices": len(members),
        "dtype": str(vol.dtype),
        "spacing": spacing if spacing is not None else (1.0, 1.0, 1.0),
        "reoriented": "",
    }


def zip_holds_stack(zf: zipfile.ZipFile) -> bool:
    """Whether an open ``.zip`` (not an npz) is a slice stack rather than a DICOM series: none of its
    first :data:`_DICOM_PROBE` data members (in name order) has DICOM's ``DICM`` preamble (so a
    series with a thumbnail or a report beside its slices stays a series).

    Parameters
    ----------
    zf : zipfile.ZipFile
        The open archive.

    Returns
    -------
    bool
        False also when it holds no data members or an encrypted one (the DICOM reader then
        says what is wrong).
    """
    infos = [i for i in filter(_zip_data, zf.infolist()) if i.filename.lower().rsplit("/", 1)[-1] != "dicomdir"]
    if not infos:
        return False  # nothing to read: the DICOM reader says so
    for info in sorted(infos, key=lambda i: _natural_key(i.filename))[:_DICOM_PROBE]:
        if info.flag_bits & 0x1:
            return False  # the DICOM reader names the encrypted member
        with zf.open(info) as mf:
            if mf.read(132)[128:132] == b"DICM":
                return False
    return True


def stack_magic(head: bytes) -> bool:
    """Whether a file's first bytes are a tar's (``ustar`` at byte 257) or a bzip2 or xz stream's
    (a compressed tar; a gzip stream is told apart by :func:`tar_in_gzip`).

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return len(head) >= 262 and head[257:262] == b"ustar" or head.startswith((b"BZh", b"\xfd7zXZ\0"))


def tar_in_gzip(head: bytes) -> bool:
    """Whether the first inflated bytes of a gzip stream are a tar's (a ``.tar.gz`` by another name).

    Parameters
    ----------
    head : bytes
        The stream's first inflated bytes (512 are enough).

    Returns
    -------
    bool
    """
    return head[257:262] == b"ustar"


def tiff_magic(head: bytes) -> bool:
    """Whether a file's first bytes are a TIFF's (either byte order).

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return head.startswith((b"II*\0", b"MM\0*"))


def atlas_magic(head: bytes) -> bool:
    """Whether a file's first bytes are a PNG's (a single image: an atlas of slices).

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return head.startswith(b"\x89PNG")
