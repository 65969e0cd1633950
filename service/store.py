"""The volume store: records, background preparation within the memory budget, a bounded LRU
of spectra, and their persistence in ``FVR_DATA_DIR`` (``<id>.fvr`` spectrum + ``<id>.json``
record).

Only content hashes are ever used as file names.  Preparation:

* an upload is admitted against the memory budget before it is read (:meth:`Store.admit`: its
  header's voxels against the voxel limit, 413; the model's need against the budget and the
  disk, 507) and while it is read its array is reserved in the ledger
  (:class:`~fvr_numba.service.memory.MemoryLedger`);
* :meth:`Store.submit` parks the volume as a ``.npy`` in the data directory's ``tmp/`` (so a
  volume waiting for its turn holds no memory) and queues its preparation; preparations run one
  at a time, each after reserving its predicted peak (it waits while reads hold the rest);
* ``prepare(..., out=tmp/<id>.fvr)`` writes the spectrum file itself (nothing of it in RAM);
  the file is named for its volume (``info.volume_id`` in its header), renamed to ``<id>.fvr``
  and read back with every checksum verified before the record says ``ready``;
* a volume with shading is prepared in two parts: the plain spectrum first (the record is
  ``ready`` with ``parts: {"plain": true, "shading": false}``: plain views render), then the
  spectrum with the gradient, which replaces the file atomically (``parts.shading`` true; lit
  views answer 409 until then).  Frames cached from the plain spectrum are dropped at the swap.

Crash safety:

* a record (``<id>.json``, status ``preparing``) is written when an upload is accepted, and
  rewritten as ``ready`` only after its spectrum file has been written (temporary name, fsync,
  rename) and read back with every checksum verified;
* the spectrum that is served is that verified file, memory-mapped: what a client sees before
  and after a restart is the same bytes, and spectra evicted from the LRU cost no anonymous
  memory when they come back;
* on start, :meth:`Store.load_persisted` deletes leftover temporary files (``tmp/`` entirely:
  uploads, parked volumes, spectra being written), reports a volume whose preparation was
  interrupted as ``failed`` (or ``ready`` when its spectrum file had been completed and
  verifies; a plain spectrum whose gradient part was interrupted stays ``ready`` with
  ``shading_error`` saying so, and uploading the volume again prepares that part), and checks
  every stored spectrum's header and size, so a truncated or foreign file is reported instead
  of served (bit flips inside the arrays are caught by the checksums when the spectrum is
  first mapped).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import json
import logging
import math
import os
import re
import shutil
import struct
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from copy import deepcopy
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

import fvr_numba as fvr
from fvr_numba import io as fio
from fvr_numba.spectrum import MAGIC, fsync_dir

from .memory import READ_COPIES, MemoryLedger, Need, Reservation, gb, volume_need
from .settings import Settings

log = logging.getLogger("fvr.service")

ID_RE = re.compile(r"^[0-9a-f]{24}$")
ID_PATTERN = ID_RE.pattern


def volume_id(content_sha256: str, settings: dict) -> str:
    """The id of an upload: a hash of its bytes and of every setting that shapes the spectrum."""
    h = hashlib.sha256()
    h.update(content_sha256.encode())
    h.update(json.dumps(settings, sort_keys=True, separators=(",", ":")).encode())
    h.update(f"fvr-numba/{fvr.__version__}".encode())
    return h.hexdigest()[:24]


def display_name(name: str | None) -> str:
    """A file name made safe to show (never used as a path): last component, printable, short."""
    if not name:
        return "volume"
    name = re.split(r"[\\/]", str(name))[-1]
    name = "".join(ch for ch in name if ch.isprintable() and ch not in "\x00<>\"'`")
    name = name.strip() or "volume"
    return name[:96] + ("…" if len(name) > 96 else "")


@dataclass
class Record:
    id: str
    name: str
    shape: list  # the file's (z, y, x)
    dtype: str
    format: str
    spacing: list  # (dz, dy, dx) used for rendering (the file's, an override, or 1, 1, 1)
    quality: str
    shading: bool
    status: str = "preparing"  # preparing | ready | failed
    progress: float = 0.1
    stage: str = "queued"  # queued -> transform -> saving -> ready | failed
    error: str | None = None
    nbytes: int = 0
    created: float = field(default_factory=time.time)
    source: str = "upload"
    prepare_seconds: float | None = None  # to the first (plain) view
    reoriented: str = ""  # what the reader did to put the file's axes onto LPS (io._canonical)
    frame: str | None = None  # "LPS" when the reader established the patient frame (meta["frame"])
    units: str | None = None  # "hu": CT numbers, prepared as max(HU + 1000, 0) for DRRs (fvr_numba.drr)
    bone: list | None = None  # [threshold_hu, scale]: the bone map of units "hu"
    # the spectra that are ready: "plain" (views without lights) and "shading" (with the gradient);
    # empty in records from before the parts (then taken from the file)
    parts: dict = field(default_factory=dict)
    shading_progress: float | None = None  # 0..1 while the gradient part is prepared, then 1.0
    shading_error: str | None = None  # why the gradient part is missing (the plain views still render)
    shading_seconds: float | None = None
    estimate: dict | None = None  # the model's prediction (memory.Need.public)
    # what prepare chose for this volume (from the spectrum's info): "storage" (float16 / float32
    # and the predicted float16 error), "filter_choice" (the filter, its predicted aliasing
    # error, the bound, "upgraded" where the preset's own filter would break it), "filter" and
    # "marks" (computed, and the bound on their number)
    prepared: dict | None = None
    # not serialised
    _t0: float = 0.0
    _estimate: float = 1.0
    _deleted: bool = False
    _done: float = 0.0  # prepare's own progress fraction (its progress callback)
    _st0: float = 0.0  # ... and the same for the gradient part
    _sestimate: float = 1.0
    _sdone: float = 0.0
    _position: object = None  # the store's queue position of this record (a callable)

    def to_dict(self) -> dict:
        """The serialised fields (copies)."""
        return {f.name: deepcopy(getattr(self, f.name)) for f in fields(self) if not f.name.startswith("_")}

    @property
    def shading_pending(self) -> bool:
        """Ready with the plain spectrum, the gradient part asked for and still to come."""
        return self.status == "ready" and self.shading and not self.parts.get("shading") and self.shading_error is None

    @property
    def incomplete(self) -> bool:
        """Failed, or ready without the gradient part it asked for and none coming: uploading
        the volume again prepares what is missing."""
        return self.status == "failed" or (
            self.status == "ready" and self.shading and not self.parts.get("shading") and self.shading_error is not None
        )

    def public(self) -> dict:
        d = self.to_dict()
        if self.status == "preparing" and self.stage in PREPARE_STAGES:
            # reading 0.1; prepare 0.1 -> 0.9 (its own progress, smoothed by the expected time
            # between its stages); saving 0.9
            frac = 1.0 - math.exp(-max(0.0, time.monotonic() - self._t0) / max(self._estimate, 1e-3))
            d["progress"] = round(0.1 + 0.8 * max(self._done, min(frac, 0.95)), 3)
        if not d["parts"]:
            d["parts"] = {"plain": self.status == "ready", "shading": self.status == "ready" and self.shading}
        if self.shading_pending:
            frac = 0.0
            if self._st0:
                frac = 1.0 - math.exp(-max(0.0, time.monotonic() - self._st0) / max(self._sestimate, 1e-3))
                frac = max(self._sdone, min(frac, 0.95))
            d["shading_progress"] = round(min(frac, 0.99), 3)
        waiting = (self.status == "preparing" and self.stage == "queued") or self.shading_pending
        d["queue_position"] = self._position() if waiting and callable(self._position) else None
        d["default_size"] = list(fvr.default_size(self.shape, min(self.spacing), self.spacing))
        return d


#: The stages ``fvr.prepare`` reports through its progress callback.
PREPARE_STAGES = ("transform", "marks", "gradient", "encode", "done")


class LRU:
    """A byte-bounded, thread-safe LRU dict."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._d: OrderedDict = OrderedDict()
        self._sizes: dict = {}
        self.bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            if key not in self._d:
                return None
            self._d.move_to_end(key)
            return self._d[key]

    def put(self, key, value, nbytes: int):
        with self._lock:
            if key in self._d:
                self.bytes -= self._sizes.pop(key)
                del self._d[key]
            self._d[key] = value
            self._sizes[key] = int(nbytes)
            self.bytes += int(nbytes)
            while self.bytes > self.max_bytes and len(self._d) > 1:
                old, _ = self._d.popitem(last=False)
                self.bytes -= self._sizes.pop(old)

    def pop(self, key):
        with self._lock:
            if key in self._d:
                self.bytes -= self._sizes.pop(key)
                return self._d.pop(key)
        return None

    def drop_where(self, pred):
        with self._lock:
            for key in [k for k in self._d if pred(k)]:
                self.bytes -= self._sizes.pop(key)
                del self._d[key]

    def __len__(self):
        return len(self._d)


class DataDirInUse(RuntimeError):
    """Another live server holds the data directory's lock."""


try:
    import fcntl
except ImportError:  # not POSIX: no lock (documented)
    fcntl = None

LOCK_NAME = ".lock"


def lock_data_dir(path: Path) -> int | None:
    """Take the data directory's exclusive lock (``flock`` on ``DIR/.lock``) for this process.

    One server per data directory: a second one would delete the first's temporary files and
    report its running preparations as interrupted.  The lock is the kernel's, so it dies with
    its process (also on SIGKILL: no stale lock to clean up).  Returns the descriptor to pass
    to :func:`unlock_data_dir` (None where ``fcntl`` is missing); raises :class:`DataDirInUse`
    naming the holder's pid."""
    if fcntl is None:
        return None
    fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        try:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        finally:
            os.close(fd)
        raise DataDirInUse(
            f"data directory {path} is in use by another fvr-numba server (pid {holder}); "
            "stop it or choose another FVR_DATA_DIR / --data-dir"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def unlock_data_dir(fd: int | None) -> None:
    if fd is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def check_data_dir_free(path: Path) -> None:
    """Raise :class:`DataDirInUse` if a live server holds ``path`` (takes and drops the lock)."""
    path = Path(path)
    if path.is_dir():
        unlock_data_dir(lock_data_dir(path))


class StoreError(Exception):
    """A request the store cannot serve (the message says why).  Plain exceptions: the HTTP
    layer maps each kind to a status in one table (:data:`fvr_numba.service.errors.ERROR_STATUS`)."""


class NotFound(StoreError):
    """No volume has that id."""


class NotReady(StoreError):
    """The volume is still being prepared."""


class Failed(StoreError):
    """The volume's preparation failed, or its stored spectrum is unreadable."""


class Busy(StoreError):
    """Too many preparations are pending; try again shortly."""


class DiskFull(StoreError):
    """The data directory cannot be written to (full, or not writable), or has no room for a
    volume's preparation."""


class InsufficientMemory(StoreError):
    """Preparing the volume needs more memory than the whole budget (``FVR_MEMORY_MB``)."""


def _atomic_write(path: Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to a temporary name beside ``path``, fsync (when ``durable``), rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


#: Temporary names of :func:`_atomic_write` and :meth:`fvr_numba.Spectrum.save` (``.NAME.tmp-…``);
#: everything in the data directory's ``tmp/`` is temporary too.
_TMP_RE = re.compile(r"^\.[0-9a-f]{24}\.(json|fvr)\.tmp-[0-9-]+$")

try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    _malloc_trim = _libc.malloc_trim
    _malloc_trim.argtypes = [ctypes.c_size_t]
except (OSError, AttributeError):  # not glibc
    _malloc_trim = None


def release_memory() -> None:
    """Hand freed heap pages back to the OS (glibc keeps a preparation's freed buffers otherwise)."""
    if _malloc_trim is not None:
        try:
            _malloc_trim(0)
        except Exception:  # pragma: no cover
            pass


def _prepare_record(rec, volume, *, shading: bool, out, progress):
    """``prepare`` with the record's settings (quality, spacing, units and bone map): one call
    for the plain part and the part with the gradient, so that they cannot drift apart."""
    return fvr.prepare(
        volume,
        quality=rec.quality,
        shading=shading,
        spacing=tuple(rec.spacing),
        progress=progress,
        out=out,
        units=rec.units,
        bone=rec.bone,
    )


def prepared_choices(spec) -> dict:
    """The choices ``prepare`` made for a volume, for its record (None where a spectrum from
    before them lacks one)."""
    info = spec.info or {}
    return {
        "storage": deepcopy(info.get("storage")),
        "filter_choice": deepcopy(info.get("filter_choice")),
        "filter": spec.filter.name,
        "marks": deepcopy(info.get("marks")),
        "marked_fraction": info.get("marked_fraction"),
    }


def _check_identity(spec, rec) -> None:
    """The spectrum file belongs to ``rec``: the id it names (files from before that field have
    none), its shape, and no gradient unless asked for (a record with shading may be served its
    plain part first); raises :class:`fvr_numba.SpectrumFileError`."""
    named = (spec.info or {}).get("volume_id")
    if named is not None and named != rec.id:
        raise fvr.SpectrumFileError(f"{rec.id}.fvr holds the spectrum of another volume ({named})")
    if list(spec.shape) != list(rec.shape) or (spec.shading and not rec.shading):
        raise fvr.SpectrumFileError(
            f"{rec.id}.fvr holds shape {list(spec.shape)} shading={spec.shading}, the record says "
            f"{list(rec.shape)} shading={bool(rec.shading)}"
        )


def name_spectrum_file(path: Path, vid: str) -> None:
    """Write ``info.volume_id`` into the header of the spectrum file ``path`` (as ``prepare(out=)``
    wrote it: the JSON header padded with blanks to its reserved room, which the id fits; the
    arrays and their checksums are untouched), fsynced.  A file without that room is rewritten
    by :meth:`fvr_numba.Spectrum.save` instead."""
    with open(path, "r+b") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise fvr.SpectrumFileError(f"{path.name}: not a fvr-numba spectrum file")
        (hlen,) = struct.unpack("<Q", fh.read(8))
        if hlen > 1 << 20:
            raise fvr.SpectrumFileError(f"{path.name}: header too large")
        header = json.loads(fh.read(hlen).decode())
        header["info"] = dict(header.get("info") or {}, volume_id=vid)
        text = json.dumps(header).encode()
        if len(text) <= hlen:
            fh.seek(len(MAGIC) + 8)
            fh.write(text + b" " * (hlen - len(text)))  # JSON allows trailing blanks
            fh.flush()
            os.fsync(fh.fileno())
            return
    spec = fvr.Spectrum.load(path, mmap=True, verify=False)
    spec.info = dict(spec.info or {}, volume_id=vid)
    spec.save(path)


@dataclass(eq=False)
class _Job:
    """One preparation waiting in (or running from) the store's queue.

    ``kind``: ``"full"`` one prepare with the record's shading; ``"plain"`` the spectrum without
    the gradient, which queues a ``"shading"`` job for the full one after it.  ``source`` is the
    parked ``.npy`` (or, for ``submit(wait=True)``, the array itself)."""

    rec: Record
    kind: str
    source: object
    need: Need
    parked: Path | None = None


INTERRUPTED = "preparation was interrupted (the server stopped); upload the volume again"
INTERRUPTED_SHADING = (
    "the shading spectrum's preparation was interrupted (the server stopped); upload the "
    "volume again to add it (views without lights render)"
)


class Store:
    #: seconds per voxel and spectrum for the progress estimate; recalibrated by every prepare
    _rate = 4e-7

    def __init__(self, settings: Settings):
        self.settings = settings
        self.dir = Path(settings.data_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._dir_lock = lock_data_dir(self.dir)  # before anything in it is touched
        (self.dir / "tmp").mkdir(exist_ok=True)
        self.records: dict[str, Record] = {}
        self._lock = threading.RLock()
        self.spectra = LRU(int(settings.cache_mb * (1 << 20)))
        self.frames = LRU(int(settings.frame_cache_mb * (1 << 20)))
        self.memory = MemoryLedger(settings.memory_bytes)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fvr-prepare")
        self._waiting: list[_Job] = []  # queued, in order (the one preparing is not in it)
        self._disk: dict[_Job, int] = {}  # disk promised to queued and running jobs
        self._load_locks: dict[str, threading.Lock] = {}
        self._files = threading.Lock()  # orders record/spectrum file changes (persist vs delete)
        self.demo_id: str | None = None
        self.startup_report: dict = {}
        self._closed = False

    @property
    def tmp_dir(self) -> Path:
        return self.dir / "tmp"

    # ------------------------------------------------------------------ persistence
    def load_persisted(self) -> int:
        """Register the volumes found in the data directory; returns how many are ready.

        Ready volumes are served again (spectra are mapped lazily, checksums verified then);
        an interrupted preparation, a missing or structurally broken spectrum file becomes a
        ``failed`` record with the reason; leftover temporary files and spectrum files without
        a record are deleted.  What was done is in :attr:`startup_report`."""
        report = {"ready": 0, "failed": 0, "recovered": 0, "removed_tmp": 0, "removed_orphans": 0, "skipped": 0}
        for f in list(self.tmp_dir.glob("*")) + [f for f in self.dir.iterdir() if _TMP_RE.match(f.name)]:
            try:
                f.unlink()
                report["removed_tmp"] += 1
            except OSError:
                pass
        metas = {m.stem for m in self.dir.glob("*.json") if ID_RE.match(m.stem)}
        for f in self.dir.glob("*.fvr"):
            if ID_RE.match(f.stem) and f.stem not in metas:
                try:
                    f.unlink()
                    report["removed_orphans"] += 1
                except OSError:
                    pass
        for vid in sorted(metas):
            meta = self.dir / f"{vid}.json"
            try:
                d = json.loads(meta.read_text())
                names = Record.__dataclass_fields__
                rec = Record(**{k: v for k, v in d.items() if k in names and not k.startswith("_")})
                if rec.id != vid:
                    raise ValueError(f"record names id {rec.id!r}")
                if not isinstance(rec.parts, dict):
                    raise ValueError("parts is not an object")
                rec.public()  # types sane enough to be listed
            except (OSError, ValueError, TypeError, AttributeError, KeyError) as exc:
                log.warning("skipping unreadable record %s: %s", meta.name, exc)
                report["skipped"] += 1
                continue
            if rec.status not in ("ready", "failed"):
                # interrupted: ready after all if its spectrum file was completed and verifies
                problem, shaded = self._check_spectrum_file(rec, verify=True)
                if problem is None:
                    rec.status, rec.stage, rec.progress, rec.error = "ready", "ready", 1.0, None
                    rec.nbytes = rec.nbytes or self._spectrum_nbytes(rec.id)
                    self._set_parts(rec, shaded)
                    self._persist(rec)
                    report["recovered"] += 1
                else:
                    self._mark_failed(rec, INTERRUPTED)
            elif rec.status == "ready":
                problem, shaded = self._check_spectrum_file(rec, verify=False)
                if problem is not None:
                    self._mark_failed(rec, f"the stored spectrum is unreadable ({problem}); upload the volume again")
                elif rec.parts != {"plain": True, "shading": shaded} or (
                    rec.shading and not shaded and rec.shading_error is None
                ):
                    self._set_parts(rec, shaded)
                    self._persist(rec)
            with self._lock:
                self.records[vid] = rec
            report["ready" if rec.status == "ready" else "failed"] += 1
        self.startup_report = report
        if report["failed"] or report["removed_tmp"] or report["skipped"] or report["removed_orphans"]:
            log.warning("data directory %s: %s", self.dir, report)
        return report["ready"]

    @staticmethod
    def _set_parts(rec: Record, shaded: bool) -> None:
        """The parts of a ready record from its file: a plain file of a record with shading is
        its first part, whose gradient part this server will not finish (it was stopped)."""
        rec.parts = {"plain": True, "shading": bool(shaded)}
        if rec.shading and not shaded and rec.shading_error is None:
            rec.shading_error, rec.shading_progress = INTERRUPTED_SHADING, None
        elif shaded:
            rec.shading_error, rec.shading_progress = None, 1.0

    def _check_spectrum_file(self, rec: Record, verify: bool) -> tuple[str | None, bool]:
        """(None, has the gradient) when ``<id>.fvr`` is a complete spectrum of ``rec``, else
        (the problem, False)."""
        path = self.dir / f"{rec.id}.fvr"
        if not path.exists():
            return "the spectrum file is missing", False
        try:
            spec = fvr.Spectrum.load(path, mmap=True, verify=verify)
        except (fvr.SpectrumFileError, OSError, ValueError, KeyError, TypeError) as exc:
            return str(exc), False
        try:
            _check_identity(spec, rec)
        except fvr.SpectrumFileError as exc:
            return str(exc), False
        return None, spec.shading

    def _spectrum_nbytes(self, vid: str) -> int:
        try:
            return int(fvr.Spectrum.load(self.dir / f"{vid}.fvr", mmap=True, verify=False).nbytes)
        except (fvr.SpectrumFileError, OSError, ValueError):
            return 0

    def _drop_frames(self, vid: str) -> None:
        """Forget the cached views and turntables of ``vid`` (their keys hold it first or second)."""
        self.frames.drop_where(lambda k: vid in k[:2])

    def _mark_failed(self, rec: Record, msg: str) -> None:
        """``rec`` failed: the reason is kept (and persisted, so it is still reported after a
        restart), its spectrum file is removed and nothing of it is served."""
        rec.status, rec.stage, rec.error = "failed", "failed", msg
        rec.parts = {"plain": False, "shading": False}
        self.spectra.pop(rec.id)
        self._drop_frames(rec.id)
        with self._files:
            if rec._deleted:
                return
            try:
                (self.dir / f"{rec.id}.fvr").unlink()
            except FileNotFoundError:
                pass
            try:
                self._persist(rec)
            except OSError as exc:
                log.warning("could not record the failure of %s: %s", rec.id, exc)

    def _persist(self, rec: Record, durable: bool = True) -> None:
        _atomic_write(self.dir / f"{rec.id}.json", json.dumps(rec.to_dict(), indent=1).encode(), durable=durable)

    # ------------------------------------------------------------------ records
    def get(self, vid: str) -> Record | None:
        with self._lock:
            return self.records.get(vid)

    def require(self, vid: str) -> Record:
        rec = self.get(vid)
        if rec is None:
            raise NotFound(f"no volume with id {vid}")
        return rec

    def list(self) -> list[Record]:
        with self._lock:
            return sorted(self.records.values(), key=lambda r: r.created)

    def delete(self, vid: str) -> None:
        with self._lock:
            rec = self.records.pop(vid, None)
        if rec is None:
            raise NotFound(f"no volume with id {vid}")
        rec._deleted = True
        self.spectra.pop(vid)
        self._drop_frames(vid)
        with self._files:
            self._remove_files(vid)
        if vid == self.demo_id:
            self.demo_id = None

    # ------------------------------------------------------------------ admission
    def check_voxels(self, shape, voxels: int) -> None:
        """VolumeTooLargeError (413) for a header declaring more voxels than the limit."""
        limit = self.settings.max_voxels
        if voxels > limit:
            raise fio.VolumeTooLargeError(
                f"the file's header declares shape {list(shape)} (z, y, x): {voxels:,} voxels, more than the limit "
                f"of {limit:,} voxels ({self.settings.source('max_voxels')})"
            )

    def check_need(self, need: Need) -> None:
        """Refuse (before anything is allocated) a volume whose preparation cannot fit: its
        memory over the whole budget (:class:`InsufficientMemory`, 507), or its disk over what
        the data directory has left besides what queued preparations will take (:class:`DiskFull`,
        507)."""
        budget = self.memory.total
        if need.memory_bytes > budget:
            peaks = ", ".join(f"{name} spectrum {gb(e['peak_bytes'])}" for name, e in need.parts.items())
            raise InsufficientMemory(
                f"preparing this {need.describe()} volume (z, y, x; quality={need.quality}"
                f"{', with shading' if need.shading else ''}) needs {gb(need.memory_bytes)} of memory (reading it "
                f"{gb(need.read_bytes)}; {peaks} at the peak); the memory budget is {gb(budget)} "
                f"({self.settings.source('memory_mb')})"
            )
        try:
            free = shutil.disk_usage(self.dir).free
        except OSError:
            return
        with self._lock:
            promised = sum(self._disk.values())
        if need.disk_bytes > free - promised:
            raise DiskFull(
                f"preparing this {need.describe()} volume needs {gb(need.disk_bytes)} of disk in the data directory; "
                f"{gb(max(0, free - promised))} is free"
                + (f" besides the {gb(promised)} that the preparations already queued will take" if promised else "")
            )

    def admit(
        self,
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
        reserved as :data:`~fvr_numba.service.memory.READ_COPIES` times the upload's bytes (at
        most what the voxel limit allows) and the need is checked by :meth:`submit`.

        Returns
        -------
        Reservation
            Release it once the volume is submitted (or its reading failed).
        """
        hdr = fio.read_header(
            path,
            name=name,
            fmt=fmt,
            shape=shape,
            dtype=dtype,
            byteorder=byteorder,
            array=array,
            max_voxels=self.settings.max_voxels,
        )
        if hdr is not None:
            self.check_voxels(hdr["shape"], hdr["voxels"])
            need = volume_need(hdr["shape"], hdr["dtype"], quality=quality, shading=shading)
            self.check_need(need)
            nbytes = need.read_bytes
        else:
            nbytes = min(READ_COPIES * 8 * self.settings.max_voxels, READ_COPIES * int(upload_bytes))
        what = f"reading {display_name(name)}"
        token = self.memory.reserve(nbytes, what, timeout=self.settings.memory_wait_seconds)
        if token is None:
            raise Busy(
                f"reading this upload needs {gb(nbytes)} of the memory budget ({gb(self.memory.total)}), "
                "which other uploads and preparations hold; try again shortly"
            )
        return Reservation(self.memory, token, nbytes)

    def _position(self, rec: Record) -> int | None:
        with self._lock:
            for i, job in enumerate(self._waiting):
                if job.rec is rec:
                    return i + 1
        return None

    # ------------------------------------------------------------------ preparation
    def submit(self, rec: Record, volume, *, wait: bool = False) -> Record:
        """Register ``rec`` and prepare ``volume`` in the background (one at a time).

        The need of the volume (:func:`~fvr_numba.service.memory.volume_need`) is checked first
        (:class:`InsufficientMemory` / :class:`DiskFull`, before the record exists).  Without
        ``wait`` the volume is parked in ``tmp/`` (the caller may free it on return) and a volume
        with shading is prepared in two parts (plain first); with ``wait`` (the demo) it is
        prepared in one, and this returns when it is ready (or failed).  A record already
        ready (or preparing) is returned as it is, except one whose gradient part is missing:
        that part is prepared again from ``volume``."""
        need = volume_need(volume.shape, volume.dtype, quality=rec.quality, shading=rec.shading, split=not wait)
        with self._lock:
            old = self.records.get(rec.id)
            if old is not None and not old.incomplete:
                return old
            self.check_need(need)
            if old is not None and old.status == "ready":  # its gradient part again
                target, kind = old, "shading"
                old.shading_error, old.shading_progress, old._st0, old._sdone = None, 0.0, 0.0, 0.0
            else:
                pending = sum(1 for r in self.records.values() if r.status == "preparing")
                if pending >= self.settings.max_pending:
                    raise Busy(f"{pending} volumes are already being prepared; try again shortly")
                target, kind = rec, ("plain" if rec.shading and not wait else "full")
                rec.estimate = need.public()
                rec._position = lambda r=rec: self._position(r)
                self.records[rec.id] = rec
        if kind != "shading":
            try:  # on disk at once: a crash before it is ready leaves a record saying so
                with self._files:
                    if not rec._deleted:
                        self._persist(rec, durable=False)
            except OSError as exc:
                with self._lock:
                    self.records.pop(rec.id, None)
                raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
        parked = None
        if not wait:
            try:
                parked = self._park(volume, target.id)
            except OSError as exc:
                if kind == "shading":
                    target.shading_error = f"cannot park the volume in the data directory ({exc.strerror or exc})"
                else:
                    with self._lock:
                        self.records.pop(rec.id, None)
                    with self._files:
                        self._remove_files(rec.id)
                raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
        job = _Job(target, kind, parked if parked is not None else volume, need, parked)
        fut = self._enqueue(job)
        if wait:
            fut.result()
        return target

    def _park(self, volume, vid: str) -> Path:
        """The volume as ``tmp/park-<id>-<random>.npy`` (removed when its last part is prepared,
        or failed; the whole of ``tmp/`` is cleaned at start)."""
        path = self.tmp_dir / f"park-{vid}-{uuid.uuid4().hex[:8]}.npy"
        try:
            np.save(path, np.ascontiguousarray(np.asarray(volume)))
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        return path

    def _enqueue(self, job: _Job):
        with self._lock:
            self._waiting.append(job)
            self._disk[job] = job.need.disk_bytes
        return self._pool.submit(self._run, job)

    def _run(self, job: _Job) -> None:
        """One job of the queue: wait for its memory, prepare, hand the parked volume on to the
        next part or remove it."""
        rec = job.rec
        token = None
        handed_on = False
        try:
            if rec._deleted or (job.kind == "shading" and rec.status != "ready"):
                return
            part = job.need.parts["plain" if job.kind == "plain" else "full"]
            token = self.memory.reserve(
                part["peak_bytes"], f"preparing {rec.id} ({job.kind})", cancelled=lambda: rec._deleted or self._closed
            )
            with self._lock:
                if job in self._waiting:
                    self._waiting.remove(job)
            if token is None or rec._deleted or (job.kind == "shading" and rec.status != "ready"):
                return
            if job.kind == "shading":
                self._prepare_shading(job)
            else:
                handed_on = self._prepare(job)
        finally:
            self.memory.release(token)
            with self._lock:
                if job in self._waiting:
                    self._waiting.remove(job)
                self._disk.pop(job, None)
            if job.parked is not None and not handed_on:
                job.parked.unlink(missing_ok=True)
            release_memory()

    def _source(self, job: _Job):
        return np.load(job.parked, mmap_mode="r") if job.parked is not None else job.source

    def _prepare(self, job: _Job) -> bool:
        """The first (or only) part; True when a gradient part was queued after it."""
        rec = job.rec
        shading = bool(rec.shading) if job.kind == "full" else False
        stage = self.tmp_dir / f"{rec.id}.fvr"
        follows = False
        try:
            volume = self._source(job)
            passes = 2 if shading else 1
            rec._estimate = max(0.05, self._rate * volume.size * passes)
            rec._t0 = time.monotonic()
            rec.stage = "transform"
            rec.progress = 0.1

            def progress(frac, name):
                rec._done, rec.stage = frac, name

            spec = _prepare_record(rec, volume, shading=shading, out=stage, progress=progress)
            dt = time.monotonic() - rec._t0
            Store._rate = 0.5 * Store._rate + 0.5 * dt / (volume.size * passes)
            del spec, volume
            if rec._deleted:
                return False
            rec.stage, rec.progress = "saving", 0.9

            def ready(spec):
                rec.nbytes = int(spec.nbytes)
                rec.prepared = prepared_choices(spec)
                rec.prepare_seconds = round(dt, 3)
                rec.parts = {"plain": True, "shading": shading}
                if rec.shading:
                    rec.shading_progress = 1.0 if shading else 0.0
                    rec.shading_seconds = round(dt, 3) if shading else None
                rec.status, rec.stage, rec.progress, rec.error = "ready", "ready", 1.0, None

            follows = rec.shading and not shading
            if follows:  # queued before the record says ready, so that it shows its place at once
                self._enqueue(_Job(rec, "shading", job.source, job.need, job.parked))
            installed = self._install(rec, stage, ready)
            if installed:
                log.info(
                    "prepared %s %s in %.2f s%s",
                    rec.id,
                    rec.shape,
                    dt,
                    " (plain; the gradient part follows)" if follows else "",
                )
            return follows  # the next part owns the parked volume (and skips a volume gone)
        except BaseException as exc:
            msg = self._failure(rec, exc)
            if msg is None:
                raise
            self._mark_failed(rec, msg)
            return follows
        finally:
            stage.unlink(missing_ok=True)

    def _prepare_shading(self, job: _Job) -> None:
        """The gradient part after the plain one: the full spectrum replaces the plain file."""
        rec = job.rec
        stage = self.tmp_dir / f"{rec.id}.fvr"
        try:
            volume = self._source(job)
            rec._sestimate = max(0.05, self._rate * volume.size * 2)
            rec._st0 = time.monotonic()

            def progress(frac, name):
                rec._sdone = frac

            spec = _prepare_record(rec, volume, shading=True, out=stage, progress=progress)
            dt = time.monotonic() - rec._st0
            Store._rate = 0.5 * Store._rate + 0.5 * dt / (volume.size * 2)
            del spec, volume
            if rec._deleted or rec.status != "ready":
                return

            def swapped(spec):
                rec.nbytes = int(spec.nbytes)
                rec.prepared = prepared_choices(spec)
                rec.parts = {"plain": True, "shading": True}
                rec.shading_progress, rec.shading_seconds, rec.shading_error = 1.0, round(dt, 3), None

            if self._install(rec, stage, swapped):
                log.info("prepared the gradient part of %s in %.2f s", rec.id, dt)
        except BaseException as exc:
            msg = self._failure(rec, exc)
            if msg is None:
                raise
            log.warning("the gradient part of %s failed: %s", rec.id, msg)
            with self._files:
                if not rec._deleted and rec.status == "ready":
                    rec.shading_error, rec.shading_progress = msg, None
                    try:
                        self._persist(rec)
                    except OSError:
                        pass
        finally:
            stage.unlink(missing_ok=True)

    def _install(self, rec: Record, stage: Path, update) -> bool:
        """Name the staged spectrum file for ``rec``, rename it to ``<id>.fvr`` (atomically
        replacing a plain part), read it back verified, then ``update(spec)`` the record, persist
        it and serve the new spectrum (the volume's cached frames are dropped).  False when the
        volume was deleted meanwhile.  Loads of the spectrum wait for this (the volume's load
        lock), so none can put the replaced file back into the LRU."""
        name_spectrum_file(stage, rec.id)
        final = self.dir / f"{rec.id}.fvr"
        with self._lock:
            lock = self._load_locks.setdefault(rec.id, threading.Lock())
        with lock:
            with self._files:
                if rec._deleted:
                    return False
                os.replace(stage, final)
                fsync_dir(self.dir)
            # serve what is on disk, checked: the same bytes before and after a restart, and
            # page cache rather than anonymous memory
            spec = fvr.Spectrum.load(final, mmap=True, verify=True)
            _check_identity(spec, rec)
            with self._files:
                if rec._deleted:
                    self._remove_files(rec.id)
                    return False
                # served before the record says so: a view that sees the new parts finds the
                # new spectrum (views of the LRU's spectrum take no lock)
                self.spectra.put(rec.id, spec, spec.nbytes)
                self._drop_frames(rec.id)
                update(spec)
                self._persist(rec)
        return True

    @staticmethod
    def _failure(rec: Record, exc: BaseException) -> str | None:
        """The message a failed preparation leaves in its record (None: not ours to catch)."""
        if isinstance(exc, MemoryError):
            return (
                f"out of memory while preparing the spectrum ({exc})"
                if str(exc)
                else "out of memory while preparing the spectrum"
            )
        if isinstance(exc, fvr.SpectrumFileError):
            return f"the spectrum did not read back intact ({exc})"
        if isinstance(exc, OSError):
            return f"cannot write the spectrum to the data directory ({exc.strerror or exc})"
        if isinstance(exc, (ValueError, TypeError)):
            return str(exc)
        if isinstance(exc, Exception):  # never let a worker die silently
            log.error("preparation of %s failed", rec.id, exc_info=exc)
            return f"internal error while preparing ({type(exc).__name__})"
        return None

    def _fail(self, rec: Record, msg: str) -> None:
        self._mark_failed(rec, msg)

    def _remove_files(self, vid: str) -> None:
        for suffix in (".json", ".fvr"):
            try:
                (self.dir / f"{vid}{suffix}").unlink()
            except FileNotFoundError:
                pass

    # ------------------------------------------------------------------ spectra
    def spectrum(self, vid: str, *, lit: bool = False) -> tuple[Record, fvr.Spectrum]:
        """The record and the spectrum to render ``vid`` from.

        ``lit``: the view needs the gradient (lights); a volume with shading whose gradient
        part is still being prepared answers :class:`NotReady` (409) with its progress (or
        :class:`Failed`, 409, when that part failed), while its plain views render."""
        rec = self.require(vid)
        if rec.status == "preparing":
            pos = self._position(rec)
            raise NotReady(
                f"volume {vid} is still preparing (progress {rec.public()['progress']:.2f}"
                + (f"; number {pos} in the queue" if pos else "")
                + ")"
            )
        if rec.status == "failed":
            raise Failed(f"volume {vid} failed to prepare: {rec.error}")
        if lit and rec.shading and not rec.parts.get("shading", True):
            if rec.shading_error is not None:
                raise Failed(
                    f"lit views need the shading spectrum of volume {vid}, which is missing: {rec.shading_error}"
                )
            pct = round(100 * rec.public()["shading_progress"])
            raise NotReady(
                f"the shading spectrum is still being prepared ({pct} %): lit views (lights) of "
                f"volume {vid} answer once it is ready; views without lights render now"
            )
        spec = self.spectra.get(vid)
        if spec is not None:
            return rec, spec
        with self._lock:
            lock = self._load_locks.setdefault(vid, threading.Lock())
        with lock:
            spec = self.spectra.get(vid)
            if spec is None:
                try:
                    spec = fvr.Spectrum.load(self.dir / f"{vid}.fvr", mmap=True, verify=True)
                    _check_identity(spec, rec)
                except (fvr.SpectrumFileError, OSError, ValueError, KeyError) as exc:
                    self._mark_failed(rec, f"the stored spectrum is unreadable ({exc}); upload the volume again")
                    raise Failed(rec.error) from None
                self.spectra.put(vid, spec, spec.nbytes)
        return rec, spec

    def status(self) -> dict:
        """The memory budget's holders and the queue, for ``/api/health``."""
        with self._lock:
            queue = [{"id": j.rec.id, "part": j.kind} for j in self._waiting]
            disk = sum(self._disk.values())
        return {"memory": self.memory.snapshot(), "queue": queue, "disk_promised_bytes": disk}

    def close(self) -> None:
        self._closed = True  # a job waiting for memory gives up
        self._pool.shutdown(wait=False, cancel_futures=True)
        unlock_data_dir(self._dir_lock)
        self._dir_lock = None
