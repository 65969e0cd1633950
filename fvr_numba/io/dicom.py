"""DICOM series uploaded as a ``.zip`` of single-frame slices, through pydicom (the ``[dicom]``
extra): slices sorted along the slice normal, spacing from the slice positions and
PixelSpacing, values rescaled (Hounsfield units for CT), the stacked axes put onto LPS."""

from __future__ import annotations

import io
import math

import numpy as np

from ..errors import UnsupportedFormatError, VolumeError, VolumeTooLargeError
from ._common import (
    DEFAULT_MAX_VOXELS,
    Header,
    _bound,
    _canonical,
    _check_shape,
    _finish,
    _spacing,
    name_label,
    open_zip,
)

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
    ``stored * RescaleSlope + RescaleIntercept`` (Hounsfield units for CT), computed in float64
    and stored in a type that holds them (:func:`_rescale_dtype`): int16 or int32 when they are
    integers in its range, float32 when it represents them to within a sixteenth of their step
    (the slope), else float64; values beyond float32's range (the renderer's) are refused.  The stacked axes (2 along the rows' direction, 1 along the columns',
    0 along the normal) are then put onto LPS by nearest axes (an axial series stays as stored;
    ``meta["reoriented"]``).  Directories and members that are not DICOM images (no ``DICM``
    preamble, ``DICOMDIR``, reports without pixels) are ignored; member names are never paths.

    The archive is bounded before anything is inflated: at most :data:`~fvr_numba.io.MAX_ZIP_ENTRIES` entries;
    of a member that is not DICOM only its first 132 bytes are ever inflated; the DICOM members'
    declared sizes must add up to at most ``max_bytes`` (default: 4 bytes per allowed voxel plus
    32 MiB of headers), checked before each is inflated, and no member is inflated past its
    declared size (:func:`~fvr_numba.io.open_zip`), so a zip bomb ends there; the slices' voxels
    are counted as they come.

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
        3D (z, y, x), int16 or int32 when the rescaled values are integers that fit, else
        float32 or float64 (as above), on LPS (``meta["reoriented"]``).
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
        grid, pixels that cannot be decoded, or a rescale whose values float32 cannot hold.
    VolumeTooLargeError
        More voxels than ``max_voxels`` or members inflating to more than ``max_bytes``.
    """
    what = "DICOM .zip"
    try:
        import pydicom  # noqa: F401 - the optional extra, checked first
    except ImportError:
        raise UnsupportedFormatError(
            "DICOM needs the pydicom package: pip install pydicom "
            "(or, in the project's folder, .venv/bin/pip install -e '.[dicom]')"
        ) from None
    if max_bytes is None:
        max_bytes = 4 * int(max_voxels) + _DICOM_HEADER_BYTES
    with open_zip(path, what) as zf:
        slices, skipped = _dicom_slices(zf, _dicom_members(zf, what), max_voxels, max_bytes, what)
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
    out = _dicom_pixels([slices[i] for i in order], rows, cols, what)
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


def _first_size(zf, members: list) -> tuple[int, int] | None:
    """(Rows, Columns) of the first member that parses as DICOM from its first 64 KiB (inflated
    with a bound), or None."""
    import warnings

    import pydicom

    for info in members[:8]:
        with zf.open(info) as mf:
            head = mf.read(min(int(info.file_size), 64 << 10))
        if head[128:132] != b"DICM" and head[:2] not in (b"\x08\x00", b"\x02\x00"):
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = pydicom.dcmread(io.BytesIO(head), stop_before_pixels=True, force=True)
            rows, cols = int(ds.Rows), int(ds.Columns)
        except Exception:
            continue
        if rows > 0 and cols > 0:
            return rows, cols
    return None


def dicom_header(path, *, max_voxels: int = DEFAULT_MAX_VOXELS, max_bytes: int | None = None, spacing=None):
    """What a DICOM series' archive says before its slices are read: no shape (the slices say
    it), and the bytes :func:`read_dicom_zip` holds at its peak, from the archive's directory
    and the first slice's header (its first 64 KiB inflated, with a bound).

    Parameters
    ----------
    path : str or path-like
        The ``.zip``.
    max_voxels : int
        The most voxels accepted.
    max_bytes : int, optional
        The most bytes the DICOM members may inflate to (default 4 per allowed voxel + 32 MiB).
    spacing : tuple of float, optional
        Not read here.

    Returns
    -------
    Header
        ``shape`` and ``dtype`` None; ``read_bytes``: the members kept (at most ``max_bytes``),
        the largest member twice over while it is parsed, and per voxel (at most the members
        times the first slice's rows and columns, and ``max_voxels``) the assembly in float64,
        its narrowed copy, its copy onto LPS and the checks, plus one slice's temporaries.

    Raises
    ------
    UnsupportedFormatError
        pydicom is not installed.
    VolumeError
        As :func:`read_dicom_zip` for the archive: not a valid zip, too many entries, no files,
        an encrypted member.
    """
    what = "DICOM .zip"
    try:
        import pydicom  # noqa: F401
    except ImportError:
        raise UnsupportedFormatError(
            "DICOM needs the pydicom package: pip install pydicom "
            "(or, in the project's folder, .venv/bin/pip install -e '.[dicom]')"
        ) from None
    if max_bytes is None:
        max_bytes = 4 * int(max_voxels) + _DICOM_HEADER_BYTES
    with open_zip(path, what) as zf:
        members = _dicom_members(zf, what)
        for info in members:
            if info.flag_bits & 0x1:
                raise VolumeError(f"{what}: member {_member_label(info)} is encrypted")
        size = _first_size(zf, members)
    kept = min(sum(int(i.file_size) for i in members), int(max_bytes))
    biggest = max(int(i.file_size) for i in members)
    per_slice = size[0] * size[1] if size else min(int(max_voxels), 8 * kept)
    voxels = min(int(max_voxels), len(members) * per_slice if size else per_slice)
    extra = kept + 2 * biggest + (64 << 10) * len(members) + 26 * per_slice
    return Header(None, None, _bound(voxels, voxels, 16, extra=extra))


def _dicom_members(zf, what: str) -> list:
    """The members that may be slices (not folders, empty files, DICOMDIR or macOS clutter)."""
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
    return members


def _dicom_slices(zf, members: list, max_voxels: int, max_bytes: int, what: str):
    """([slice dicts], members skipped): each DICOM member inflated (bounded, its declared size
    counted against ``max_bytes`` first), parsed and checked (:func:`_dicom_slice`)."""
    import warnings

    import pydicom

    slices, skipped, kept, voxels = [], 0, 0, 0
    for info in members:
        label = _member_label(info)
        with zf.open(info) as mf:  # inflated with a bound: never past the member's declared size
            head = mf.read(132)
            preamble = head[128:132] == b"DICM"
            if not preamble and head[:2] not in (b"\x08\x00", b"\x02\x00"):
                skipped += 1  # not DICOM (a readme, a thumbnail, ...): never inflated further
                continue
            kept += int(info.file_size)
            if kept > max_bytes:
                raise VolumeTooLargeError(
                    f"{what}: the DICOM members inflate to more than {max_bytes:,} bytes, the limit "
                    f"for {max_voxels:,} voxels (FVR_MAX_VOXELS; a decompression bomb?)"
                )
            data = head + mf.read()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = pydicom.dcmread(io.BytesIO(data), force=not preamble)
        except Exception as exc:  # pydicom raises many types for bad files (InvalidDicomError, ...)
            if not preamble:
                skipped += 1
                continue
            raise VolumeError(f"{what}: member {label} is not a readable DICOM file ({exc})"[:300]) from None
        del data
        if "PixelData" not in ds:
            skipped += 1  # DICOMDIR, structured reports, presentation states
            continue
        sl = _dicom_slice(ds, label, what)
        voxels += sl["size"][0] * sl["size"][1]
        if voxels > max_voxels:
            raise VolumeTooLargeError(f"{what}: the slices hold more than the limit of {max_voxels:,} voxels")
        slices.append(sl)
    return slices, skipped


#: float32's largest value: the renderer computes in float32, so larger rescaled values are refused.
_FLT_MAX = float(np.finfo(np.float32).max)


def _float32_holds(absmax: float, step: float) -> bool:
    """Whether float32 represents values up to ``absmax`` to within a sixteenth of ``step`` (the
    rescale slope: the spacing of the values the stored integers give)."""
    return absmax <= _FLT_MAX and absmax * 2.0**-24 <= abs(step) / 16


def _stored_range(ds) -> tuple[float, float] | None:
    """The range the stored pixels can take (BitsStored, PixelRepresentation); None for float pixels."""
    if "FloatPixelData" in ds or "DoubleFloatPixelData" in ds:
        return None
    try:
        bits = int(ds.get("BitsStored", ds.get("BitsAllocated", 16)) or 16)
        signed = int(ds.get("PixelRepresentation", 0) or 0) == 1
    except (TypeError, ValueError):
        return None
    bits = min(max(bits, 1), 64)
    return (-(2.0 ** (bits - 1)), 2.0 ** (bits - 1) - 1) if signed else (0.0, 2.0**bits - 1)


def _rescale_dtype(slices: list) -> np.dtype:
    """The type the rescaled volume is assembled in, from what its slices can hold (their stored
    range times the slope plus the intercept): int32 for integers in its range, else float32
    when it holds them (:func:`_float32_holds`), else float64.  :func:`_narrowed` may narrow it
    once the actual values are known."""
    integral = all(float(s["slope"]).is_integer() and float(s["intercept"]).is_integer() for s in slices)
    lo = hi = 0.0
    for s in slices:
        r = _stored_range(s["ds"])
        if r is None:
            return np.dtype(np.float64)
        ends = [r[0] * s["slope"] + s["intercept"], r[1] * s["slope"] + s["intercept"]]
        lo, hi = min(lo, *ends), max(hi, *ends)
    if integral and -(2.0**31) <= lo and hi < 2.0**31:
        return np.dtype(np.int32)
    if not integral and _float32_holds(max(abs(lo), abs(hi)), min(abs(s["slope"]) for s in slices)):
        return np.dtype(np.float32)
    return np.dtype(np.float64)


def _narrowed(out: np.ndarray, lo: float, hi: float, step: float, integral: bool) -> np.ndarray:
    """The assembled volume in the narrowest type that holds its values (``lo``..``hi``)
    exactly (int16, int32) or, for float64, within a sixteenth of ``step`` (float32)."""
    if (integral or out.dtype.kind == "i") and -32768 <= lo and hi <= 32767:
        return out.astype(np.int16)
    if out.dtype == np.float64:
        if integral and -(2.0**31) <= lo and hi < 2.0**31:
            return out.astype(np.int32)
        if _float32_holds(max(abs(lo), abs(hi)), step):
            return out.astype(np.float32)
    return out


def _dicom_pixels(slices: list, rows: int, cols: int, what: str) -> np.ndarray:
    """The slices' pixels, in this order, rescaled in float64 (stored x RescaleSlope +
    RescaleIntercept) into the type :func:`_rescale_dtype` chooses, range-checked slice by slice
    (beyond float32's range: refused), then :func:`_narrowed`."""
    import warnings

    out = np.empty((len(slices), rows, cols), dtype=_rescale_dtype(slices))
    integral = all(float(s["slope"]).is_integer() and float(s["intercept"]).is_integer() for s in slices)
    lo, hi = math.inf, -math.inf
    for k, s in enumerate(slices):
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
            raise VolumeError(f"{what}: slice {s['label']}: cannot decode the pixels{hint}: {exc}"[:300]) from None
        if px.shape != (rows, cols):
            raise VolumeError(f"{what}: slice {s['label']}: pixel data of shape {px.shape}, expected {(rows, cols)}")
        integral = integral and px.dtype.kind in "biu"  # float pixel data are not integers
        with np.errstate(over="ignore", invalid="ignore"):
            v = px.astype(np.float64) * s["slope"] + s["intercept"]
        vlo, vhi = (float(v.min()), float(v.max())) if v.size else (0.0, 0.0)
        if not (math.isfinite(vlo) and math.isfinite(vhi)) or max(abs(vlo), abs(vhi)) > _FLT_MAX:
            raise VolumeError(
                f"{what}: slice {s['label']}: RescaleSlope {s['slope']:g} and RescaleIntercept "
                f"{s['intercept']:g} give values up to {max(abs(vlo), abs(vhi)):.3g}, beyond what float32 "
                f"(the renderer's arithmetic, at most {_FLT_MAX:.3g}) holds"
            )
        lo, hi = min(lo, vlo), max(hi, vhi)
        out[k] = v
        s["ds"] = None  # free the slice's bytes as we go
    return _narrowed(out, lo, hi, min(abs(s["slope"]) for s in slices), integral)
