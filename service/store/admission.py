"""Admission: a volume is refused before anything is allocated when it cannot fit (the voxel
limit, 413; the memory budget or the disk, 507), and the memory its reading will hold is
reserved in the ledger (:class:`~fvr_numba.service.memory.MemoryLedger`) before it is read."""

from __future__ import annotations

import shutil

from fvr_numba import io as fio

from ..memory import Need, Reservation, gb, volume_need
from .exceptions import Busy, DiskFull, InsufficientMemory
from .records import display_name


def check_voxels(settings, shape, voxels: int) -> None:
    """VolumeTooLargeError (413) for a header declaring more voxels than the limit."""
    limit = settings.max_voxels
    if voxels > limit:
        raise fio.VolumeTooLargeError(
            f"the file's header declares shape {list(shape)} (z, y, x): {voxels:,} voxels, more than the limit "
            f"of {limit:,} voxels ({settings.source('max_voxels')})"
        )


def check_need(store, need: Need) -> None:
    """Refuse (before anything is allocated) a volume whose preparation cannot fit: its
    memory over the whole budget (:class:`InsufficientMemory`, 507), or its disk over what
    the data directory has left besides what queued preparations will take (:class:`DiskFull`,
    507)."""
    budget = store.memory.total
    if need.memory_bytes > budget:
        peaks = ", ".join(f"{name} spectrum {gb(e['peak_bytes'])}" for name, e in need.parts.items())
        raise InsufficientMemory(
            f"preparing this {need.describe()} volume (z, y, x; quality={need.quality}"
            f"{', with shading' if need.shading else ''}) needs {gb(need.memory_bytes)} of memory (reading it "
            f"{gb(need.read_bytes)}; {peaks} at the peak); the memory budget is {gb(store.memory.budget)} "
            f"({store.settings.source('memory_mb')}), {gb(budget)} of it besides the frame cache"
        )
    try:
        free = shutil.disk_usage(store.dir).free
    except OSError:
        return
    promised = store.queue.promised_disk()
    if need.disk_bytes > free - promised:
        raise DiskFull(
            f"preparing this {need.describe()} volume needs {gb(need.disk_bytes)} of disk in the data directory; "
            f"{gb(max(0, free - promised))} is free"
            + (f" besides the {gb(promised)} that the preparations already queued will take" if promised else "")
        )


def read_reservation_bytes(path, name, reader_kw: dict) -> int:
    """The memory reading an upload holds, to reserve before it is read: the reader's own
    prediction from the file's headers (:func:`fvr_numba.io.predict_read_bytes`: the data as
    stored or inflated plus the copies the reader makes, bounded by the voxel limit), not a
    multiple of the upload's bytes (a zip of 3 x 1.5 GiB of zeros is a few kB).  The one place
    that predicts a read.

    Parameters
    ----------
    path : path-like
        The uploaded file.
    name : str or None
        The upload's name (its suffix picks the reader).
    reader_kw : dict
        :func:`fvr_numba.io.read_volume`'s keywords (``fmt``, ``shape``, ``dtype``, ...,
        ``max_voxels``).

    Returns
    -------
    int
        Bytes.
    """
    return int(fio.predict_read_bytes(path, name=name, **reader_kw))


def admit(
    store,
    path,
    *,
    name=None,
    fmt=None,
    shape=None,
    dtype="uint16",
    byteorder="little",
    array=None,
    quality="balanced",
    shading=True,
    spacing=None,
    channels=1,
) -> Reservation:
    """Before an uploaded file is read: its header (:func:`fvr_numba.io.read_header`, for the
    formats whose header tells) against the voxel limit (413) and the model's need against
    the budget (507), then the memory its reading will hold, reserved (waiting while reads and
    a preparation hold the rest, up to ``Settings.memory_wait_seconds``, then 503).  For
    formats read whole to learn their size (DICOM, slice stacks, TIFF, atlases) the need is
    checked by :meth:`Store.submit`; the read is reserved from the reader's own prediction
    (:func:`read_reservation_bytes`).  ``channels``: the channels prepared (:mod:`fvr_numba.channels`;
    a label map's are counted once it is read: :data:`fvr_numba.channels.MAX_CHANNELS` bounds them).

    Returns
    -------
    Reservation
        Release it once the volume is submitted (or its reading failed).
    """
    settings = store.settings
    reader_kw = dict(
        fmt=fmt, shape=shape, dtype=dtype, byteorder=byteorder, array=array, max_voxels=settings.max_voxels
    )
    hdr = fio.read_header(path, name=name, **reader_kw)
    need = None
    if hdr is not None:
        check_voxels(settings, hdr["shape"], hdr["voxels"])
        need = volume_need(hdr["shape"], hdr["dtype"], quality=quality, shading=shading, channels=channels)
        check_need(store, need)
    # (an override of a header's bad spacing: the prediction reads the headers too)
    nbytes = read_reservation_bytes(path, name, dict(reader_kw, spacing=spacing))
    what = f"reading {display_name(name)}"
    token = store.memory.reserve(nbytes, what, timeout=settings.memory_wait_seconds)
    if token is None:
        raise Busy(
            f"reading this upload needs {gb(nbytes)} of the memory budget ({gb(store.memory.total)}), "
            "which other uploads and preparations hold; try again shortly"
        )
    return Reservation(store.memory, token, nbytes)
