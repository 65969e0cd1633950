"""The volumes: upload (202 at once, prepared in the background), list, one record, delete.

Upload and delete need the bearer token when ``FVR_TOKEN`` is set (:data:`fvr_numba.service.deps.MUTATING`).
"""

from __future__ import annotations

import contextlib
import errno
import functools
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from fvr_numba import channels as fch
from fvr_numba import io as fio

from ..deps import MUTATING, get_store
from ..params import UNITS_DESCRIPTION, VolumeId, parse_bone, resolve_units
from ..store import Failed, Record, Store, Unavailable, display_name, volume_id
from ..upload import receive_upload

router = APIRouter(tags=["volumes"])

#: The upload's body: a multipart field ``file``, or the raw bytes.
UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "labels": {
                            "type": "string",
                            "format": "binary",
                            "description": "a label map of the volume's shape (NIfTI, ...): one channel per label",
                        },
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


@router.post("/api/volumes", status_code=202, dependencies=MUTATING, openapi_extra=UPLOAD_BODY)
async def upload(
    request: Request,
    store: Annotated[Store, Depends(get_store)],
    quality: Literal["fast", "balanced", "high"] = "balanced",
    shading: bool = True,
    shape: Annotated[
        str | None, Query(max_length=64, description=".raw, raw slices in an archive, an atlas: z,y,x")
    ] = None,
    dtype: Annotated[str, Query(max_length=16, description=".raw and raw slices")] = "uint16",
    byteorder: Literal["little", "big"] = "little",
    array: Annotated[str | None, Query(max_length=128, description=".npz: member name (default the first)")] = None,
    format: Annotated[
        Literal[fio.format_names()] | None,
        Query(
            description=(
                "override detection by file name (dicom: a .zip of a series' slices; stack: a .zip/.tar(.gz) of "
                "image or raw slices or of a .nhdr and its data files; tiff: multi-page; atlas: one image tiled "
                "with the slices, needs shape; zarr: a zipped zarr or OME-Zarr store)"
            ),
        ),
    ] = None,
    spacing: Annotated[
        str | None,
        Query(max_length=64, description="dz,dy,dx voxel spacing in mm (overrides the file's; .npy/.raw have none)"),
    ] = None,
    physical: Annotated[bool, Query(description="render with the file's voxel spacing (false: cubic voxels)")] = True,
    filename: Annotated[str | None, Query(max_length=512, description="name for octet-stream uploads")] = None,
    units: Annotated[Literal["none", "hu", "auto"], Query(description=UNITS_DESCRIPTION)] = "none",
    bone: Annotated[
        str | None,
        Query(
            max_length=64,
            description="with units=hu: threshold_hu,scale (or a scale, threshold 200 HU): each HU "
            "above the threshold counts scale times (a denser bone for DRRs)",
        ),
    ] = None,
    materials: Annotated[
        Literal["none", "auto"],
        Query(description="auto (needs units=hu): channels air, soft, bone of partial densities (DRRs with kvp)"),
    ] = "none",
    label_mode: Annotated[
        Literal["mask", "value"],
        Query(description="with the multipart field labels: mask (thickness) or value (the volume inside each label)"),
    ] = "mask",
    basis: Annotated[
        str | None,
        Query(max_length=1024, description="K (2..32) tent channels over the value range, or knots v0,v1,..."),
    ] = None,
):
    """Upload a volume (multipart field ``file``); answers 202 with its record at once while
    the spectrum is prepared in the background.  Poll ``GET /api/volumes/{id}``.  A volume
    over the voxel limit is refused from its header (413), one whose preparation needs more
    memory than the budget, or more disk than is free, before it is read (507).  Channel volumes
    (:mod:`fvr_numba.channels`, no gradient spectrum): ``materials=auto``, a second multipart
    field ``labels`` (``label_mode``), or ``basis``; a bad one is a 422, nothing prepared."""
    # parameters first: a bad query costs no upload
    try:
        raw_shape = fio.parse_shape(shape) if shape is not None else None
        if format == "raw" or raw_shape is not None:
            fio.parse_dtype(dtype, byteorder)
        sp = fio.parse_spacing(spacing) if spacing is not None else None
        bone_map = parse_bone(bone, units)
        basis_v = _parse_basis(basis)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    sink, fname = await receive_upload(request, store.settings, store.tmp_dir)
    chan_q = {"materials": materials, "label_mode": label_mode, "basis": basis_v, "labels": sink.labels is not None}
    name = fname or filename
    reading = None
    try:
        with upload_errors(sink.path, name):
            fmt = format or fio.sniff_format(sink.path, fname)
        if fmt == "raw" and raw_shape is None:
            raise HTTPException(422, "a .raw upload needs the query shape=z,y,x (and dtype, byteorder)")
        settings_key = _upload_settings(
            fmt, quality, shading, physical, raw_shape, dtype, byteorder, array, list(sp) if sp else None
        )
        units_r = resolve_units(units, fmt, bone_map)  # units and bone shape the spectrum: in the id
        settings_key.update({"units": units_r, "bone": bone_map} if units_r else {})
        cspec = _channel_spec(chan_q, units_r, bone_map, sink, settings_key)  # 422 before reading
        shading = shading and cspec is None
        vid = volume_id(sink.sha.hexdigest(), settings_key)
        existing = store.get(vid)
        if existing is not None and not existing.incomplete:
            return JSONResponse(store.public(existing), status_code=202)
        layout = dict(fmt=fmt, shape=raw_shape, dtype=dtype, byteorder=byteorder, array=array)
        reading, (vol, meta, sp0) = await _admit_and_read(
            store, sink, name, layout, spacing=sp, physical=physical, quality=quality, shading=bool(shading),
            channels=_count(cspec),
        )  # fmt: skip
        chan_rec = await _channels_of(store, sink, cspec, vol, vid, reading)
    finally:
        sink.discard()
    with reading:  # until the volume is parked for its preparation
        rec = Record(
            id=vid,
            name=display_name(name),
            shape=list(vol.shape),
            dtype=meta["dtype"],
            format=fmt,
            spacing=[float(v) for v in sp0],
            quality=quality,
            shading=bool(shading),
            reoriented=str(meta.get("reoriented", "")),
            frame=meta.get("frame"),
            units=units_r,
            bone=bone_map,
            channels=chan_rec,
        )
        rec = await run_in_threadpool(store.submit, rec, vol)
        del vol
    return JSONResponse(store.public(rec), status_code=202)


@router.get("/api/volumes")
def list_volumes(store: Annotated[Store, Depends(get_store)]):
    """Every volume, oldest first."""
    return [store.public(r) for r in store.list()]


@router.get("/api/volumes/{vid}")
def get_volume(vid: VolumeId, store: Annotated[Store, Depends(get_store)]):
    """A volume's record: ``status`` (preparing | ready | failed) and ``progress`` 0..1."""
    return store.public(store.require(vid))


#: What the histogram route answers besides the errors every route declares.
HISTOGRAM_RESPONSES = {
    200: {"description": "the value histogram (JSON)"},
    304: {"description": "not modified (ETag)"},
    409: {"description": "not a basis volume, or its preparation failed"},
}


@router.get("/api/volumes/{vid}/histogram", responses=HISTOGRAM_RESPONSES)
def get_histogram(request: Request, vid: VolumeId, store: Annotated[Store, Depends(get_store)]):
    """The histogram of a basis volume's values (uploaded with ``basis``), over its first to last
    knot in 256 equal bins: ``counts``, ``edges`` (257), ``below`` / ``above`` (values outside the
    knots), ``total`` (voxels) and the ``knots``.  Computed once at upload and kept in the record
    (answered while the spectrum is prepared too); the answer carries an ETag.  409 for a volume
    that has none (not a basis volume, failed, or uploaded to an older server: delete it and
    upload it again)."""
    rec = store.require(vid)
    if rec.status == "failed":
        raise Failed(f"volume {vid} failed to prepare: {rec.error}")
    ch = rec.channels or {}
    if ch.get("kind") != "basis":
        raise HTTPException(409, f"volume {vid} has no value histogram: upload it with basis=K for one")
    if "histogram" not in ch:
        raise HTTPException(
            409, f"volume {vid} was uploaded before histograms were recorded: delete it and upload it again"
        )
    # the id is a hash of the source and its settings: the histogram of a given binning never changes
    etag = f'"h{len(ch["histogram"]["counts"])}-{vid}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=3600"}
    inm = request.headers.get("if-none-match")
    if inm and etag in [t.strip().removeprefix("W/") for t in inm.split(",")]:
        return Response(status_code=304, headers=headers)
    return JSONResponse(
        {**ch["histogram"], "knots": list(ch["basis"]), "bins": len(ch["histogram"]["counts"])}, headers=headers
    )


@router.delete("/api/volumes/{vid}", status_code=204, dependencies=MUTATING)
def delete_volume(vid: VolumeId, store: Annotated[Store, Depends(get_store)]):
    store.delete(vid)
    return Response(status_code=204)


def _upload_settings(fmt, quality, shading, physical, shape, dtype, byteorder, array, spacing):
    s = {"format": fmt, "quality": quality, "shading": bool(shading), "physical": bool(physical), "spacing": spacing}
    if fmt == "raw" or fmt in ("stack", "tiff", "atlas") and shape is not None:
        s.update(shape=list(shape), dtype=str(dtype), byteorder=byteorder)
    if fmt == "npz":
        s["array"] = array
    return s


@contextlib.contextmanager
def upload_errors(path: Path, name: str | None):
    """Errors while an upload is sniffed, admitted or read name the upload (``name``), never the
    server's temporary file; a resource fault reading it (descriptors, memory, I/O) is a 503."""
    try:
        yield
    except (ValueError, TypeError) as exc:  # the readers' VolumeErrors included
        shown = display_name(name)
        text = str(exc)
        fixed = text.replace(str(path), shown).replace(path.name, shown)
        if fixed != text:
            exc.args = (fixed,)
        raise
    except OSError as exc:
        if exc.errno not in RESOURCE_ERRNOS:
            raise
        raise Unavailable(
            f"the upload {display_name(name)} cannot be read right now ({exc.strerror or exc.errno}); "
            "try again in a few seconds"
        ) from None


#: OSErrors reading an upload that say the server is short of a resource, not that the file is bad.
RESOURCE_ERRNOS = {errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.EAGAIN, errno.EIO, errno.ENOSPC}


async def _admit_and_read(store: Store, sink, name, layout: dict, *, spacing, physical, quality, shading, channels=1):
    """Before reading: the header against the limits (413, 507), the read's memory reserved; then
    the volume read.  Returns the reservation (release it once the volume is submitted) and
    ``(volume, meta, spacing)``."""
    reading = None
    try:
        with upload_errors(sink.path, name):
            reading = await run_in_threadpool(
                functools.partial(
                    store.admit,
                    sink.path,
                    name=name,
                    quality=quality,
                    shading=shading,
                    spacing=spacing,
                    channels=channels,
                    **layout,
                )
            )
            try:
                read = await run_in_threadpool(
                    functools.partial(
                        _read,
                        sink.path,
                        name,
                        spacing=spacing,
                        physical=physical,
                        max_voxels=store.settings.max_voxels,
                        **layout,
                    )
                )
            except fio.VolumeTooLargeError as exc:  # name where the limit comes from
                raise fio.VolumeTooLargeError(f"{exc} ({store.settings.source('max_voxels')})") from None
    except BaseException:
        if reading is not None:
            reading.release()
        raise
    return reading, read


def _read(path, filename, *, fmt, shape, dtype, byteorder, array, spacing, physical, max_voxels):
    """The volume and the spacing to render with: the query's, else the file's (``physical``),
    else cubic voxels.  A given spacing also lets a file whose header spacing is invalid in."""
    override = spacing if spacing is not None else (None if physical else (1.0, 1.0, 1.0))
    vol, meta = fio.read_volume(
        path,
        name=filename,
        fmt=fmt,
        shape=shape,
        dtype=dtype,
        byteorder=byteorder,
        array=array,
        max_voxels=max_voxels,
        spacing=override,
    )
    return vol, meta, tuple(float(v) for v in meta["spacing"])


def _parse_basis(text):
    """The upload's ``basis``: None, K, or a list of knots (ValueError naming basis)."""
    if text is None or not text.strip():
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        if len(parts) == 1:
            return int(parts[0])
        return [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"basis must be an integer K or knots v0,v1,..., got {text!r}") from None


def _channel_spec(q: dict, units, bone, sink, settings_key: dict):
    """The checked channel settings of an upload (:func:`fvr_numba.channels.configure`), None
    for a plain volume; 422 naming what is wrong.  Channels (and the label map's bytes) shape
    the spectrum: they go into ``settings_key`` (the volume id), with shading off."""
    labels = object() if q["labels"] else None  # the map itself is checked once it is read
    if not q["labels"] and q["label_mode"] != "mask":
        raise HTTPException(422, "label_mode applies to a label map: send it as the multipart field labels")
    try:
        cs = fch.configure(
            "auto" if q["materials"] == "auto" else None,
            labels,
            q["label_mode"],
            None,
            q["basis"],
            units=units,
            bone=bone,
            background=None,
            shading=False,
        )
    except (TypeError, ValueError) as exc:
        raise HTTPException(422, str(exc)) from None
    if cs is not None:
        settings_key.update(shading=False, channels={**q, "labels": sink.labels and sink.labels.sha.hexdigest()})
    return cs


async def _channels_of(store, sink, cspec, vol, vid: str, reading):
    """The record's ``channels`` (:func:`_bind_channels`, None for a plain volume); the read's
    reservation released when it fails."""
    if cspec is None:
        return None
    try:
        return await run_in_threadpool(_bind_channels, store, sink, cspec, vol, vid)
    except BaseException:
        reading.release()
        raise


def _bind_channels(store, sink, cspec, vol, vid: str) -> dict:
    """The record's ``channels`` of an upload (the label map read, checked against the volume
    and parked for its preparation); 422 naming what is wrong, nothing prepared."""
    import dataclasses

    import numpy as np

    from ..store.records import labels_path

    if cspec.kind == "labels":
        name = display_name(sink.labels_name or "labels")
        try:
            with upload_errors(sink.labels.path, sink.labels_name):
                seg, _ = fio.read_volume(  # its spacing is the volume's: the file's own is not checked
                    sink.labels.path,
                    name=sink.labels_name,
                    spacing=(1.0, 1.0, 1.0),
                    max_voxels=store.settings.max_voxels,
                )
        except (ValueError, TypeError) as exc:
            raise HTTPException(422, f"labels ({name}): {exc}") from None
        cspec = dataclasses.replace(cspec, labels=seg)
    try:
        cv = fch.bind(cspec, vol)
    except (TypeError, ValueError) as exc:
        raise HTTPException(422, str(exc)) from None
    out = {"kind": cv.kind, "names": list(cv.names)}
    if cv.kind == "labels":
        out.update(label_mode=cv.label_mode, values=list(cv.values))
        np.save(labels_path(store.tmp_dir, vid), np.ascontiguousarray(cspec.labels))
    elif cv.kind == "basis":
        out["basis"] = list(cv.knots)
        out["histogram"] = fch.value_histogram(vol, cv.knots)
    return out


def _count(cspec) -> int:
    """The channels an upload's settings make, as far as known before reading (a label map's: 1)."""
    if cspec is None or cspec.kind == "labels":
        return 1
    if cspec.kind == "materials":
        return len(fch.MATERIALS)
    return cspec.basis if cspec.basis is not None else len(cspec.knots)
