"""Spectra mapped without a file descriptor.

``np.memmap`` (and Python's ``mmap`` module under 3.13) keeps a duplicate of the file's
descriptor for as long as the mapping lives, so every cached spectrum held one descriptor per
array: a cache of a few hundred spectra, or a few thousand idle connections, ran the process
out of descriptors.  The kernel needs none once a file is mapped (``mmap(2)``: closing the
descriptor does not unmap the region), so :func:`detach` maps the same bytes again with
``mmap(2)`` itself, closes the file at once, and unmaps when the last array viewing the
region is gone.  Where that is not available (no ``libc`` ``mmap``), arrays stay as they are
and :data:`HOLDS_DESCRIPTORS` says so (the cache's count limit is then derived from the
descriptor limit).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import mmap
import os
import resource

import numpy as np

try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    _mmap = _libc.mmap
    _mmap.restype = ctypes.c_void_p
    _mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int64]
    _munmap = _libc.munmap
    _munmap.restype = ctypes.c_int
    _munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
except (OSError, AttributeError):  # pragma: no cover - not a POSIX libc
    _mmap = _munmap = None

_MAP_FAILED = ctypes.c_void_p(-1).value
#: True where mapped spectra keep a descriptor each (no ``mmap(2)`` to map them without).
HOLDS_DESCRIPTORS = _mmap is None or ctypes.sizeof(ctypes.c_void_p) < 8


class _Region:
    """One read-only mapping of a file's bytes; unmapped when the last array over it is gone.

    Exposes the region through ``__array_interface__`` (so that ``np.asarray`` views it and
    keeps this object as its base)."""

    def __init__(self, addr: int, length: int, offset_in: int, nbytes: int):
        self._addr, self._length = addr, length
        self.__array_interface__ = {
            "data": (addr + offset_in, True),  # read-only
            "shape": (nbytes,),
            "typestr": "|u1",
            "version": 3,
        }

    def __del__(self):
        if self._addr:
            _munmap(self._addr, self._length)
            self._addr = 0


def map_file(path, offset: int, nbytes: int) -> np.ndarray:
    """``nbytes`` of the file ``path`` from ``offset``, mapped read-only; the file is closed
    before this returns (the mapping holds no descriptor).

    Parameters
    ----------
    path : str or Path
        The file.
    offset : int
        Where the bytes start (any offset: the mapping starts at the page below it).
    nbytes : int
        How many (at least 1).

    Returns
    -------
    numpy.ndarray
        uint8, read-only, ``nbytes`` long.

    Raises
    ------
    OSError
        The file cannot be opened or mapped (``errno`` says why: EMFILE, ENOMEM, ...).
    """
    if _mmap is None:  # pragma: no cover
        raise OSError("mmap(2) is not available")
    start = offset - offset % mmap.ALLOCATIONGRANULARITY
    length = nbytes + (offset - start)
    fd = os.open(path, os.O_RDONLY)
    try:
        addr = _mmap(None, length, mmap.PROT_READ, mmap.MAP_SHARED, fd, start)
        if addr is None or addr == _MAP_FAILED:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))
    finally:
        os.close(fd)
    return np.asarray(_Region(addr, length, offset - start, nbytes))


def detach(arr):
    """``arr`` (an ``np.memmap`` of a whole array in a file) mapped again without a descriptor:
    an ``np.memmap`` view of a :func:`map_file` region, of the same dtype and shape.  Anything
    else (an array in memory, or where :data:`HOLDS_DESCRIPTORS`) is returned as it is; once the
    caller drops ``arr`` its own mapping and descriptor go."""
    if HOLDS_DESCRIPTORS or not isinstance(arr, np.memmap) or not arr.filename or arr.nbytes == 0:
        return arr
    raw = map_file(arr.filename, int(arr.offset), int(arr.nbytes))
    return raw.view(arr.dtype).reshape(arr.shape).view(np.memmap)


def descriptor_limit() -> int:
    """The process's soft limit on open file descriptors (``RLIMIT_NOFILE``; 1024 when unknown)."""
    try:
        soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    except (OSError, ValueError):  # pragma: no cover
        return 1024
    return 1 << 20 if soft == resource.RLIM_INFINITY else int(soft)


def default_cache_count() -> int:
    """How many spectra the cache keeps mapped by default: 1024 when a mapping holds no
    descriptor (each costs one or two of the kernel's memory maps), else an eighth of the
    descriptor limit (each holds one descriptor per array)."""
    if not HOLDS_DESCRIPTORS:
        return 1024
    return max(4, descriptor_limit() // 8)


def open_descriptors() -> int | None:
    """How many file descriptors this process has open (``/proc/self/fd``), None where unknown."""
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return None
