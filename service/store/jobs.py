"""The preparation queue: jobs, their progress, and the one worker thread that runs them.

* :class:`Progress` is what a running server knows of a volume beyond its record: when its
  preparation (and its gradient part) started, the expected time, prepare's own progress
  fraction, and whether the volume was deleted meanwhile.
* :class:`Rate` calibrates the expected time (seconds per voxel and spectrum) from the
  preparations this store has run: one per store, not shared between stores.
* :class:`Queue` keeps the jobs in order (for the queue positions), the disk each one was
  promised, and hands them to one worker thread: preparations run one at a time.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..memory import Need
from .records import Record


class Cancelled(BaseException):
    """Raised in a preparation's progress callback once its volume was deleted or the store
    closed: prepare stops between its stages (a BaseException, so that no handler of the
    preparation's own errors takes it for a failure; the record stays as it is on disk)."""


def _smoothed(t0: float, estimate: float, done: float) -> float:
    """Prepare's own fraction ``done``, moved on by the time since ``t0`` against the expected
    ``estimate`` (so that a long stage does not look stuck), below 0.95 until it reports more."""
    frac = 1.0 - math.exp(-max(0.0, time.monotonic() - t0) / max(estimate, 1e-3))
    return max(done, min(frac, 0.95))


@dataclass(eq=False)
class Progress:
    """A volume's runtime state (never persisted)."""

    t0: float = 0.0  # when its first (or only) part started
    estimate: float = 1.0  # its expected seconds
    done: float = 0.0  # prepare's own progress fraction (its progress callback)
    st0: float = 0.0  # ... and the same for the gradient part
    sestimate: float = 1.0
    sdone: float = 0.0
    deleted: bool = False

    def start(self, estimate: float) -> None:
        self.t0, self.estimate, self.done = time.monotonic(), estimate, 0.0

    def start_shading(self, estimate: float) -> None:
        self.st0, self.sestimate, self.sdone = time.monotonic(), estimate, 0.0

    def reset_shading(self) -> None:
        self.st0, self.sdone = 0.0, 0.0

    def fraction(self) -> float:
        """The record's progress while prepare runs: reading 0.1; prepare 0.1 -> 0.9 (its own
        progress, smoothed by the expected time between its stages); saving 0.9."""
        return round(0.1 + 0.8 * _smoothed(self.t0, self.estimate, self.done), 3)

    def shading_fraction(self) -> float:
        """The gradient part's progress: 0 until it starts, below 0.99 until it is done."""
        frac = _smoothed(self.st0, self.sestimate, self.sdone) if self.st0 else 0.0
        return round(min(frac, 0.99), 3)


class Rate:
    """Seconds per voxel and spectrum, for the expected time of a preparation; recalibrated by
    every preparation this store runs (a running mean of the last ones)."""

    def __init__(self, seconds_per_voxel: float = 4e-7):
        self.value = float(seconds_per_voxel)

    def expect(self, voxels: int, passes: int) -> float:
        """The expected seconds of a prepare of ``voxels`` with ``passes`` spectra (at least 0.05)."""
        return max(0.05, self.value * voxels * passes)

    def learn(self, seconds: float, voxels: int, passes: int) -> None:
        """Fold in one measured prepare."""
        self.value = 0.5 * self.value + 0.5 * seconds / max(1, voxels * passes)


@dataclass(eq=False)
class Job:
    """One preparation waiting in (or running from) the queue.

    ``kind``: ``"full"`` one prepare with the record's shading; ``"plain"`` the spectrum without
    the gradient, which queues a ``"shading"`` job for the full one after it.  ``source`` is the
    parked ``.npy`` (or, for ``submit(wait=True)``, the array itself)."""

    rec: Record
    kind: str
    source: object
    need: Need
    parked: Path | None = None
    live: Progress | None = None


class Queue:
    """The jobs in order, the disk promised to them, and the worker thread running them."""

    def __init__(self, run):
        self._run = run  # run(job): the worker's body
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fvr-prepare")
        self._lock = threading.Lock()
        self._waiting: list[Job] = []  # queued, in order (the one preparing is not in it)
        self._disk: dict[Job, int] = {}  # disk promised to queued and running jobs

    def enqueue(self, job: Job) -> Future:
        """Queue ``job`` at the end; the future is done when it has run."""
        with self._lock:
            self._waiting.append(job)
            self._disk[job] = job.need.disk_bytes
        return self._pool.submit(self._run, job)

    def started(self, job: Job) -> None:
        """``job`` left the waiting line (it runs now, or was given up)."""
        with self._lock:
            if job in self._waiting:
                self._waiting.remove(job)

    def finished(self, job: Job) -> None:
        """``job`` is over: it waits no more and its disk is no longer promised."""
        with self._lock:
            if job in self._waiting:
                self._waiting.remove(job)
            self._disk.pop(job, None)

    def position(self, rec: Record) -> int | None:
        """1-based place of ``rec``'s first waiting job, None when it has none."""
        with self._lock:
            for i, job in enumerate(self._waiting):
                if job.rec is rec:
                    return i + 1
        return None

    def promised_disk(self) -> int:
        """The disk the queued and running jobs will take."""
        with self._lock:
            return sum(self._disk.values())

    def snapshot(self) -> list[dict]:
        """The waiting jobs, in order: ``{"id", "part"}``."""
        with self._lock:
            return [{"id": j.rec.id, "part": j.kind} for j in self._waiting]

    def wait_idle(self, timeout: float | None = None) -> None:
        """Return once every job queued before this call has run (TimeoutError after ``timeout``)."""
        self._pool.submit(lambda: None).result(timeout)

    def close(self) -> None:
        """Run nothing more (queued jobs are dropped; the running one finishes on its own)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
