"""Volume readers: ``.npy``, ``.npz``, ``.nrrd``, ``.raw``, ``.nii``/``.nii.gz``, ``.mrc``,
a DICOM series uploaded as a ``.zip`` of slices, slice stacks (archives of image or raw
slices, detached NRRD headers, multi-page TIFF: :mod:`fvr_numba.io.stacks`), and zarr / OME-Zarr
stores (:mod:`fvr_numba.io.zarr`).

One module per format (:mod:`~fvr_numba.io.npy` for ``.npy``/``.npz``, :mod:`~fvr_numba.io.raw`,
:mod:`~fvr_numba.io.nrrd`, :mod:`~fvr_numba.io.nifti`, :mod:`~fvr_numba.io.mrc`,
:mod:`~fvr_numba.io.dicom`, :mod:`~fvr_numba.io.stacks` for slice archives, TIFF and atlases,
:mod:`~fvr_numba.io.zarr`)
over the shared plumbing of :mod:`~fvr_numba.io._common`; the format table in
:mod:`~fvr_numba.io.formats` lists them and derives :func:`detect_format`,
:func:`sniff_format` and :func:`read_volume` from its rows, and each row carries its format's
header reader, so :func:`read_header` (a file's shape and dtype from its header alone) and
:func:`predict_read_bytes` (the bytes reading it will hold at its peak) are loops over the table
(:mod:`~fvr_numba.io.header`).  The error types live in
:mod:`fvr_numba.errors` and the layout parsers in :mod:`fvr_numba.parsing`; this package
re-exports both.

Every reader returns ``(volume, meta)``: a 3D numpy array in memory order (z, y, x) and a dict
with ``format``, ``spacing`` (dz, dy, dx) and ``dtype`` (the file's own dtype).  A header that
states the voxel axes' directions (NIfTI sform/qform, NRRD ``space directions``, DICOM
ImageOrientationPatient, MRC MAPC/MAPR/MAPS) has the array reordered and flipped so its axes
run along +x, +y, +z of one patient frame, DICOM's LPS (x to the patient's left, y posterior,
z superior; NIfTI's RAS and the other NRRD spaces are converted)
(:func:`~fvr_numba.io._common._canonical`; ``meta["reoriented"]`` says what was done,
``meta["frame"]`` is ``"LPS"`` for them and None for volumes without a patient frame): a
volume stored radiologically, sagittally or in
another container is then never rendered as its mirror image, and the same scan gives the
same views from DICOM, NIfTI or NRRD.  Spacing comes
from the header (NRRD ``spacings``/``space directions``, NIfTI ``pixdim`` in mm, MRC voxel size,
DICOM ``PixelSpacing`` and the slice positions); a header whose spacing is zero, negative or not
a number is refused (:class:`VolumeError`) rather than silently replaced by 1.

The readers are written for untrusted input (the HTTP service feeds them uploads):

* sizes are checked *before* anything is allocated: a header that claims a huge shape over a
  tiny body is reported as truncated, a shape over ``max_voxels`` as too large;
* pickles are never loaded (``.npy`` object arrays are refused from the header alone);
* compressed data (``.nrrd`` gzip/bzip2, ``.nii.gz``) is decompressed with a bound: reading
  stops once the output reaches what the header's shape allows; every zip member (``.npz``,
  DICOM series, slice stacks, zipped zarr stores, and what sniffing looks at) is inflated by one
  bounded reader (:func:`open_zip`: deflate, bzip2 or lzma, never past its declared size, CRC
  checked), and zarr chunks decode at most to their chunk's size;
* every problem raises :class:`VolumeError` (a ``ValueError``) with a message naming the file's
  problem; :class:`UnsupportedFormatError` and :class:`VolumeTooLargeError` are subclasses the
  service maps to 415 and 413.

File names are only ever used to pick a reader by their suffix, never as paths.
"""

from __future__ import annotations

from ..errors import UnsupportedFormatError, VolumeError, VolumeTooLargeError
from ..parsing import parse_dtype, parse_shape, parse_spacing
from ._common import DEFAULT_MAX_VOXELS, MAX_ZIP_ENTRIES, SHEAR_TOL, Header, name_label, open_zip
from .demo import DEMO_PATH, load_demo
from .dicom import DICOM_SPACING_TOL, DICOM_TILT_TOL, read_dicom_zip
from .formats import (
    FORMATS,
    detect_format,
    format_names,
    formats_markdown,
    formats_text,
    read_volume,
    sniff_format,
)
from .header import HEADER_FORMATS, predict_read_bytes, read_header
from .mrc import read_mrc
from .nifti import read_nifti
from .npy import read_npy, read_npz
from .nrrd import read_nrrd, read_nrrd_stream
from .raw import read_raw
from .stacks import read_atlas, read_stack, read_tiff
from .zarr import read_zarr

__all__ = [
    "VolumeError",
    "UnsupportedFormatError",
    "VolumeTooLargeError",
    "parse_shape",
    "parse_dtype",
    "parse_spacing",
    "DEFAULT_MAX_VOXELS",
    "MAX_ZIP_ENTRIES",
    "SHEAR_TOL",
    "DICOM_SPACING_TOL",
    "DICOM_TILT_TOL",
    "FORMATS",
    "format_names",
    "formats_markdown",
    "formats_text",
    "detect_format",
    "sniff_format",
    "read_volume",
    "read_header",
    "predict_read_bytes",
    "Header",
    "HEADER_FORMATS",
    "read_npy",
    "read_npz",
    "read_nrrd",
    "read_nrrd_stream",
    "read_raw",
    "read_nifti",
    "read_mrc",
    "read_dicom_zip",
    "read_stack",
    "read_tiff",
    "read_atlas",
    "read_zarr",
    "open_zip",
    "name_label",
    "DEMO_PATH",
    "load_demo",
]
