"""DICOM series uploaded as a ``.zip`` of single-frame slices, through pydicom (the ``[dicom]``
extra): slices sorted along the slice normal, spacing from the slice positions and
PixelSpacing, values rescaled (Hounsfield units for CT), the stacked axes put onto LPS."""

from __future__ import annotations

import io
import math
import zipfile
import zlib

import numpy as np

from ..errors import UnsupportedFormatError, VolumeError, VolumeTooLargeError
from ._common import DEFAULT_MAX_VOXELS, _canonical, _check_shape, _finish, _spacing, name_label, open_zip

#: The single-file suffixes refused (one file is one slice: a series comes as a .zip).
SINGLE_FILE_SUFFIXES = (".dcm", ".dicom", ".ima")
#: Why a single DICOM file is refused.
SINGLE_FILE = "a single DICOM file is one slice: upload the whole series as a .zip of its slices"
#: Header bytes allowed for a whole series on top of its pixels (4 bytes a voxel) when inflating.
_DICOM_HEADER_BYTES = 32 << 20
_DICOM_SKIP = ("__macosx/", "dicomdir")
#: Tolerances: relative slice/pixel spacing, direction cosines, and the sine of a tilt angle.
DICOM_SPACING_TOL = 1e-2
DICOM_TILT_TOL = 1e-2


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
        raise VolumeError(
            f"{what}: slice {label}: a multi-frame image ({frames} frames); upload a series of single-frame slices"
        )
    ipp = _dicom_floats(ds, "ImagePositionPatient", 3, label, what)
    iop = _dicom_floats(ds, "ImageOrientationPatient", 6, label, what)
    ps = _dicom_floats(ds, "PixelSpacing", 2, label, what)
    if ipp is None or iop is None:
        raise VolumeError(
            f"{what}: slice {label} lacks ImagePositionPatient/ImageOrientationPatient, "
            f"so the slices cannot be ordered in space"
        )
    if ps is None:
        raise VolumeError(f"{what}: slice {label} lacks PixelSpacing")
    if not all(v > 0 for v in ps):
        raise VolumeError(f"{what}: slice {label}: PixelSpacing {ps[0]:g}\\{ps[1]:g} must be positive")
    tilt = _dicom_floats(ds, "GantryDetectorTilt", 1, label, what)
    if tilt is not None and abs(tilt[0]) > 1e-3:
        raise VolumeError(
            f"{what}: slice {label}: gantry tilt of {tilt[0]:g} degrees; a tilted series is a "
            f"sheared grid: resample it to a rectangular grid first"
        )
    slope = _dicom_floats(ds, "RescaleSlope", 1, label, what)
    intercept = _dicom_floats(ds, "RescaleIntercept", 1, label, what)
    slope = 1.0 if slope is None else slope[0]
    intercept = 0.0 if intercept is None else intercept[0]
    if slope == 0:
        raise VolumeError(f"{what}: slice {label}: RescaleSlope is 0")
    return {
        "ds": ds,
        "label": label,
        "size": (rows, cols),
        "ipp": np.array(ipp),
        "iop": np.array(iop),
        "ps": (ps[0], ps[1]),
        "slope": slope,
        "intercept": intercept,
        "series": str(ds.get("SeriesInstanceUID", "")),
        "number": ds.get("InstanceNumber"),
    }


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
        raise VolumeError(
            f"{what}: ImageOrientationPatient rows and columns are not perpendicular "
            f"(off by {angle:.2f} degrees): a sheared image grid"
        )
    for s in slices[1:]:
        if np.abs(s["iop"] - iop).max() > 1e-3:
            raise VolumeError(
                f"{what}: slice {s['label']} has a different ImageOrientationPatient "
                f"({list(s['iop'])} vs {list(iop)}): not one volume"
            )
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
        raise VolumeError(
            f"{what}: slices {slices[order[k]]['label']} and {slices[order[k + 1]]['label']} lie at the "
            f"same position ({depth[k]:.4g} mm along the slice normal): duplicates or several series"
        )
    dz = float(np.median(steps))
    if np.abs(steps - dz).max() > DICOM_SPACING_TOL * dz + 1e-3:
        raise VolumeError(
            f"{what}: non-uniform slice spacing (steps from {steps.min():.4g} to {steps.max():.4g} mm "
            f"along the slice normal; missing slices?): resample to a uniform grid first"
        )
    moves = np.diff(pos, axis=0)
    lateral = np.linalg.norm(moves - np.outer(moves @ normal, normal), axis=1)
    if lateral.max() > DICOM_TILT_TOL * dz + 1e-3:
        angle = math.degrees(math.atan2(float(lateral.max()), dz))
        raise VolumeError(
            f"{what}: the slice positions step {angle:.2f} degrees off the slice normal (a gantry "
            f"tilt): a sheared grid; resample it to a rectangular grid first"
        )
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

    The archive is bounded before anything is inflated: at most :data:`~fvr_numba.io.MAX_ZIP_ENTRIES` entries;
    of a member that is not DICOM only its first 132 bytes are ever inflated; the DICOM members'
    declared sizes must add up to at most ``max_bytes`` (default: 4 bytes per allowed voxel plus
    32 MiB of headers), checked before each is inflated, and zipfile never inflates a member past
    its declared size, so a zip bomb ends there; the slices' voxels are counted as they come.

    Parameters
    ----------
    path : str or path-like
        The ``.zip``.
    max_voxels : int
        The most voxels accepted (counted slice by slice as they are read).
    max_bytes : int, optional
        The most bytes the DICOM members may inflate to (default 4 per allowed voxel + 32 MiB).
    spacing : tuple of float, optional
        (dz, dy, dx) replacing the series' (whose own spacing is then not checked).

    Returns
    -------
    volume : numpy.ndarray
        3D (z, y, x), int16 when the rescaled values are integers that fit, else int32 or
        float32, on LPS (``meta["reoriented"]``).
    meta : dict
        ``format`` ("dicom"), ``spacing``, ``dtype``, ``slices``, ``skipped`` (members that were
        not image slices), ``modality`` and ``reoriented``.

    Raises
    ------
    UnsupportedFormatError
        pydicom is not installed.
    VolumeError
        Not a valid zip or too many entries, an encrypted or corrupt member, no or fewer than
        2 image slices, several series, colour or multi-frame slices, missing or inconsistent
        geometry (orientation, spacing, size), uneven slice spacing, a gantry tilt or sheared
        grid, or pixels that cannot be decoded.
    VolumeTooLargeError
        More voxels than ``max_voxels`` or members inflating to more than ``max_bytes``.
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
                if (
                    info.is_dir()
                    or info.file_size == 0
                    or base.startswith("._")
                    or base == "dicomdir"
                    or any(part + "/" in _DICOM_SKIP for part in low.split("/")[:-1])
                ):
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
                                f"for {max_voxels:,} voxels (FVR_MAX_VOXELS; a decompression bomb?)"
                            )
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
    integral = all(
        float(s["slope"]).is_integer()
        and float(s["intercept"]).is_integer()
        and int(s["ds"].get("BitsAllocated", 16) or 16) <= 16
        for s in slices
    )
    out = np.empty((len(slices), rows, cols), dtype=np.float32 if not integral else np.int32)
    for k, i in enumerate(order):
        s = slices[i]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                px = s["ds"].pixel_array
        except Exception as exc:
            ts = getattr(getattr(s["ds"], "file_meta", None), "TransferSyntaxUID", None)
            hint = (
                f" (transfer syntax {ts.name}; decompress the series first)"
                if ts is not None and ts.is_compressed
                else ""
            )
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
    meta = {
        "format": "dicom",
        "spacing": spacing if spacing is not None else _spacing(steps, what, "PixelSpacing"),
        "dtype": str(out.dtype),
        "slices": len(slices),
        "skipped": skipped,
        "modality": modality,
        "reoriented": reoriented,
    }
    meta["frame"] = "LPS"
    return _finish(out, what), meta
