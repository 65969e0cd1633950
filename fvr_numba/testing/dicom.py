"""DICOM series for tests: CT slices written with pydicom (Explicit VR Little Endian, with the
128-byte preamble) and zipped in memory, the way a series is uploaded.  Needs ``pydicom``.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

CT_IMAGE = "1.2.840.10008.5.1.4.1.1.2"


def stored_pixels(k, shape=(16, 20)):
    """Slice k's stored values: distinct per slice and per pixel, so any reordering shows."""
    rows, cols = shape
    y, x = np.mgrid[0:rows, 0:cols]
    return (100 * k + 3 * y + x).astype(np.int16)


def dicom_slice(
    k,
    *,
    shape=(16, 20),
    ipp=None,
    iop=(1, 0, 0, 0, 1, 0),
    pixel_spacing=(0.8, 0.6),
    dz=1.5,
    slope=1.0,
    intercept=-1024.0,
    series=None,
    pixels=None,
    extra=None,
    unsigned=False,
):
    """One CT slice as DICOM bytes (with the 128-byte preamble and DICM prefix)."""
    rows, cols = shape
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CT_IMAGE
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CT_IMAGE
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.SeriesInstanceUID = series or "1.2.3.4.5"
    ds.InstanceNumber = k + 1
    if ipp is None:
        n = np.cross(iop[:3], iop[3:])
        ipp = list(np.array([-10.0, -20.0, 5.0]) + k * dz * n)
    if ipp is not False:
        ds.ImagePositionPatient = [f"{v:.6f}" for v in ipp]
    if iop is not False:
        ds.ImageOrientationPatient = [f"{v:.6f}" for v in iop]
    if pixel_spacing is not False:
        ds.PixelSpacing = [f"{v:g}" for v in pixel_spacing]
    ds.SliceThickness = f"{dz:g}"
    ds.RescaleSlope = f"{slope:g}"
    ds.RescaleIntercept = f"{intercept:g}"
    ds.Rows, ds.Columns = rows, cols
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
    ds.PixelRepresentation = 0 if unsigned else 1
    px = stored_pixels(k, shape) if pixels is None else pixels
    ds.PixelData = px.astype("<u2" if unsigned else "<i2").tobytes()
    for key, v in (extra or {}).items():
        setattr(ds, key, v)
    bio = io.BytesIO()
    try:
        pydicom.dcmwrite(bio, ds, enforce_file_format=True)
    except TypeError:  # pydicom 2.x
        ds.is_little_endian, ds.is_implicit_VR = True, False
        ds.preamble = b"\0" * 128
        pydicom.dcmwrite(bio, ds, write_like_original=False)
    data = bio.getvalue()
    assert data[128:132] == b"DICM"
    return data


def zip_series(members, compression=zipfile.ZIP_DEFLATED):
    """A zip (bytes) of (name, data) members; data None makes an empty entry (a folder when the name ends with /)."""
    bio = io.BytesIO()
    with zipfile.ZipFile(bio, "w", compression) as zf:
        for name, data in members:
            if data is None:
                zf.writestr(zipfile.ZipInfo(name), b"")  # a directory entry when name ends with /
            else:
                zf.writestr(name, data)
    return bio.getvalue()


def series(n=8, order=None, **kw):
    """n slices of :func:`dicom_slice` as (name, bytes) members, in ``order`` (default 0..n-1)."""
    order = list(range(n)) if order is None else order
    return [(f"series/IM{k:04d}.dcm", dicom_slice(k, **kw)) for k in order]
