"""A preparation's submission, for :meth:`.facade.Store.submit`: the record registered (or the
one already there reused), its need checked, the record written, the volume parked in
``tmp/`` and the job queued.  A helper of the facade: it works on the store's registry under
the store's lock."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np

from ..memory import volume_need
from .exceptions import Busy, DiskFull
from .jobs import Cancelled, Job
from .records import Record


def submit(store, rec: Record, volume, wait: bool) -> Record:
    """:meth:`.facade.Store.submit` (which documents it)."""
    rec.geometry()  # ValueError (422) naming spacing before anything is stored
    need = volume_need(volume.shape, volume.dtype, **rec.need_kwargs(split=not wait))
    with store._lock:
        old = store.records.get(rec.id)
        if old is not None and not old.incomplete:
            return old
        store.check_need(need)
        if old is not None and old.status == "ready":  # its gradient part again
            target, kind, live = old, "shading", store.live(old)
            old.shading_error, old.shading_progress = None, 0.0
            live.reset_shading()
        else:
            pending = sum(1 for r in store.records.values() if r.status == "preparing")
            if pending >= store.settings.max_pending:
                raise Busy(f"{pending} volumes are already being prepared; try again shortly")
            target, kind = rec, ("plain" if rec.shading and not wait else "full")
            rec.estimate = need.public()
            store._live.pop(rec.id, None)
            live = store.register(rec)
    if kind != "shading":
        try:  # on disk at once: a crash before it is ready leaves a record saying so
            with store.files_lock:
                if not live.deleted:
                    store.persist(rec, durable=False)
        except OSError as exc:
            store._unregister(rec.id)
            raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
    parked = None
    if not wait:
        try:
            parked = park(volume, store.tmp_dir, target.id)
        except OSError as exc:
            if kind == "shading":
                target.shading_error = f"cannot park the volume in the data directory ({exc.strerror or exc})"
            else:
                store._unregister(rec.id)
                with store.files_lock:
                    store.remove_files(rec.id)
            raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
    job = Job(target, kind, parked if parked is not None else volume, need, parked, live)
    fut = store.queue.enqueue(job)
    if wait:
        try:
            fut.result()
        except Cancelled:  # the store closed meanwhile
            pass
    return target


def park(volume, folder: Path, vid: str) -> Path:
    """The volume as ``<folder>/park-<id>-<random>.npy`` (removed when its last part is prepared,
    or failed; the whole of ``tmp/`` is cleaned at start)."""
    path = folder / f"park-{vid}-{uuid.uuid4().hex[:8]}.npy"
    try:
        np.save(path, np.ascontiguousarray(np.asarray(volume)))
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path
