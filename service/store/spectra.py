"""The spectra the store serves: a bounded LRU of memory-mapped spectrum files, their loading
(one at a time per volume, every checksum verified), and the swap of a freshly prepared file
into place.

The spectrum that is served is the verified file, memory-mapped: what a client sees before and
after a restart is the same bytes, and spectra evicted from the LRU cost no anonymous memory
when they come back.
"""

from __future__ import annotations

import errno
import os
import struct
import threading
from collections import OrderedDict
from copy import deepcopy
from pathlib import Path

import fvr_numba as fvr
from fvr_numba.spectrum import fsync_dir

from .exceptions import Unavailable
from .mapping import detach
from .records import Record


class Condemned(Exception):
    """A spectrum file that is not (or no longer) a good spectrum of its volume: missing, or
    failing a check of its content (structure, size, checksum, identity).  ``reason`` is a
    sentence without a path; ``missing`` says there is no file to set aside."""

    def __init__(self, reason: str, missing: bool = False):
        super().__init__(reason)
        self.reason, self.missing = reason, missing


def _chain(exc: BaseException):
    """``exc`` and the exceptions it was raised from or while handling."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def _reason(exc: BaseException) -> str:
    """A spectrum error's text without the file's name (``<id>.fvr: ...``) or a path."""
    text = str(exc)
    head, sep, tail = text.partition(".fvr: ")
    return tail if sep and len(head) <= 64 and "/" not in head else text


def classify(exc: BaseException, vid: str) -> Exception:
    """What an error opening ``vid``'s spectrum means: :class:`Unavailable` for a resource of the
    server (any OSError but a missing file -- EMFILE, ENFILE, ENOMEM, EAGAIN, EIO ... -- and
    MemoryError: nothing is known to be wrong with the file), else :class:`Condemned` (missing,
    or its content is wrong).  Spectrum errors raised while handling an OSError (a header that
    could not be read) are the OSError's."""
    for e in _chain(exc):
        if isinstance(e, FileNotFoundError):
            return Condemned("the spectrum file is missing", missing=True)
        if isinstance(e, (OSError, MemoryError)):
            if isinstance(e, MemoryError):
                what = "out of memory"
            else:
                what = e.strerror or (os.strerror(e.errno) if e.errno else type(e).__name__)
                what += f", {errno.errorcode[e.errno]}" if e.errno in errno.errorcode else ""
            return Unavailable(
                f"volume {vid} cannot be opened right now ({what}): the server is short of a resource and "
                "nothing is known to be wrong with the volume; try again in a few seconds"
            )
    return Condemned(_reason(exc))


class LRU:
    """A thread-safe LRU dict bounded by bytes and, optionally, by count (the most recent entry
    always stays, whatever its size)."""

    def __init__(self, max_bytes: int, max_items: int | None = None):
        self.max_bytes = int(max_bytes)
        self.max_items = None if max_items is None else max(1, int(max_items))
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
            while len(self._d) > 1 and (
                self.bytes > self.max_bytes or (self.max_items is not None and len(self._d) > self.max_items)
            ):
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


def check_identity(spec, rec) -> None:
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


class SpectrumCache:
    """The LRU of mapped spectra of one data directory, and the per-volume load locks: a volume's
    file is mapped (and verified) by one thread at a time, and not while it is being replaced."""

    def __init__(self, folder: Path, max_bytes: int, max_count: int | None = None):
        self.dir = Path(folder)
        self.lru = LRU(max_bytes, max_count)
        self._locks: dict[str, threading.Lock] = {}
        self._lock = threading.Lock()

    @property
    def bytes(self) -> int:
        return self.lru.bytes

    def __len__(self) -> int:
        return len(self.lru)

    def get(self, vid: str):
        return self.lru.get(vid)

    def put(self, vid: str, spec) -> None:
        self.lru.put(vid, spec, spec.nbytes)

    def pop(self, vid: str):
        return self.lru.pop(vid)

    def lock(self, vid: str) -> threading.Lock:
        """The load lock of ``vid``."""
        with self._lock:
            return self._locks.setdefault(vid, threading.Lock())

    def path(self, vid: str) -> Path:
        return self.dir / f"{vid}.fvr"

    def open(self, rec: Record):
        """``rec``'s spectrum file, mapped with every checksum verified and checked to be its own,
        holding no file descriptor (:func:`~.mapping.detach`).

        Raises
        ------
        Unavailable
            A resource fault (descriptors, memory, I/O): the file is left as it is.
        Condemned
            The file is missing, or its content is not a good spectrum of ``rec``.
        """
        try:
            spec = fvr.Spectrum.load(self.path(rec.id), mmap=True, verify=True)
            check_identity(spec, rec)
            spec.data = detach(spec.data)
            if spec.grad is not None:
                spec.grad = detach(spec.grad)
        except (OSError, MemoryError, ValueError, KeyError, TypeError, struct.error) as exc:
            raise classify(exc, rec.id) from None
        return spec

    def install(self, store, rec: Record, live, stage: Path, changes: dict) -> bool:
        """Rename the staged spectrum file of ``rec`` (which names its volume) to ``<id>.fvr`` (atomically
        replacing a plain part), read it back verified, serve it (the volume's cached frames are
        dropped) and commit ``changes`` to the record (written, then applied).  False when the
        volume was deleted meanwhile.  Loads of the spectrum wait for this (the volume's load
        lock), so none can put the replaced file back into the LRU.

        A resource fault reading it back (:class:`Unavailable`) leaves it to be mapped (and
        verified) by the first view; a file that does not read back intact raises
        :class:`Condemned`; a record that cannot be written raises OSError (the record keeps
        its old state, the file stays)."""
        final = self.path(rec.id)
        with self.lock(rec.id):
            with store.files_lock:
                if live.deleted:
                    return False
                os.replace(stage, final)
                fsync_dir(self.dir)
            # serve what is on disk, checked: the same bytes before and after a restart, and
            # page cache rather than anonymous memory
            try:
                spec = self.open(rec)
            except Unavailable:
                spec = None  # the first view maps and verifies it
            with store.files_lock:
                if live.deleted:
                    store.remove_files(rec.id)
                    return False
                # served before the record says so: a view that sees the new parts finds the
                # new spectrum (views of the LRU's spectrum take no lock)
                self.pop(rec.id)
                if spec is not None:
                    self.put(rec.id, spec)
                store.drop_frames(rec.id)
                store.commit(rec, **changes)
        return True
