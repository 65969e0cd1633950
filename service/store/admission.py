"""Admission: a volume is refused before anything is allocated when it cannot fit (the voxel
limit, 413; the memory budget or the disk, 507), and the memory its reading will hold is
reserved in the ledger (:class:`~fvr_numba.service.memory.MemoryLedger`) before it is read."""

from __future__ import annotations

import shutil

from fvr_numba import io as fio

from ..memory import READ_COPIES, Need, Reservation, gb, volume_need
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
            f"{gb(need.read_bytes)}; {peaks} at the peak); the memory budget is {gb(budget)} "
            f"({store.settings.source('memory_mb')})"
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


def read_reservation_bytes(settings, header: dict | None, need: Need | None, upload_bytes: int) -> int:
    """The memory reading an upload holds, to reserve before it is read: the need's reading
    (:data:`~fvr_numba.service.memory.READ_COPIES` times its array) for a file whose header
    tells its shape, else ``READ_COPIES`` times the upload's bytes (at most what the voxel limit
    allows).  The one place that predicts a read (a reader's own prediction goes here).

    Parameters
    ----------
    settings : Settings
        ``max_voxels`` bounds the guess.
    header : dict or None
        :func:`fvr_numba.io.read_header`'s answer (None: the format's header does not tell).
    need : Need or None
        The volume's need, when the header told its shape.
    upload_bytes : int
        The uploaded file's size.

    Returns
    -------
    int
        Bytes.
    """
    if header is not None and need is not None:
        return need.read_bytes
    return min(READ_COPIES * 8 * settings.max_voxels, READ_COPIES * int(upload_bytes))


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
    upload_bytes: int = 0,
) -> Reservation:
    """Before an uploaded file is read: its header (:func:`fvr_numba.io.read_header`, for the
    formats whose header tells) against the voxel limit (413) and the model's need against
    the budget (507), then the memory its reading will hold, reserved (waiting while reads and
    a preparation hold the rest, up to ``Settings.memory_wait_seconds``, then 503).  For
    formats read whole to learn their size (DICOM, slice stacks, TIFF, atlases) the read is
    reserved from the upload's bytes (:func:`read_reservation_bytes`) and the need is checked
    by :meth:`Store.submit`.

    Returns
    -------
    Reservation
        Release it once the volume is submitted (or its reading failed).
    """
    settings = store.settings
    hdr = fio.read_header(
        path,
        name=name,
        fmt=fmt,
        shape=shape,
        dtype=dtype,
        byteorder=byteorder,
        array=array,
        max_voxels=settings.max_voxels,
    )
    need = None
    if hdr is not None:
        check_voxels(settings, hdr["shape"], hdr["voxels"])
        need = volume_need(hdr["shape"], hdr["dtype"], quality=quality, shading=shading)
        check_need(store, need)
    nbytes = read_reservation_bytes(settings, hdr, need, upload_bytes)
    what = f"reading {display_name(name)}"
    token = store.memory.reserve(nbytes, what, timeout=settings.memory_wait_seconds)
    if token is None:
        raise Busy(
            f"reading this upload needs {gb(nbytes)} of the memory budget ({gb(store.memory.total)}), "
            "which other uploads and preparations hold; try again shortly"
        )
    return Reservation(store.memory, token, nbytes)
