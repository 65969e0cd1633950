"""The worker's side of the queue: one job after reserving its memory, each part of a
preparation, and what a failure leaves in the record.

* ``prepare(..., path=tmp/<id>.fvr)`` writes the spectrum file itself (nothing of it in RAM);
  the file is named for its volume (``info.volume_id`` in its header), renamed to ``<id>.fvr``
  and read back with every checksum verified before the record says ``ready``
  (:meth:`~fvr_numba.service.store.spectra.SpectrumCache.install`);
* a volume with shading is prepared in two parts: the plain spectrum first (the record is
  ``ready`` with ``parts: {"plain": true, "shading": false}``: plain views render), then the
  spectrum with the gradient, which replaces the file atomically (``parts.shading`` true; lit
  views answer 409 until then).  Frames cached from the plain spectrum are dropped at the swap.
"""

from __future__ import annotations

import json
import logging
import time

import numpy as np

import fvr_numba as fvr

from ..memory import release_memory
from .jobs import Cancelled, Job
from .records import Record, labels_path, scrub
from .spectra import Condemned, prepared_choices

log = logging.getLogger("fvr.service")


def prepare_record(rec: Record, volume, *, shading: bool, out, progress):
    """``prepare`` with the record's settings (quality, spacing, units and bone map): one call
    for the plain part and the part with the gradient, so that they cannot drift apart.  The
    spectrum file names its volume (``info["volume_id"]``, written with the file, never patched
    into it afterwards).  A channel volume's label map waits beside ``out`` (:func:`labels_path`)."""
    chan = rec.prepare_kwargs(out.parent)
    if "labels" in chan:
        chan["labels"] = np.load(chan["labels"], mmap_mode="r")
    return fvr.prepare(
        volume,
        quality=rec.quality,
        shading=shading,
        spacing=tuple(rec.spacing),
        progress=progress,
        path=out,
        units=rec.units,
        bone=rec.bone,
        info={"volume_id": rec.id},
        **chan,
    )


def _choices(spec) -> dict:
    """:func:`prepared_choices` as the record will read them back (through JSON)."""
    return json.loads(json.dumps(prepared_choices(spec)))


def _fraction(args) -> float:
    """prepare's progress as a fraction: ``(fraction, stage)`` or ``(done, total, stage)``."""
    if len(args) >= 3:
        done, total = args[0], args[1]
        return float(done) / float(total) if total else 1.0
    return float(args[0])


def failure_message(rec: Record, exc: BaseException, folder=None) -> str | None:
    """The message a failed preparation leaves in its record (None: not ours to catch); it never
    names a path of the server (``folder``, the data directory, is cut out of what is shown)."""
    if isinstance(exc, MemoryError):
        return (
            f"out of memory while preparing the spectrum ({exc})"
            if str(exc)
            else "out of memory while preparing the spectrum"
        )
    if isinstance(exc, Condemned):
        return f"the spectrum did not read back intact ({exc.reason}); upload the volume again"
    if isinstance(exc, fvr.SpectrumFileError):
        return scrub(f"the spectrum did not read back intact ({exc})", folder)
    if isinstance(exc, OSError):
        return f"cannot write the spectrum to the data directory ({exc.strerror or type(exc).__name__})"
    if isinstance(exc, (ValueError, TypeError)):
        return scrub(str(exc), folder)
    if isinstance(exc, Exception):  # never let a worker die silently
        log.error("preparation of %s failed", rec.id, exc_info=exc)
        return f"internal error while preparing ({type(exc).__name__})"
    return None


class Worker:
    """Runs the jobs of one store's queue (in its worker thread)."""

    def __init__(self, store):
        self.store = store

    def run(self, job: Job) -> None:
        """One job of the queue: wait for its memory, prepare, hand the parked volume on to the
        next part or remove it."""
        store, rec, live = self.store, job.rec, job.live
        token = None
        handed_on = False
        try:
            if live.deleted or (job.kind == "shading" and rec.status != "ready"):
                return
            part = job.need.parts["plain" if job.kind == "plain" else "full"]
            token = store.memory.reserve(
                part["peak_bytes"], f"preparing {rec.id} ({job.kind})", cancelled=lambda: live.deleted or store.closed
            )
            store.queue.started(job)
            if token is None or live.deleted or (job.kind == "shading" and rec.status != "ready"):
                return
            if job.kind == "shading":
                self._shading_part(job)
            else:
                handed_on = self._first_part(job)
        finally:
            store.memory.release(token)
            store.queue.finished(job)
            if job.parked is not None and not handed_on:
                job.parked.unlink(missing_ok=True)
            release_memory()

    @staticmethod
    def _source(job: Job):
        return np.load(job.parked, mmap_mode="r") if job.parked is not None else job.source

    def _first_part(self, job: Job) -> bool:
        """The first (or only) part; True when a gradient part was queued after it."""
        store, rec, live = self.store, job.rec, job.live
        shading = bool(rec.shading) if job.kind == "full" else False
        stage = store.tmp_dir / f"{rec.id}.fvr"
        follows = False
        try:
            volume = self._source(job)
            passes = 2 if shading else 1
            live.start(store.rate.expect(volume.size, passes))
            rec.stage = "transform"
            rec.progress = 0.1

            def progress(*args):
                if live.deleted or store.closed:
                    raise Cancelled()
                live.done, rec.stage = _fraction(args), args[-1]

            spec = prepare_record(rec, volume, shading=shading, out=stage, progress=progress)
            dt = time.monotonic() - live.t0
            store.rate.learn(dt, volume.size, passes)
            ready = dict(
                nbytes=int(spec.nbytes),
                prepared=_choices(spec),
                prepare_seconds=round(dt, 3),
                parts={"plain": True, "shading": shading},
                status="ready",
                stage="ready",
                progress=1.0,
                error=None,
            )
            if rec.shading:
                ready.update(
                    shading_progress=1.0 if shading else 0.0, shading_seconds=round(dt, 3) if shading else None
                )
            del spec, volume
            if live.deleted:
                return False
            rec.stage, rec.progress = "saving", 0.9
            follows = rec.shading and not shading
            if follows:  # queued before the record says ready, so that it shows its place at once
                store.queue.enqueue(Job(rec, "shading", job.source, job.need, job.parked, live))
            if store.spectra.install(store, rec, live, stage, ready):
                log.info(
                    "prepared %s %s in %.2f s%s",
                    rec.id,
                    rec.shape,
                    dt,
                    " (plain; the gradient part follows)" if follows else "",
                )
            return follows  # the next part owns the parked volume (and skips a volume gone)
        except BaseException as exc:
            msg = failure_message(rec, exc, store.dir)
            if msg is None:
                raise
            store.mark_failed(rec, msg, quarantine=isinstance(exc, Condemned))
            return follows
        finally:
            stage.unlink(missing_ok=True)
            if not follows:
                labels_path(store.tmp_dir, rec.id).unlink(missing_ok=True)

    def _shading_part(self, job: Job) -> None:
        """The gradient part after the plain one: the full spectrum replaces the plain file."""
        store, rec, live = self.store, job.rec, job.live
        stage = store.tmp_dir / f"{rec.id}.fvr"
        try:
            volume = self._source(job)
            live.start_shading(store.rate.expect(volume.size, 2))

            def progress(*args):
                if live.deleted or store.closed:
                    raise Cancelled()
                live.sdone = _fraction(args)

            spec = prepare_record(rec, volume, shading=True, out=stage, progress=progress)
            dt = time.monotonic() - live.st0
            store.rate.learn(dt, volume.size, 2)
            swapped = dict(
                nbytes=int(spec.nbytes),
                prepared=_choices(spec),
                parts={"plain": True, "shading": True},
                shading_progress=1.0,
                shading_seconds=round(dt, 3),
                shading_error=None,
            )
            del spec, volume
            if live.deleted or rec.status != "ready":
                return
            if store.spectra.install(store, rec, live, stage, swapped):
                log.info("prepared the gradient part of %s in %.2f s", rec.id, dt)
        except BaseException as exc:
            msg = failure_message(rec, exc, store.dir)
            if msg is None:
                raise
            if isinstance(exc, Condemned):  # the file in place is the bad one: a failure of the volume
                store.mark_failed(rec, msg, quarantine=True)
                return
            log.warning("the gradient part of %s failed: %s", rec.id, msg)
            with store.files_lock:
                if not live.deleted and rec.status == "ready":
                    try:
                        store.commit(rec, shading_error=msg, shading_progress=None)
                    except OSError:  # not recorded: at a restart the plain part is found as it is
                        rec.shading_error, rec.shading_progress = msg, None
        finally:
            stage.unlink(missing_ok=True)
