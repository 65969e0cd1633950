"""The volume store: records, background preparation, a memory-bounded LRU of spectra, and
their persistence in ``FVR_DATA_DIR`` (``<id>.fvr`` spectrum + ``<id>.json`` record).

Only content hashes are ever used as file names.  Crash safety:

* a record (``<id>.json``, status ``preparing``) is written when an upload is accepted, and
  rewritten as ``ready`` only after its spectrum file has been written (temporary name, fsync,
  rename) and read back with every checksum verified;
* the spectrum that is served is that verified file, memory-mapped: what a client sees before
  and after a restart is the same bytes, and spectra evicted from the LRU cost no anonymous
  memory when they come back;
* on start, :meth:`Store.load_persisted` deletes leftover temporary files, reports a volume
  whose preparation was interrupted as ``failed`` (or ``ready`` when its spectrum file had
  been completed and verifies), and checks every stored spectrum's header and size, so a
  truncated or foreign file is reported instead of served (bit flips inside the arrays are
  caught by the checksums when the spectrum is first mapped).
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
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import fvr_numba as fvr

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
    prepare_seconds: float | None = None
    reoriented: str = ""  # what the reader did to put the file's axes onto LPS (io._canonical)
    frame: str | None = None  # "LPS" when the reader established the patient frame (meta["frame"])
    units: str | None = None  # "hu": CT numbers, prepared as max(HU + 1000, 0) for DRRs (fvr_numba.drr)
    bone: list | None = None  # [threshold_hu, scale]: the bone map of units "hu"
    # not serialised
    _t0: float = 0.0
    _estimate: float = 1.0
    _deleted: bool = False
    _done: float = 0.0  # prepare's own progress fraction (its progress callback)

    def public(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        if self.status == "preparing" and self.stage in PREPARE_STAGES:
            # reading 0.1; prepare 0.1 -> 0.9 (its own progress, smoothed by the expected time
            # between its stages); saving 0.9
            frac = 1.0 - math.exp(-max(0.0, time.monotonic() - self._t0) / max(self._estimate, 1e-3))
            d["progress"] = round(0.1 + 0.8 * max(self._done, min(frac, 0.95)), 3)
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
        raise DataDirInUse(f"data directory {path} is in use by another fvr-numba server (pid {holder}); "
                           "stop it or choose another FVR_DATA_DIR / --data-dir") from None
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
    """The data directory cannot be written to (full, or not writable)."""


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


#: Temporary names of :func:`_atomic_write` and :meth:`fvr_numba.Spectrum.save` (``.NAME.tmp-…``).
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


def _check_identity(spec, rec) -> None:
    """The spectrum file belongs to ``rec``: the id it names (files from before that field have
    none), its shape and shading; raises :class:`fvr_numba.SpectrumFileError`."""
    named = (spec.info or {}).get("volume_id")
    if named is not None and named != rec.id:
        raise fvr.SpectrumFileError(f"{rec.id}.fvr holds the spectrum of another volume ({named})")
    if list(spec.shape) != list(rec.shape) or spec.shading != bool(rec.shading):
        raise fvr.SpectrumFileError(
            f"{rec.id}.fvr holds shape {list(spec.shape)} shading={spec.shading}, the record says "
            f"{list(rec.shape)} shading={bool(rec.shading)}")


INTERRUPTED = "preparation was interrupted (the server stopped); upload the volume again"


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
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fvr-prepare")
        self._load_locks: dict[str, threading.Lock] = {}
        self._files = threading.Lock()  # orders record/spectrum file changes (persist vs delete)
        self.demo_id: str | None = None
        self.startup_report: dict = {}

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
                fields = Record.__dataclass_fields__
                rec = Record(**{k: v for k, v in d.items() if k in fields and not k.startswith("_")})
                if rec.id != vid:
                    raise ValueError(f"record names id {rec.id!r}")
                rec.public()  # types sane enough to be listed
            except (OSError, ValueError, TypeError, AttributeError, KeyError) as exc:
                log.warning("skipping unreadable record %s: %s", meta.name, exc)
                report["skipped"] += 1
                continue
            if rec.status not in ("ready", "failed"):
                # interrupted: ready after all if its spectrum file was completed and verifies
                problem = self._check_spectrum_file(rec, verify=True)
                if problem is None:
                    rec.status, rec.stage, rec.progress, rec.error = "ready", "ready", 1.0, None
                    rec.nbytes = rec.nbytes or self._spectrum_nbytes(rec.id)
                    self._persist(rec)
                    report["recovered"] += 1
                else:
                    self._mark_failed(rec, INTERRUPTED)
            elif rec.status == "ready":
                problem = self._check_spectrum_file(rec, verify=False)
                if problem is not None:
                    self._mark_failed(rec, f"the stored spectrum is unreadable ({problem}); upload the volume again")
            with self._lock:
                self.records[vid] = rec
            report["ready" if rec.status == "ready" else "failed"] += 1
        self.startup_report = report
        if report["failed"] or report["removed_tmp"] or report["skipped"] or report["removed_orphans"]:
            log.warning("data directory %s: %s", self.dir, report)
        return report["ready"]

    def _check_spectrum_file(self, rec: Record, verify: bool) -> str | None:
        """None when ``<id>.fvr`` is a complete spectrum of ``rec``'s shape, else the problem."""
        path = self.dir / f"{rec.id}.fvr"
        if not path.exists():
            return "the spectrum file is missing"
        try:
            spec = fvr.Spectrum.load(path, mmap=True, verify=verify)
        except (fvr.SpectrumFileError, OSError, ValueError, KeyError, TypeError) as exc:
            return str(exc)
        try:
            _check_identity(spec, rec)
        except fvr.SpectrumFileError as exc:
            return str(exc)
        return None

    def _spectrum_nbytes(self, vid: str) -> int:
        try:
            return int(fvr.Spectrum.load(self.dir / f"{vid}.fvr", mmap=True, verify=False).nbytes)
        except (fvr.SpectrumFileError, OSError, ValueError):
            return 0

    def _mark_failed(self, rec: Record, msg: str) -> None:
        """``rec`` failed: the reason is kept (and persisted, so it is still reported after a
        restart), its spectrum file is removed and nothing of it is served."""
        rec.status, rec.stage, rec.error = "failed", "failed", msg
        self.spectra.pop(rec.id)
        self.frames.drop_where(lambda k: k[0] == rec.id)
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
        d = {k: v for k, v in asdict(rec).items() if not k.startswith("_")}
        _atomic_write(self.dir / f"{rec.id}.json", json.dumps(d, indent=1).encode(), durable=durable)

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
        self.frames.drop_where(lambda k: k[0] == vid)
        with self._files:
            self._remove_files(vid)
        if vid == self.demo_id:
            self.demo_id = None

    # ------------------------------------------------------------------ preparation
    def submit(self, rec: Record, volume: np.ndarray, *, wait: bool = False) -> Record:
        """Register ``rec`` and prepare ``volume`` in the background (one at a time)."""
        with self._lock:
            old = self.records.get(rec.id)
            if old is not None and old.status != "failed":
                return old
            pending = sum(1 for r in self.records.values() if r.status == "preparing")
            if pending >= self.settings.max_pending:
                raise Busy(f"{pending} volumes are already being prepared; try again shortly")
            self.records[rec.id] = rec
        try:  # on disk at once: a crash before it is ready leaves a record saying so
            with self._files:
                if not rec._deleted:
                    self._persist(rec, durable=False)
        except OSError as exc:
            with self._lock:
                self.records.pop(rec.id, None)
            raise DiskFull(f"cannot write to the data directory ({exc.strerror or exc})") from None
        fut = self._pool.submit(self._prepare, rec, volume)
        if wait:
            fut.result()
        return rec

    def _prepare(self, rec: Record, volume: np.ndarray) -> None:
        try:
            passes = 2 if rec.shading else 1
            rec._estimate = max(0.05, self._rate * volume.size * passes)
            rec._t0 = time.monotonic()
            rec.stage = "transform"
            rec.progress = 0.1
            def progress(frac, stage):
                rec._done, rec.stage = frac, stage

            spec = fvr.prepare(volume, quality=rec.quality, shading=rec.shading, spacing=tuple(rec.spacing),
                               progress=progress, units=rec.units, bone=rec.bone)
            dt = time.monotonic() - rec._t0
            Store._rate = 0.5 * Store._rate + 0.5 * dt / (volume.size * passes)
            del volume
            if rec._deleted:
                return
            rec.stage, rec.progress = "saving", 0.9
            path = self.dir / f"{rec.id}.fvr"
            spec.info = dict(spec.info or {}, volume_id=rec.id)  # the file names its volume
            spec.save(path)
            nbytes = int(spec.nbytes)
            del spec
            # serve what is on disk, checked: the same bytes before and after a restart, and
            # page cache rather than anonymous memory
            spec = fvr.Spectrum.load(path, mmap=True, verify=True)
            _check_identity(spec, rec)
            rec.nbytes = nbytes
            rec.prepare_seconds = round(dt, 3)
            with self._files:
                if rec._deleted:
                    self._remove_files(rec.id)
                    return
                rec.status, rec.stage, rec.progress, rec.error = "ready", "ready", 1.0, None
                self._persist(rec)
            self.spectra.put(rec.id, spec, spec.nbytes)
            log.info("prepared %s %s in %.2f s", rec.id, rec.shape, dt)
        except MemoryError:
            self._fail(rec, "out of memory while preparing the spectrum")
        except fvr.SpectrumFileError as exc:
            self._fail(rec, f"the spectrum did not read back intact ({exc})")
        except OSError as exc:
            self._fail(rec, f"cannot write the spectrum to the data directory ({exc.strerror or exc})")
        except (ValueError, TypeError) as exc:
            self._fail(rec, str(exc))
        except Exception as exc:  # never let a worker die silently
            log.exception("preparation of %s failed", rec.id)
            self._fail(rec, f"internal error while preparing ({type(exc).__name__})")
        finally:
            release_memory()

    def _fail(self, rec: Record, msg: str) -> None:
        self._mark_failed(rec, msg)

    def _remove_files(self, vid: str) -> None:
        for suffix in (".json", ".fvr"):
            try:
                (self.dir / f"{vid}{suffix}").unlink()
            except FileNotFoundError:
                pass

    # ------------------------------------------------------------------ spectra
    def spectrum(self, vid: str) -> tuple[Record, fvr.Spectrum]:
        rec = self.require(vid)
        if rec.status == "preparing":
            raise NotReady(f"volume {vid} is still preparing (progress {rec.public()['progress']:.2f})")
        if rec.status == "failed":
            raise Failed(f"volume {vid} failed to prepare: {rec.error}")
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

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        unlock_data_dir(self._dir_lock)
        self._dir_lock = None
