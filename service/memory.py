"""Memory: the service's budget, what a volume needs, the limits derived from them, and the ledger.

* The **budget** (``FVR_MEMORY_MB``, :attr:`Settings.memory_mb`) is the memory the service's
  large allocations may hold at once: uploads being read (their arrays) and the running
  preparation's working memory.  By default it is :data:`MEMORY_FRACTION` (75 %) of the
  machine's memory (``MemTotal`` of ``/proc/meminfo``, else ``os.sysconf``, or the cgroup's
  limit where that is smaller): the rest is for the interpreter and libraries (~0.3 GB), renders,
  the frame cache and the system.  Spectra are memory-mapped files (page cache, not the
  budget's).
* A volume's **need** (:func:`volume_need`) comes from the model of
  :func:`fvr_numba.preparation.estimate` (``prepare(..., path=file)``, as the store runs it):
  the largest of reading it (:data:`READ_COPIES` times its array) and each part's predicted
  peak (the plain spectrum, then the one with the gradient), plus the disk it takes.
* The **voxel limit** by default (:func:`derived_max_voxels`) is the largest volume whose need,
  at the upload's defaults (``quality=balanced``, ``shading=true``) and float32 voxels, fits
  the budget; ``FVR_MAX_VOXELS`` overrides it.  The **upload limit** by default
  (:func:`derived_max_upload_mb`) is at least 2 GiB, and 2 bytes per voxel of the voxel limit
  (an int16 CT) where that is more; ``FVR_MAX_UPLOAD_MB`` overrides it.
* The **ledger** (:class:`MemoryLedger`) admits each read and each preparation against the
  budget: a need over the whole budget is refused (507) before anything is allocated, one over
  what is left waits for its turn.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The default budget's share of the machine's memory.
MEMORY_FRACTION = 0.75
#: Reading a volume holds its array and, for a moment, one copy (decompression, byte order,
#: reorientation, C order).
READ_COPIES = 2
#: The upload settings and voxel type the derived voxel limit is computed for.
REFERENCE = {"quality": "balanced", "shading": True, "dtype": "float32"}
#: The smallest upload limit by default (MiB), and the bytes per voxel of the voxel limit it grows to.
MIN_UPLOAD_MB = 2048
UPLOAD_BYTES_PER_VOXEL = 2


def _cgroup_limit() -> int | None:
    """The memory limit of this process's cgroup (v2 ``memory.max`` or v1), None without one."""
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(p).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:
            return int(text)
    return None


def machine_memory_bytes() -> int:
    """The machine's memory: ``MemTotal`` (``/proc/meminfo``), else pages x page size
    (``os.sysconf``), capped by the cgroup's limit; 4 GiB when none of them can be read."""
    total = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                total = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    if total is None:
        try:
            total = int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
        except (ValueError, OSError, AttributeError):
            total = 4 << 30
    limit = _cgroup_limit()
    return min(total, limit) if limit else total


def default_memory_mb() -> float:
    """:data:`MEMORY_FRACTION` of :func:`machine_memory_bytes`, in MiB."""
    return round(MEMORY_FRACTION * machine_memory_bytes() / 2**20, 1)


def gb(n: float) -> str:
    """Bytes as a short text: ``3.1 GB`` (powers of 10^9; MB below 1 GB)."""
    n = float(n)
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


@dataclass
class Need:
    """What preparing one volume takes (the model's prediction), per part and in all."""

    shape: tuple
    dtype: str
    quality: str
    shading: bool
    split: bool
    read_bytes: int
    parts: dict = field(default_factory=dict)  # "plain" / "full": estimate(...) of that prepare

    @property
    def memory_bytes(self) -> int:
        """The most held at any moment: reading the volume, or the largest part's peak."""
        return max([self.read_bytes] + [e["peak_bytes"] for e in self.parts.values()])

    @property
    def disk_bytes(self) -> int:
        """The parked volume, every spectrum file at once (the plain one is replaced only after
        the full one is written) and the largest part's intermediates on disk."""
        files = sum(e["file_bytes"] for e in self.parts.values())
        temp = max((e["temp_bytes"] if e["temp_on_disk"] else 0) for e in self.parts.values())
        return self.volume_bytes + files + temp

    @property
    def volume_bytes(self) -> int:
        return int(math.prod(self.shape)) * np.dtype(self.dtype).itemsize

    @property
    def seconds(self) -> float:
        return float(sum(e["seconds"] for e in self.parts.values()))

    def describe(self) -> str:
        """``1000x512x512 int16`` (z, y, x as the record lists it)."""
        return "x".join(str(int(n)) for n in self.shape) + f" {self.dtype}"

    def public(self) -> dict:
        """The prediction as the record shows it."""
        out = {
            "memory_bytes": int(self.memory_bytes),
            "disk_bytes": int(self.disk_bytes),
            "seconds": round(self.seconds, 2),
        }
        for name, e in self.parts.items():
            out[name] = {
                "peak_bytes": int(e["peak_bytes"]),
                "seconds": round(e["seconds"], 2),
                "spectrum_bytes": int(e["spectrum_bytes"]),
            }
        return out


def volume_need(shape, dtype, *, quality: str, shading: bool, split: bool = True, channels: int = 1) -> Need:
    """The need of a volume of ``shape`` (z, y, x) and ``dtype``, prepared as the store does.

    Parameters
    ----------
    shape : sequence of int
        (z, y, x).
    dtype : dtype-like
        The voxels' type (its size is what reading holds).
    quality : str
        The preset.
    shading : bool
        The gradient spectrum too.  With ``split`` the store prepares the plain spectrum first
        (``parts["plain"]``) and then the full one (``parts["full"]``); without, one prepare.
    split : bool
        See ``shading``.
    channels : int
        The channels prepared (:mod:`fvr_numba.channels`; 1: a plain volume).

    Returns
    -------
    Need
    """
    from fvr_numba.preparation import estimate

    dt = np.dtype(dtype)
    idt = dt if dt.kind in "biuf" else np.dtype("float32")
    shape = tuple(int(n) for n in shape)
    parts = {}
    if shading and split:
        parts["plain"] = estimate(shape, quality=quality, shading=False, path=True, input_dtype=idt)
    parts["full"] = estimate(
        shape, quality=quality, shading=bool(shading), path=True, input_dtype=idt, channels=int(channels)
    )
    read = READ_COPIES * int(math.prod(shape)) * idt.itemsize
    return Need(
        shape=shape,
        dtype=str(dt),
        quality=quality,
        shading=bool(shading),
        split=bool(split and shading),
        read_bytes=read,
        parts=parts,
    )


def _grid():
    k = 0
    while True:
        yield int(2 ** (15 + k / 8))
        k += 1


def derived_max_voxels(budget_bytes: float) -> int:
    """The largest voxel count whose need fits ``budget_bytes`` at the upload's defaults
    (:data:`REFERENCE`): the model's peak is not monotonic in the size (intermediates move from
    RAM to disk past a threshold), so this is the last size of a geometric grid (steps of
    2^(1/8)) up to which every size fits, for cubes and for volumes of half as many slices as
    rows and columns (a CT's 512 x 512 x 256) alike.  Volumes of other shapes are checked one by
    one (:meth:`~fvr_numba.service.store.Store.check_need`): a thin slab of large slices may need
    more than a cube of its voxel count."""
    last = 1 << 15
    for n in _grid():
        side = round(n ** (1 / 3))
        half = round((2 * n) ** (1 / 3))
        shapes = [(side, side, side), (max(2, half // 2), half, half)]
        ok = all(
            volume_need(s, REFERENCE["dtype"], quality=REFERENCE["quality"], shading=REFERENCE["shading"]).memory_bytes
            <= budget_bytes
            for s in shapes
        )
        if not ok or n > 1 << 40:
            return int(last)
        last = n


def derived_max_upload_mb(max_voxels: int) -> float:
    """:data:`MIN_UPLOAD_MB`, or :data:`UPLOAD_BYTES_PER_VOXEL` bytes per voxel of ``max_voxels``
    (rounded up to GiB) where that is more."""
    mb = UPLOAD_BYTES_PER_VOXEL * max_voxels / 2**20
    return float(max(MIN_UPLOAD_MB, 1024 * math.ceil(mb / 1024)))


try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    _malloc_trim = _libc.malloc_trim
    _malloc_trim.argtypes = [ctypes.c_size_t]
except (OSError, AttributeError):  # not glibc
    _malloc_trim = None


def release_memory() -> None:
    """Hand freed heap pages back to the OS: glibc keeps freed buffers for reuse (a preparation's,
    or a burst of renders' across its thread arenas) and the process's RSS stays at its peak."""
    if _malloc_trim is not None:
        try:
            _malloc_trim(0)
        except Exception:  # pragma: no cover
            pass


#: Bytes released from the ledger between two heap trims (:class:`MemoryLedger`): measured by
#: bench.attack, 48 clients fetching 16 MB answers left the server's RSS at 1.3 GB while the
#: ledger held at most 0.25 GB (glibc's retained arenas); a trim costs 0.1-0.6 ms.  Fixing
#: glibc's mmap threshold at 1 MiB instead measured 20-50 % more CPU per render (page faults).
TRIM_EVERY_BYTES = 64 << 20


class MemoryLedger:
    """Reservations of the budget: who holds how much.  :meth:`reserve` waits until the bytes
    fit beside the others' (never more than the whole budget: the caller refuses those first).
    Every ``trim_every`` bytes released, ``trim`` (:func:`release_memory`) hands the freed heap
    back to the OS, so that what the budget let go of leaves the RSS too.

    ``fixed`` holds part of the budget for good (name → bytes: the frame cache's answers):
    :attr:`total` is what is left for reservations, :attr:`budget` the whole."""

    def __init__(
        self,
        total_bytes: int,
        *,
        fixed: dict[str, int] | None = None,
        trim_every: int = TRIM_EVERY_BYTES,
        trim=release_memory,
    ):
        self.budget = int(total_bytes)
        self.fixed = {what: int(n) for what, n in (fixed or {}).items()}
        self.total = max(0, self.budget - sum(self.fixed.values()))
        self.used = 0
        self._held: dict[int, tuple[str, int]] = {}
        self._next = 0
        self._cond = threading.Condition()
        self._trim_every, self._trim, self._released = int(trim_every), trim, 0

    def reserve(self, nbytes: int, what: str, *, timeout: float | None = None, cancelled=None) -> int | None:
        """A reservation's token once ``nbytes`` fit (at once when nothing else is held), or None
        on ``timeout`` seconds or when ``cancelled()`` turns true (checked every 0.2 s)."""
        nbytes = int(min(max(0, nbytes), self.total))
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self.used and self.used + nbytes > self.total:
                if cancelled is not None and cancelled():
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(0.2 if left is None else min(0.2, left))
            self._next += 1
            self._held[self._next] = (what, nbytes)
            self.used += nbytes
            return self._next

    def release(self, token: int | None) -> None:
        if token is None:
            return
        trim = False
        with self._cond:
            held = self._held.pop(token, None)
            if held is not None:
                self.used -= held[1]
                self._released += held[1]
                if self._released >= self._trim_every:
                    self._released, trim = 0, True
                self._cond.notify_all()
        if trim and self._trim is not None:
            self._trim()

    def snapshot(self) -> dict:
        with self._cond:
            return {
                "budget_bytes": self.budget,
                "fixed": [{"what": w, "bytes": n} for w, n in self.fixed.items()],
                "available_bytes": self.total,
                "used_bytes": self.used,
                "held": [{"what": w, "bytes": n} for w, n in self._held.values()],
            }


class Reservation:
    """One hold on a :class:`MemoryLedger`, released once (also as a context manager)."""

    def __init__(self, ledger: MemoryLedger | None, token: int | None, nbytes: int = 0):
        self.ledger, self.token, self.nbytes = ledger, token, nbytes

    def release(self) -> None:
        if self.ledger is not None:
            self.ledger.release(self.token)
        self.ledger = self.token = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
