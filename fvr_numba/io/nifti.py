"""NIfTI-1/2 single files, ``.nii`` and ``.nii.gz``, through nibabel (the ``[nifti]`` extra).

The header is read from the first bytes before anything else; a gzip stream is inflated with a
bound (at most what the header's shape needs, plus one byte to detect a bomb).  With an sform
or qform the voxels are put onto LPS (NIfTI's world is RAS) and the affine gives the spacing;
without either, the stored order and ``pixdim`` are used.
"""

from __future__ import annotations

import io
import os

import numpy as np

from ..errors import UnsupportedFormatError, VolumeError
from ._common import (
    _BOMB,
    _TO_LPS,
    DEFAULT_MAX_VOXELS,
    Header,
    _bound,
    _Bounded,
    _canonical,
    _check_shape,
    _finish,
    _problem,
    _read_into,
    _spacing,
)


def nifti_magic(head: bytes) -> bool:
    """Whether a file's first bytes are an uncompressed NIfTI-1 (``n+1`` at byte 344) or NIfTI-2
    (``n+2`` at byte 4) single file's.

    Parameters
    ----------
    head : bytes
        The file's first bytes (:func:`~fvr_numba.io.sniff_format` reads 1024).

    Returns
    -------
    bool
    """
    return len(head) >= 348 and head[344:348] == b"n+1\0" or head[4:12] == b"n+2\0\r\n\x1a\n"


def _nifti_header_info(head: bytes, what: str):
    """(header class, image class, vox_offset, nbytes) from the first bytes of a NIfTI file."""
    try:
        import nibabel as nib
    except ImportError:
        raise UnsupportedFormatError(
            "NIfTI needs the nibabel package: pip install nibabel "
            "(or, in the project's folder, .venv/bin/pip install -e '.[nifti]')"
        ) from None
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


def _layout(fh, max_voxels: int, problems: list | None = None) -> dict:
    """The header read and checked (a gzip stream opened with a bound): what the reader and
    :func:`nifti_header` need before the data."""
    what = ".nii"
    gz = fh.read(2) == b"\x1f\x8b"
    fh.seek(0)
    if gz:
        what = ".nii.gz"
        stream = _Bounded(fh, "gzip", what)
        head = stream.read(540)
    else:
        stream = None
        head = fh.read(540)
    hcls, icls, vox_offset, shape, dtype, pix = _nifti_header_info(head, what)
    if len(shape) != 3:
        raise VolumeError(f"{what}: expected a 3D volume, the header declares shape {shape}")
    nbytes = _check_shape(shape, dtype, max_voxels, what)
    if vox_offset < len(head) and vox_offset < 348 or vox_offset > 1 << 24:
        raise VolumeError(f"{what}: invalid vox_offset {vox_offset}")
    total = vox_offset + nbytes
    if not gz:
        size = os.fstat(fh.fileno()).st_size
        if size < total:
            msg = (
                f"{what}: truncated: header declares shape {shape} {dtype} ({nbytes:,} bytes at "
                f"offset {vox_offset}) but the file has {size:,} bytes"
            )
            _problem(problems, VolumeError(msg))
    scaled = False
    try:
        slope, inter = hcls.from_fileobj(io.BytesIO(head[: hcls.sizeof_hdr]), check=False).get_slope_inter()
        scaled = slope not in (None, 1.0) or inter not in (None, 0.0)  # nibabel then gives float64
    except Exception:
        scaled = True
    return {
        "what": what,
        "gz": gz,
        "stream": stream,
        "head": head,
        "icls": icls,
        "shape": shape,
        "dtype": dtype,
        "pix": pix,
        "nbytes": nbytes,
        "total": total,
        "scaled": scaled,
    }


def nifti_header(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None) -> Header:
    """A NIfTI file's header (a gzipped one's first bytes inflated, with a bound), checked as
    :func:`read_nifti` checks it.

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the header's (not read here).

    Returns
    -------
    Header
        The stored (z, y, x) shape, dtype and the bytes :func:`read_nifti` holds at its peak.

    Raises
    ------
    UnsupportedFormatError
        nibabel is not installed.
    VolumeError, VolumeTooLargeError
        As :func:`read_nifti` for the header (and an uncompressed file shorter than it declares).
    """
    problems = []
    with open(path, "rb") as fh:
        lay = _layout(fh, max_voxels, problems)
    shape, dtype, nbytes, total = lay["shape"], lay["dtype"], lay["nbytes"], lay["total"]
    voxels = nbytes // dtype.itemsize
    # the file's bytes (inflated: pieces, then joined), nibabel's array (float64 when scaled),
    # its copies onto LPS and into C order, the checks
    data = total * (3 if lay["gz"] else 2)
    arr = 8 * voxels if lay["scaled"] else nbytes
    bound = _bound(arr, voxels, 3, floats=lay["scaled"] or dtype.kind == "f", extra=data)
    return Header(tuple(reversed(shape)), dtype.newbyteorder("="), bound, problems[0] if problems else None)


def read_nifti(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, spacing=None):
    """A NIfTI-1/2 single file, plain or gzipped (told by its first bytes) -> ``(volume, meta)``.

    Parameters
    ----------
    path : str or path-like
        The file.
    max_voxels : int
        The most voxels accepted, checked from the header before the data are read.
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the header's (whose own spacing is then not checked).

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x) (a trailing time axis of length 1 is dropped), onto LPS when an sform or
        qform is given (``meta["reoriented"]``).
    meta : dict
        ``format`` ("nii" or "nii.gz"), ``spacing`` (mm: metres and microns are converted),
        ``dtype`` and ``reoriented``.

    Raises
    ------
    UnsupportedFormatError
        nibabel is not installed.
    VolumeError
        Not a NIfTI-1/2 single file (a .hdr/.img pair is refused), an invalid header, spacing or
        vox_offset, not 3D, a sheared affine, truncated or corrupt data, or gzip data holding
        more than the header allows.
    VolumeTooLargeError
        More voxels than ``max_voxels``.
    """
    given = spacing
    with open(path, "rb") as fh:
        lay = _layout(fh, max_voxels)
        what, gz, stream, head, total = lay["what"], lay["gz"], lay["stream"], lay["head"], lay["total"]
        icls, dtype, (pixdim, units) = lay["icls"], lay["dtype"], lay["pix"]
        if gz:
            rest = stream.read(total - len(head)) if total > len(head) else b""
            data = (head + rest)[:total]
            del rest
            if len(data) == total and len(head) <= total and stream.read(1):
                raise VolumeError(f"{what}: {_BOMB}")
        else:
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
    meta = {
        "format": "nii.gz" if gz else "nii",
        "spacing": spacing,
        "dtype": str(dtype.newbyteorder("=")),
        "reoriented": "",
    }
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
