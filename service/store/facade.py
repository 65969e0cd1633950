"""The :class:`Store`: the one object the routers talk to.

It owns the registry of records and the data directory, and delegates: admission to
:mod:`.admission`, the queue and its worker to :mod:`.jobs` and :mod:`.work`, the mapped
spectra to :mod:`.spectra`, the start-up to :mod:`.recovery`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import uuid
from pathlib import Path

import numpy as np

import fvr_numba as fvr

from ..memory import MemoryLedger, Need, Reservation, volume_need
from ..settings import Settings
from . import admission, recovery
from .exceptions import Busy, DiskFull, Failed, NotFound, NotReady
from .files import QUARANTINE, atomic_write, lock_data_dir, remove_volume_files, set_aside, unlock_data_dir
from .jobs import Cancelled, Job, Progress, Queue, Rate
from .mapping import default_cache_count
from .records import Record
from .spectra import LRU, Condemned, SpectrumCache
from .work import Worker

log = logging.getLogger("fvr.service")


class Store:
    """Records, background preparation within the memory budget, a bounded LRU of spectra, and
    their persistence in ``settings.data_dir`` (``<id>.fvr`` spectrum + ``<id>.json`` record).

    Parameters
    ----------
    settings : Settings
        The data directory (created; its lock is taken at once: :class:`DataDirInUse` when
        another server holds it), the memory budget and the caches' sizes.
    """

    def __init__(self, settings: Settings):
        self.settings = settings
        self.dir = Path(settings.data_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._dir_lock = lock_data_dir(self.dir)  # before anything in it is touched
        (self.dir / "tmp").mkdir(exist_ok=True)
        self.records: dict[str, Record] = {}
        self._live: dict[str, Progress] = {}  # what the running server knows of each record
        self._lock = threading.RLock()
        self.files_lock = threading.Lock()  # orders record/spectrum file changes (persist vs delete)
        count = settings.cache_count or default_cache_count()
        self.spectra = SpectrumCache(self.dir, int(settings.cache_mb * (1 << 20)), count)
        # the frame cache's encoded answers live in the budget too, held for good (at most a
        # quarter of it): renders, reads and preparations reserve what is left
        frame_bytes = min(int(settings.frame_cache_mb * (1 << 20)), int(settings.memory_bytes) // 4)
        self.frames = LRU(frame_bytes)
        self.memory = MemoryLedger(settings.memory_bytes, fixed={"the frame cache (FVR_FRAME_CACHE_MB)": frame_bytes})
        self.rate = Rate()
        self.queue = Queue(Worker(self).run)
        self.demo_id: str | None = None
        self.startup_report: dict = {}
        self.closed = False

    @property
    def tmp_dir(self) -> Path:
        return self.dir / "tmp"

    # ------------------------------------------------------------------ records
    def load_persisted(self) -> int:
        """Register the volumes found in the data directory (:func:`.recovery.load_persisted`);
        returns how many are ready.  What was done is in :attr:`startup_report`."""
        return recovery.load_persisted(self)

    def register(self, rec: Record) -> Progress:
        """Add ``rec`` to the registry (as it is) and return its runtime state."""
        with self._lock:
            self.records[rec.id] = rec
            return self._live.setdefault(rec.id, Progress())

    def _unregister(self, vid: str) -> None:
        with self._lock:
            self.records.pop(vid, None)
            self._live.pop(vid, None)

    def live(self, rec: Record) -> Progress:
        """The runtime state of ``rec``; a record no longer registered (deleted, or replaced by
        a new upload of its volume) gets one that says ``deleted``."""
        with self._lock:
            if self.records.get(rec.id) is rec:
                return self._live.setdefault(rec.id, Progress())
        return Progress(deleted=True)

    def get(self, vid: str) -> Record | None:
        """The record of ``vid``, or None.

        Parameters
        ----------
        vid : str
            A volume id.

        Returns
        -------
        Record | None
        """
        with self._lock:
            return self.records.get(vid)

    def require(self, vid: str) -> Record:
        """The record of ``vid``.

        Parameters
        ----------
        vid : str
            A volume id.

        Returns
        -------
        Record

        Raises
        ------
        NotFound
            No volume has that id (404).
        """
        rec = self.get(vid)
        if rec is None:
            raise NotFound(f"no volume with id {vid}")
        return rec

    def list(self) -> list[Record]:
        """Every record, oldest first.

        Returns
        -------
        list of Record
        """
        with self._lock:
            return sorted(self.records.values(), key=lambda r: r.created)

    def public(self, rec: Record) -> dict:
        """What a client is shown of ``rec``.

        Parameters
        ----------
        rec : Record
            A registered record.

        Returns
        -------
        dict
            :meth:`Record.public` with the running server's progress and queue position.
        """
        live = self.live(rec)
        return rec.public(
            progress=live.fraction() if live.t0 else None,
            shading_progress=live.shading_fraction(),
            queue_position=self.queue.position(rec),
        )

    def delete(self, vid: str) -> None:
        """Forget ``vid`` and remove its files (its preparation stops at its next stage).

        Parameters
        ----------
        vid : str
            A volume id.

        Raises
        ------
        NotFound
            No volume has that id (404).
        """
        with self._lock:
            rec = self.records.pop(vid, None)
            live = self._live.pop(vid, None)
        if rec is None:
            raise NotFound(f"no volume with id {vid}")
        if live is not None:
            live.deleted = True
        self.spectra.pop(vid)
        self.drop_frames(vid)
        with self.files_lock:
            self.remove_files(vid)
        if vid == self.demo_id:
            self.demo_id = None

    def persist(self, rec: Record, durable: bool = True) -> None:
        """Write ``rec`` as it is (atomically; OSError when the data directory cannot take it)."""
        atomic_write(self.dir / f"{rec.id}.json", json.dumps(rec.to_dict(), indent=1).encode(), durable=durable)

    def commit(self, rec: Record, **changes) -> None:
        """Change ``rec``: written first (atomically), then applied; when the write fails
        (OSError, raised) ``rec`` keeps its old state."""
        self.persist(dataclasses.replace(rec, **changes))
        for name, value in changes.items():
            setattr(rec, name, value)

    def remove_files(self, vid: str) -> None:
        remove_volume_files(self.dir, vid)

    def drop_frames(self, vid: str) -> None:
        """Forget the cached views and turntables of ``vid`` (their keys hold it first or second)."""
        self.frames.drop_where(lambda k: vid in k[:2])

    def mark_failed(self, rec: Record, msg: str, *, quarantine: bool = False) -> bool:
        """``rec`` failed: the reason is written to its record (still reported after a restart),
        then shown, and nothing of it is served.  Its spectrum is never deleted; with
        ``quarantine`` (its content is wrong) it is renamed ``<id>.fvr.corrupt-<time>``.  Returns
        whether the failure was recorded: if the record cannot be written the failure is only
        shown and nothing is renamed (on disk record and file stay as they were)."""
        changes = dict(status="failed", stage="failed", error=msg, parts={"plain": False, "shading": False})
        self.spectra.pop(rec.id)
        self.drop_frames(rec.id)
        with self.files_lock:
            if self.live(rec).deleted:
                return False
            try:
                self.commit(rec, **changes)
            except OSError as exc:
                log.warning("could not record the failure of %s (%s): %s", rec.id, exc.strerror or exc, msg)
                for name, value in changes.items():
                    setattr(rec, name, value)
                return False
            if quarantine and self.spectra.path(rec.id).exists():
                try:
                    moved = set_aside(self.spectra.path(rec.id), QUARANTINE)
                    log.warning("spectrum of %s quarantined as %s: %s", rec.id, moved.name, msg)
                except OSError as exc:
                    log.warning("could not quarantine the spectrum of %s: %s", rec.id, exc.strerror or exc)
        return True

    # ------------------------------------------------------------------ admission
    def check_need(self, need: Need) -> None:
        """InsufficientMemory / DiskFull (507) for a need that cannot fit (:func:`.admission.check_need`)."""
        admission.check_need(self, need)

    def admit(self, path, **kw) -> Reservation:
        """The header checked and the read's memory reserved (:func:`.admission.admit`)."""
        return admission.admit(self, path, **kw)

    # ------------------------------------------------------------------ preparation
    def submit(self, rec: Record, volume, *, wait: bool = False) -> Record:
        """Register ``rec`` and prepare ``volume`` in the background (one at a time).

        The record's geometry (:meth:`Record.geometry`: ValueError naming ``spacing``) and the
        need of the volume (:func:`~fvr_numba.service.memory.volume_need`) are checked first
        (:class:`InsufficientMemory` / :class:`DiskFull`, before the record exists).  Without
        ``wait`` the volume is parked in ``tmp/`` (the caller may free it on return) and a volume
        with shading is prepared in two parts (plain first); with ``wait`` (the demo) it is
        prepared in one, and this returns when it is ready (or failed).  A record already
        ready (or preparing) is returned as it is, except one whose gradient part is missing:
        that part is prepared again from ``volume``.

        Parameters
        ----------
        rec : Record
            The new record (``preparing``).
        volume : ndarray
            The volume, (z, y, x).
        wait : bool
            Prepare in one part and return when done.

        Returns
        -------
        Record
            The record that is prepared (``rec``, or the one already registered).

        Raises
        ------
        ValueError
            The geometry is absurd (names ``spacing``; 422).
        InsufficientMemory, DiskFull
            The preparation cannot fit (507).
        Busy
            Too many preparations pending (503).
        """
        rec.geometry()  # ValueError (422) naming spacing before anything is stored
        need = volume_need(volume.shape, volume.dtype, **rec.need_kwargs(split=not wait))
        with self._lock:
            old = self.records.get(rec.id)
            if old is not None and not old.incomplete:
                return old
            self.check_need(need)
            if old is not None and old.status == "ready":  # its gradient part again
                target, kind, live = old, "shading", self.live(old)
                old.shading_error, old.shading_progress = None, 0.0
                live.reset_shading()
            else:
                pending = sum(1 for r in self.records.values() if r.status == "preparing")
                if pending >= self.settings.max_pending:
                    raise Busy(f"{pending} volumes are already being prepared; try again shortly")
                target, kind = rec, ("plain" if rec.shading and not wait else "full")
                rec.estimate = need.public()
                self._live.pop(rec.id, None)
                live = self.register(rec)
        if kind != "shading":
            try:  # on disk at once: a crash before it is ready leaves a record saying so
                with self.files_lock:
                    if not live.deleted:
                        self.persist(rec, durable=False)
            except OSError as exc:
                self._unregister(rec.id)
                raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
        parked = None
        if not wait:
            try:
                parked = park(volume, self.tmp_dir, target.id)
            except OSError as exc:
                if kind == "shading":
                    target.shading_error = f"cannot park the volume in the data directory ({exc.strerror or exc})"
                else:
                    self._unregister(rec.id)
                    with self.files_lock:
                        self.remove_files(rec.id)
                raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
        job = Job(target, kind, parked if parked is not None else volume, need, parked, live)
        fut = self.queue.enqueue(job)
        if wait:
            try:
                fut.result()
            except Cancelled:  # the store closed meanwhile
                pass
        return target

    def wait_idle(self, timeout: float | None = None) -> None:
        """Return once every preparation queued so far has run (tests, scripts)."""
        self.queue.wait_idle(timeout)

    # ------------------------------------------------------------------ spectra
    def spectrum(self, vid: str, *, lit: bool = False) -> tuple[Record, fvr.Spectrum]:
        """The record and the spectrum to render ``vid`` from.

        Parameters
        ----------
        vid : str
            A volume id.
        lit : bool
            The view needs the gradient (lights); a volume with shading whose gradient part is
            still being prepared answers :class:`NotReady` (409) with its progress (or
            :class:`Failed`, 409, when that part failed), while its plain views render.

        Returns
        -------
        (Record, Spectrum)
            The spectrum mapped from the verified file (no file descriptor held).

        Raises
        ------
        NotFound, NotReady, Failed
            404; 409 while preparing; 409 when failed, or when its file fails its checks now
            (the file is quarantined, the record says failed).
        Unavailable
            A resource fault opening the file (503, ``Retry-After``): nothing changes.
        """
        rec = self.require(vid)
        refuse_unservable(rec, lit, self.public, self.queue.position)
        spec = self.spectra.get(vid)
        if spec is not None:
            return rec, spec
        with self.spectra.lock(vid):
            spec = self.spectra.get(vid)
            if spec is None:
                try:
                    spec = self.spectra.open(rec)  # Unavailable (503) for a resource fault: nothing changes
                except Condemned as exc:
                    msg = f"the stored spectrum is unreadable ({exc.reason}); upload the volume again"
                    self.mark_failed(rec, msg, quarantine=not exc.missing)
                    raise Failed(f"volume {vid}: {msg}") from None
                self.spectra.put(vid, spec)
        return rec, spec

    def status(self) -> dict:
        """The memory budget's holders and the queue, for ``/api/health``."""
        return {
            "memory": self.memory.snapshot(),
            "queue": self.queue.snapshot(),
            "disk_promised_bytes": self.queue.promised_disk(),
        }

    def close(self) -> None:
        """Stop: nothing more is prepared (the running preparation stops at its next stage; a
        restart reports it interrupted) and the data directory's lock is released."""
        self.closed = True  # a job waiting for memory gives up, a running prepare stops
        self.queue.close()
        unlock_data_dir(self._dir_lock)
        self._dir_lock = None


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


def refuse_unservable(rec: Record, lit: bool, public, position) -> None:
    """NotReady / Failed (409) unless ``rec`` can be rendered (``lit``: with the gradient);
    ``public(rec)`` and ``position(rec)`` give the progress and queue place to report."""
    vid = rec.id
    if rec.status == "preparing":
        pos = position(rec)
        raise NotReady(
            f"volume {vid} is still preparing (progress {public(rec)['progress']:.2f}"
            + (f"; number {pos} in the queue" if pos else "")
            + ")"
        )
    if rec.status == "failed":
        raise Failed(f"volume {vid} failed to prepare: {rec.error}")
    if lit and rec.shading and not rec.parts.get("shading", True):
        if rec.shading_error is not None:
            raise Failed(f"lit views need the shading spectrum of volume {vid}, which is missing: {rec.shading_error}")
        pct = round(100 * public(rec)["shading_progress"])
        raise NotReady(
            f"the shading spectrum is still being prepared ({pct} %): lit views (lights) of "
            f"volume {vid} answer once it is ready; views without lights render now"
        )
