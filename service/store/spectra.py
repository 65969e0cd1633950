"""The spectra the store serves: a bounded LRU of memory-mapped spectrum files, their loading
(one at a time per volume, every checksum verified), and the swap of a freshly prepared file
into place.

The spectrum that is served is the verified file, memory-mapped: what a client sees before and
after a restart is the same bytes, and spectra evicted from the LRU cost no anonymous memory
when they come back.
"""

from __future__ import annotations

import json
import os
import struct
import threading
from collections import OrderedDict
from copy import deepcopy
from pathlib import Path

import fvr_numba as fvr
from fvr_numba.spectrum import MAGIC, fsync_dir

from .records import Record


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


class SpectrumCache:
    """The LRU of mapped spectra of one data directory, and the per-volume load locks: a volume's
    file is mapped (and verified) by one thread at a time, and not while it is being replaced."""

    def __init__(self, folder: Path, max_bytes: int):
        self.dir = Path(folder)
        self.lru = LRU(max_bytes)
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
        """``rec``'s spectrum file, mapped with every checksum verified and checked to be its own."""
        spec = fvr.Spectrum.load(self.path(rec.id), mmap=True, verify=True)
        check_identity(spec, rec)
        return spec

    def install(self, store, rec: Record, live, stage: Path, update) -> bool:
        """Name the staged spectrum file for ``rec``, rename it to ``<id>.fvr`` (atomically
        replacing a plain part), read it back verified, then ``update(spec)`` the record, persist
        it and serve the new spectrum (the volume's cached frames are dropped).  False when the
        volume was deleted meanwhile.  Loads of the spectrum wait for this (the volume's load
        lock), so none can put the replaced file back into the LRU."""
        name_spectrum_file(stage, rec.id)
        final = self.path(rec.id)
        with self.lock(rec.id):
            with store.files_lock:
                if live.deleted:
                    return False
                os.replace(stage, final)
                fsync_dir(self.dir)
            # serve what is on disk, checked: the same bytes before and after a restart, and
            # page cache rather than anonymous memory
            spec = self.open(rec)
            with store.files_lock:
                if live.deleted:
                    store.remove_files(rec.id)
                    return False
                # served before the record says so: a view that sees the new parts finds the
                # new spectrum (views of the LRU's spectrum take no lock)
                self.put(rec.id, spec)
                store.drop_frames(rec.id)
                update(spec)
                store.persist(rec)
        return True
