"""The format table: one ordered row per format the readers know, and everything derived from
it -- :func:`format_names` (and :data:`FORMATS`), :func:`detect_format`, :func:`sniff_format`,
:func:`read_volume`, the message for an unsupported file, and the README's table of formats
(:func:`formats_markdown`).  Adding a format is one module (its reader and its sniffing
predicates) and one :class:`Format` row in :data:`TABLE`.

How a file's format is found (:func:`sniff_format`):

1. a directory goes to the first row with a ``store`` predicate whose suffix its name ends
   with or whose predicate accepts it (no row has one yet; a zarr store would); any other
   directory fails to open, as a directory always has;
2. its name: the row one of whose ``suffixes`` the name ends with (no suffix in the table ends
   another, so the order does not matter); a :class:`Container`'s generic suffix (``.zip``)
   names only the container; a row's ``refuse`` suffixes are an error giving its reason (a
   single DICOM file);
3. its first bytes: a container's magic (zip, gzip), else the rows' ``magic`` predicates, by
   ``rank`` (lowest first), then in table order;
4. a container found by its generic suffix or its magic alone is opened (bounded: a zip's entry
   count is read from its end record first, a gzip stream gives at most 512 bytes from its first
   64 KiB) and the rows' ``inside[container]`` predicates are asked, by rank: the first that
   claims it, else the container's ``otherwise``; ``unreadable`` when it cannot be opened (for
   a zip: none, the failure is the answer -- a corrupt zip is reported as one, whichever reader
   it was meant for).  A zip is opened with :func:`~fvr_numba.io.open_zip`, so what the
   predicates read of its members is inflated with a bound whatever their method.

:func:`detect_format` is steps 2 and 3 (it has no file to open): a container found there gives
its ``by_name`` or ``by_magic`` format.
"""

from __future__ import annotations

import contextlib
import os
import zipfile
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UnsupportedFormatError, VolumeError
from ..parsing import parse_spacing
from . import dicom, mrc, nifti, npy, nrrd, raw, stacks, zarr
from ._common import DEFAULT_MAX_VOXELS, MAX_ZIP_ENTRIES, _zip_entries, open_zip

#: The keywords of :func:`read_volume` a row's reader may take (besides ``max_voxels``, which
#: every reader takes).
PARAMS = ("name", "shape", "dtype", "byteorder", "array", "max_bytes", "spacing", "level", "lazy")


@dataclass(frozen=True, eq=False)
class Format:
    """One row of the format table.

    Attributes
    ----------
    name : str
        The name :func:`read_volume` (``fmt=``), the CLI and the service (``format=``) use.
    read : callable
        ``read(path, *, max_voxels, **params) -> (volume, meta)``.
    header : callable, optional
        ``header(path, *, max_voxels, **params) -> Header`` (:class:`~fvr_numba.io.Header`):
        what the file's header says without its data -- the shape and dtype when it gives them,
        and the bytes reading it holds at its peak -- raising the reader's errors for what the
        header shows is wrong; :func:`~fvr_numba.io.read_header` and
        :func:`~fvr_numba.io.predict_read_bytes` loop over the rows for it.
    header_shape : bool
        Whether ``header`` gives the shape and dtype (:data:`~fvr_numba.io.HEADER_FORMATS`);
        False: only the read's bound (the slices say the rest).
    params : tuple of str
        The :data:`PARAMS` the reader takes, passed on by :func:`read_volume` (``name``, the
        upload's name for its messages, ``shape``,
        ``dtype`` and ``byteorder`` for raw voxels, ``array`` for an npz member, ``max_bytes``
        for an archive's inflated size, ``spacing`` to replace the header's, ``level`` for a
        multiscale image's level, ``lazy`` to read chunk by chunk).
    suffixes : tuple of str
        Lower-case name endings that select the row.
    magic : callable, optional
        ``magic(head) -> bool`` on the file's first 1024 bytes.
    inside : mapping
        Container name -> ``predicate(what the container shows) -> bool`` (an open
        :class:`zipfile.ZipFile` for ``zip``, the first inflated bytes for ``gzip``): whether
        a container whose name does not say is this format.
    store : callable, optional
        ``store(directory) -> bool``, for a format kept as a directory (a zarr store, say).
    rank : int
        The order of content sniffing (``magic``, ``inside``): lowest first, then table order.
        Formats whose signatures are looser go later (a slice stack's: a tar's ``ustar`` at
        byte 257, a bare bzip2 or xz stream, a zip holding no DICOM preamble), a PNG's first.
    refuse : tuple, optional
        ``(suffixes, reason)``: names this format's reader cannot take, refused with the reason.
    expect : str, optional
        How the message for an unsupported file names the format (bare suffixes are listed
        first, then the descriptions); None: not named.
    label, notes : str
        The format's line in the README's table of formats (rows with the same label and notes
        share one line).
    """

    name: str
    read: Callable[..., tuple]
    params: tuple[str, ...] = ()
    header: Callable[..., object] | None = None
    header_shape: bool = True
    suffixes: tuple[str, ...] = ()
    magic: Callable[[bytes], bool] | None = None
    inside: Mapping[str, Callable[[object], bool]] = field(default_factory=dict)
    store: Callable[[Path], bool] | None = None
    rank: int = 0
    refuse: tuple[tuple[str, ...], str] | None = None
    expect: str | None = None
    label: str = ""
    notes: str = ""

    def __post_init__(self):
        unknown = set(self.params) - set(PARAMS)
        if unknown:
            raise ValueError(f"format {self.name!r}: unknown reader parameters {sorted(unknown)}; known: {PARAMS}")


@dataclass(frozen=True, eq=False)
class Container:
    """A wrapper that several formats share (zip: npz, DICOM series, slice stacks; gzip: NIfTI,
    tarred slices): found by a generic suffix or its magic bytes, its format is told by opening
    it and asking the rows' ``inside`` predicates.

    Attributes
    ----------
    name : str
        The key of the rows' ``inside`` predicates.
    magic : callable
        ``magic(head) -> bool`` on the file's first bytes.
    look : callable
        ``look(path)``: a context manager giving what the rows' predicates are asked about
        (None: too large to look into, the format is then ``otherwise``).
    errors : tuple of exception types
        The failures of ``look`` (and of the predicates) that mean ``unreadable``.
    otherwise : str
        The format when no row claims the contents.
    unreadable : str or None
        The format whose reader reports a container that cannot be opened; None: the failure is
        raised as a :class:`~fvr_numba.errors.VolumeError` saying so.
    by_magic : str
        What :func:`detect_format` (which opens nothing) answers for the magic bytes.
    suffixes : tuple of str
        Generic name endings that name only the container.
    by_name : str, optional
        What :func:`detect_format` answers for those suffixes.
    """

    name: str
    magic: Callable[[bytes], bool]
    look: Callable
    errors: tuple[type[BaseException], ...]
    otherwise: str
    unreadable: str | None
    by_magic: str
    suffixes: tuple[str, ...] = ()
    by_name: str | None = None


@contextlib.contextmanager
def _look_zip(path):
    with open(path, "rb") as fh:
        if _zip_entries(fh, ".zip") > MAX_ZIP_ENTRIES:
            yield None  # its reader refuses it with the reason
            return
        with open_zip(fh, ".zip") as zf:
            yield zf


@contextlib.contextmanager
def _look_gzip(path):
    with open(path, "rb") as fh:
        yield zlib.decompressobj(wbits=47).decompress(fh.read(1 << 16), 512)


#: The containers, by the order their magic is tried (before the rows'; they start at byte 0
#: and so do the rows' that could be confused with them).
CONTAINERS: tuple[Container, ...] = (
    Container(
        "zip",
        magic=lambda head: head.startswith(b"PK\x03\x04"),
        look=_look_zip,
        errors=(VolumeError, zipfile.BadZipFile, OSError, ValueError, EOFError, RuntimeError, NotImplementedError),
        otherwise="dicom",
        unreadable=None,
        by_magic="npz",
        suffixes=(".zip",),
        by_name="dicom",
    ),
    Container(
        "gzip",
        magic=lambda head: head.startswith(b"\x1f\x8b"),
        look=_look_gzip,
        errors=(zlib.error, OSError),
        otherwise="nii.gz",
        unreadable="nii.gz",
        by_magic="nii.gz",
    ),
)

_NIFTI_LABEL = "`.nii`, `.nii.gz`"
_NIFTI_NOTES = (
    "NIfTI-1/2 single files via nibabel (`pip install nibabel`); a trailing "
    "time axis of length 1 is dropped; with an sform or qform the voxels are reordered and "
    "flipped to LPS (nearest axes, like nibabel's `as_closest_canonical` but onto DICOM's "
    "frame; an oblique grid keeps its rotation, a sheared one is a 400) and the affine gives "
    "the spacing, without either the stored order and `pixdim` are used"
)

#: The format table, in the order of :func:`format_names` (the service's ``format=`` values).
TABLE: tuple[Format, ...] = (
    Format(
        "npy",
        npy.read_npy,
        header=npy.npy_header,
        suffixes=(".npy",),
        magic=npy.npy_magic,
        expect=".npy",
        label="`.npy`",
        notes="3D numeric; `allow_pickle` is never used, object arrays are refused from the header",
    ),
    Format(
        "npz",
        npy.read_npz,
        params=("array",),
        header=npy.npz_header,
        suffixes=(".npz",),
        inside={"zip": npy.npz_in_zip},
        expect=".npz",
        label="`.npz`",
        notes="the first array, or `array=NAME`; members are size-checked before decompressing",
    ),
    Format(
        "nrrd",
        nrrd.read_nrrd,
        params=("spacing",),
        header=nrrd.nrrd_header,
        suffixes=(".nrrd", ".nhdr"),
        magic=nrrd.nrrd_magic,
        expect=".nrrd",
        label="`.nrrd`",
        notes=(
            "`raw`, `gzip`, `bzip2` or `ascii` encoding, either endianness, `spacings` or `space "
            "directions` (axes that run backwards or in another order are put along +x, +y, +z of "
            "LPS — RAS and LAS spaces are converted — or of the space's own axes when it is not "
            "anatomical; a sheared grid is a 400); detached headers (`.nhdr` + data file) are "
            "refused"
        ),
    ),
    Format(
        "raw",
        raw.read_raw,
        params=("shape", "dtype", "byteorder"),
        header=raw.raw_header,
        suffixes=(".raw",),
        expect=".raw",
        label="`.raw`",
        notes="needs `shape=z,y,x`, `dtype` (uint8 … float64) and `byteorder`; the size must match exactly",
    ),
    Format(
        "nii",
        nifti.read_nifti,
        params=("spacing",),
        header=nifti.nifti_header,
        suffixes=(".nii",),
        magic=nifti.nifti_magic,
        expect=".nii",
        label=_NIFTI_LABEL,
        notes=_NIFTI_NOTES,
    ),
    Format(
        "nii.gz",
        nifti.read_nifti,
        params=("spacing",),
        header=nifti.nifti_header,
        suffixes=(".nii.gz",),  # gzip: the container's
        expect=".nii.gz",
        label=_NIFTI_LABEL,
        notes=_NIFTI_NOTES,
    ),
    Format(
        "mrc",
        mrc.read_mrc,
        params=("spacing",),
        header=mrc.mrc_header,
        suffixes=(".mrc", ".map", ".rec"),
        magic=mrc.mrc_magic,
        expect=".mrc",
        label="`.mrc`",
        notes=(
            "modes 0, 1, 2, 6, 12 via mrcfile (`pip install mrcfile`), voxel size as "
            "spacing, MAPC/MAPR/MAPS axis orders applied"
        ),
    ),
    Format(
        "dicom",
        dicom.read_dicom_zip,
        params=("max_bytes", "spacing"),  # .zip: the container's
        header=dicom.dicom_header,
        header_shape=False,
        refuse=(dicom.SINGLE_FILE_SUFFIXES, dicom.SINGLE_FILE),
        expect="a .zip of DICOM slices",
        label="`.zip` (DICOM)",
        notes=(
            "a series of single-frame slices (`pip install pydicom`): sorted by "
            "ImagePositionPatient along the slice normal; spacing is the uniform slice step plus "
            "PixelSpacing; values are stored × RescaleSlope + RescaleIntercept (HU); sagittal and "
            "coronal series are turned onto LPS like an axial one. Non-DICOM members are ignored; "
            "uneven spacing, a gantry tilt, mixed sizes or series, or fewer than 2 slices give a "
            "400"
        ),
    ),
    Format(
        "stack",
        stacks.read_stack,
        params=("shape", "dtype", "byteorder", "max_bytes", "spacing"),
        header=stacks.stack_header,
        header_shape=False,
        suffixes=stacks.ARCHIVE_SUFFIXES,
        magic=stacks.stack_magic,
        inside={"zip": stacks.zip_holds_stack, "gzip": stacks.tar_in_gzip},
        rank=1,
        expect="a .zip/.tar(.gz) of slices",
        label="slice stacks: `.zip`, `.tar`, `.tar.gz`/`.tgz`, `.tar.bz2`, `.tar.xz`",
        notes=(
            "how most classic volumes are published (`fvr_numba/io/stacks.py`): **image slices** "
            "(PNG, TIFF, BMP, PNM, JPEG; grey, or colour whose channels are equal), **raw slices** "
            "without a header (give `shape=z,y,x`, `dtype`, `byteorder` as for `.raw`; without them "
            "the 400 says so and, for square slices of equal size, suggests a shape, dtype and byte "
            "order — the one under which a slice is smooth — which the page fills in for you to "
            "check), or a **detached NRRD header** (`.nhdr`) with its data files (`data file:` a "
            "name, a `%d` pattern or `LIST`), looked up inside the archive only. Slices are ordered "
            "by name in natural order (`s2` before `s10`); text, JSON, `__MACOSX/` and the like are "
            "ignored, any other stray file is an error naming it. A `.zip` whose members carry "
            "DICOM's `DICM` preamble is read as a DICOM series instead"
        ),
    ),
    Format(
        "tiff",
        stacks.read_tiff,
        params=("shape", "spacing"),
        header=stacks.tiff_header,
        header_shape=False,
        suffixes=stacks.TIFF_SUFFIXES,
        magic=stacks.tiff_magic,
        expect=".tif",
        label="`.tif`, `.tiff`",
        notes=(
            "a multi-page TIFF, one page a slice (Pillow): 8/16-bit grey, 32-bit integer or float; "
            "spacing 1 unless given"
        ),
    ),
    Format(
        "atlas",
        stacks.read_atlas,
        params=("shape", "spacing"),
        header=stacks.atlas_header,
        header_shape=False,
        suffixes=stacks.ATLAS_SUFFIXES,
        magic=stacks.atlas_magic,
        rank=-1,
        label="atlas: `.png`, `.tif` (one page), `.jpg`, `.bmp`, `.pgm`",
        notes=(
            "one image holding the slices as tiles, row by row (as WebGL volume renderers store "
            "them): give `shape=z,y,x` for z tiles of y × x (spare tiles after the z-th are "
            "ignored); without it a 400 that says so, and the page asks"
        ),
    ),
    Format(
        "zarr",
        zarr.read_zarr,
        params=("name", "array", "spacing", "level", "lazy"),
        header=zarr.zarr_header,
        suffixes=(".zarr",),
        store=zarr.is_zarr_dir,
        inside={"zip": zarr.is_zarr_zip},
        expect="a .zarr store",
        label="`.zarr` (a directory), or a zipped store (`.zip`); OME-Zarr 0.4 / 0.5",
        notes=(
            "zarr v2 and v3 stores via zarr-python (`pip install 'zarr>=3,<3.2'`): one 3D array, "
            "the one named by `array=NAME`, or an **OME-Zarr** image — `multiscales` in `.zattrs` "
            "(0.4) or under `ome` in `zarr.json` (0.5); its `axes` put z, y, x in numpy order "
            "(time and channel axes of length 1 are dropped), each level's `coordinateTransformations` "
            "scale and the axes' units (converted to mm) give the spacing, and the finest level that "
            "fits the voxel limit is read (or `level=N`). A zipped store may sit at the zip's root or "
            "in one folder. Read chunk by chunk (`read_volume(..., lazy=True)` feeds the streaming "
            "`prepare`); a chunk that fails to decode is a 400; chunks the store lacks are zarr's "
            "fill value, counted in `missing_chunks`"
        ),
    ),
)


def format_names() -> tuple[str, ...]:
    """The formats :func:`read_volume` knows, in table order.

    Returns
    -------
    tuple of str
        ``("npy", "npz", "nrrd", "raw", "nii", "nii.gz", "mrc", "dicom", "stack", "tiff",
        "atlas")``: the values of ``fmt=``, the CLI and the service's ``format=``.
    """
    return tuple(row.name for row in TABLE)


#: :func:`format_names` when the module was imported (the name the service and older code use).
FORMATS = format_names()


def formats_markdown() -> str:
    """The README's table of formats, from the rows' ``label`` and ``notes``.

    Returns
    -------
    str
        A Markdown table (header and one line per format; consecutive rows with the same label
        and notes, ``nii`` and ``nii.gz``, share a line), ending with a newline.
    """
    lines = ["| format | notes |", "|---|---|"]
    last = None
    for row in TABLE:
        doc = (row.label, row.notes)
        if row.label and doc != last:
            lines.append(f"| {row.label} | {row.notes} |")
        last = doc
    return "\n".join(lines) + "\n"


def _ranked(rows=None) -> list[Format]:
    return sorted(TABLE if rows is None else rows, key=lambda row: row.rank)


def _row(fmt) -> Format | None:
    return next((row for row in TABLE if row.name == fmt), None)


def formats_text() -> str:
    """The formats in one line, as the message for an unsupported file and the CLI's help say it.

    Returns
    -------
    str
        The rows' ``expect`` texts, bare suffixes first, e.g. ``".npy, .npz, …, or a .zarr store"``.
    """
    named = [row.expect for row in TABLE if row.expect]
    named = [e for e in named if e.startswith(".")] + [e for e in named if not e.startswith(".")]
    return f"{', '.join(named[:-1])}, or {named[-1]}"


def _unsupported(name: str | None) -> UnsupportedFormatError:
    shown = name if name and len(name) <= 80 else (name[:77] + "..." if name else "(no name)")
    return UnsupportedFormatError(f"unsupported file {shown!r}: expected {formats_text()}")


def _detect(name: str | None, head: bytes) -> tuple[str, Container | None]:
    """(format, the container when only its generic suffix or magic said so, else None)."""
    n = (name or "").lower().strip()
    for row in TABLE:
        if row.suffixes and n.endswith(row.suffixes):
            return row.name, None
    for c in CONTAINERS:
        if c.suffixes and n.endswith(c.suffixes):
            return c.by_name, c
    for row in TABLE:
        if row.refuse is not None and n.endswith(row.refuse[0]):
            raise UnsupportedFormatError(row.refuse[1])
    for c in CONTAINERS:
        if c.magic(head):
            return c.by_magic, c
    for row in _ranked():
        if row.magic is not None and row.magic(head):
            return row.name, None
    raise _unsupported(name)


def _look_inside(c: Container, path) -> str:
    """The format of a container whose name does not say (:class:`Container`)."""
    try:
        with c.look(path) as seen:
            if seen is None:
                return c.otherwise
            for row in _ranked():
                claims = row.inside.get(c.name)
                if claims is not None and claims(seen):
                    return row.name
            return c.otherwise
    except c.errors as exc:
        if c.unreadable is not None:
            return c.unreadable
        if isinstance(exc, VolumeError):
            raise
        shown = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise VolumeError(f".{c.name}: not a valid {c.name} archive ({type(exc).__name__}: {shown[:200]})") from None


def detect_format(name: str | None, head: bytes = b"") -> str:
    """The format from a file name's suffix, else from the first bytes; raises
    :class:`UnsupportedFormatError`.  The name is only matched, never used as a path.

    Parameters
    ----------
    name : str or None
        The file's name (case and surrounding blanks are ignored).
    head : bytes
        The file's first bytes (1024 are enough), for a name that does not say.

    Returns
    -------
    str
        One of :func:`format_names`.  Without the file to open, a ``.zip`` is taken for a DICOM
        series, zip bytes for an ``.npz`` and gzip bytes for a ``.nii.gz``
        (:func:`sniff_format` looks inside).

    Raises
    ------
    UnsupportedFormatError
        Neither the name nor the bytes are a known format's, or the name is one refused with a
        reason (a single DICOM slice).
    """
    return _detect(name, head)[0]


def sniff_format(path, name: str | None) -> str:
    """:func:`detect_format` from the name and the file's first bytes; a zip whose name does
    not say npz is sniffed (npz, slice stack or DICOM series), and so is a gzip stream whose
    name says neither .nii.gz nor an archive (a tar inside: a slice stack).

    Parameters
    ----------
    path : str or path-like
        The file (read: its first 1024 bytes, and a zip's directory or a gzip stream's first
        inflated bytes when the name does not say).
    name : str or None
        The name to match (an upload's file name; it is never used as a path).

    Returns
    -------
    str
        One of :func:`format_names`.

    Raises
    ------
    UnsupportedFormatError
        As :func:`detect_format`.
    VolumeError
        A zip (found by its name or its bytes) that cannot be read: not a valid zip, or a
        member that is corrupt or inflates past its declared size.
    OSError
        The file cannot be opened.
    """
    stores = [row for row in TABLE if row.store is not None]
    if stores and os.path.isdir(path):
        n = (name or "").lower().strip()
        for row in _ranked(stores):
            if row.suffixes and n.endswith(row.suffixes) or row.store(Path(path)):
                return row.name
    with open(path, "rb") as fh:
        head = fh.read(1024)
    fmt, container = _detect(name, head)
    if container is not None:
        fmt = _look_inside(container, path)
    return fmt


def resolve_row(path, name: str | None, fmt: str | None) -> Format:
    """The table's row for a file: ``fmt``'s, else the one :func:`sniff_format` finds.

    Parameters
    ----------
    path : str or path-like
        The file.
    name : str or None
        The name whose suffix picks the row (default the path's).
    fmt : str or None
        The format, one of :func:`format_names`, instead of sniffing.

    Returns
    -------
    Format

    Raises
    ------
    UnsupportedFormatError
        An unknown ``fmt`` or a file of no known format.
    VolumeError
        A zip that cannot be read (:func:`sniff_format`).
    """
    if fmt is None:
        fmt = sniff_format(path, name if name is not None else Path(path).name)
    row = _row(fmt)
    if row is None:
        raise UnsupportedFormatError(f"unknown format {fmt!r}; expected one of {format_names()}")
    return row


def row_params(row: Format, given: Mapping[str, object]) -> dict:
    """The keywords of ``given`` (:data:`PARAMS`) the row's reader and header take.

    Parameters
    ----------
    row : Format
        The row.
    given : mapping
        Every :data:`PARAMS` name to its value.

    Returns
    -------
    dict
    """
    return {k: given[k] for k in row.params}


def read_volume(
    path,
    *,
    name: str | None = None,
    fmt: str | None = None,
    shape=None,
    dtype="uint16",
    byteorder: str = "little",
    array: str | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    spacing=None,
    max_bytes: int | None = None,
    level: int | None = None,
    lazy: bool = False,
):
    """Read a volume file -> ``(volume (z, y, x), meta)``.

    ``name`` (default: the path's name) picks the reader by suffix, or ``fmt`` names it
    (one of :data:`FORMATS`).  ``.raw`` needs ``shape`` (z, y, x), ``dtype`` and ``byteorder``
    (so do raw slices in an archive); ``.npz`` takes the first array or the one named ``array``;
    a ``.zip`` is a DICOM series or a slice stack, a ``.tar(.gz)`` a slice stack, a ``.tif``
    a multi-page TIFF, and a single image (or a one-page TIFF) an atlas of z tiles of y x x
    given ``shape`` (:mod:`fvr_numba.io.stacks`).
    ``spacing`` (dz, dy, dx) replaces the file's voxel spacing (a header whose own spacing is
    invalid is then accepted); ``max_bytes`` bounds a DICOM archive's inflated size.

    Parameters
    ----------
    path : str or path-like
        The file.
    name : str, optional
        The name whose suffix picks the reader (an upload's file name); default the path's.
    fmt : str, optional
        The format, one of :func:`format_names`, instead of sniffing.
    shape : str or sequence, optional
        (z, y, x) for raw voxels (``.raw``, raw slices) and an atlas's tiles.
    dtype : str
        The raw voxels' type (:func:`~fvr_numba.parsing.parse_dtype`).
    byteorder : {"little", "big"}
        The raw voxels' byte order.
    array : str, optional
        The ``.npz`` member to read.
    max_voxels : int
        The most voxels accepted, checked before anything large is allocated.
    spacing : str or sequence, optional
        (dz, dy, dx) replacing the file's (:func:`~fvr_numba.parsing.parse_spacing`).
    max_bytes : int, optional
        The most bytes an archive's members may inflate to (DICOM series, slice stacks).
    level : int, optional
        A multiscale image's level (OME-Zarr; 0 is the finest); default the finest that fits
        ``max_voxels``.
    lazy : bool
        For formats read chunk by chunk (zarr): return the array unread
        (:class:`~fvr_numba.io.zarr.LazyVolume`, sliced on demand, for the streaming
        :func:`~fvr_numba.prepare`) instead of a numpy array.  Other formats ignore it.

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), native byte order, C order, finite (a lazy array with ``lazy=True`` for
        zarr: its values are checked as they are read).
    meta : dict
        ``format``, ``spacing`` (dz, dy, dx), ``dtype`` (the file's) and what the reader adds
        (``reoriented``, ``frame``: "LPS" or None, ``slices``, ...).

    Raises
    ------
    UnsupportedFormatError
        An unknown ``fmt``, a file of no known format, or a reader whose optional library is
        not installed.
    VolumeTooLargeError
        More voxels than ``max_voxels`` (or an archive over its byte budget).
    VolumeError
        Anything else wrong with the file or the parameters (the reader's message says what).
    """
    path = Path(path)
    if spacing is not None:
        spacing = parse_spacing(spacing)
    row = resolve_row(path, name, fmt)
    given = {
        "name": name if name is not None else path.name,
        "shape": shape,
        "dtype": dtype,
        "byteorder": byteorder,
        "array": array,
        "max_bytes": max_bytes,
        "spacing": spacing,
        "level": level,
        "lazy": lazy,
    }
    vol, meta = row.read(path, max_voxels=int(max_voxels), **row_params(row, given))
    if spacing is not None:
        meta["spacing"] = spacing
    meta.setdefault("frame", None)  # npy, npz, raw, slice stacks, TIFF, atlases: no patient frame
    return vol, meta
