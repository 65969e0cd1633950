"""The one place where Numba is configured.

* ``cache=True`` everywhere, with the cache directory redirected to a writable place when the
  package itself is installed read-only (``NUMBA_CACHE_DIR`` wins when the user sets it).
* The threading layer: Numba's ``workqueue`` layer aborts the process when two threads enter
  ``parallel=True`` code at once.  We ask for ``omp`` then ``tbb`` (both thread-safe) and, since
  a machine may have neither, every public entry point that runs a parallel kernel holds
  :data:`KERNEL_LOCK` when the resolved layer is not known to be thread-safe.
* ``fastmath`` is off: the kernels are accuracy-checked at -60 dB and we want IEEE behaviour
  (only :data:`JIT_SUMS`, for float64 sums, allows reassociation).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from pathlib import Path


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return True
    except OSError:
        return False


def _choose_cache_dir() -> str:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    for cand in (
        Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "fvr_numba" / "numba",
        Path(tempfile.gettempdir()) / f"fvr_numba-numba-{os.getuid() if hasattr(os, 'getuid') else 0}",
    ):
        if _writable(cand):
            return str(cand)
    return str(Path(tempfile.mkdtemp(prefix="fvr_numba-numba-")))


CACHE_DIR = _choose_cache_dir()
os.environ.setdefault("NUMBA_CACHE_DIR", CACHE_DIR)
# Prefer thread-safe layers; Numba falls back down this list.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")

import numba  # noqa: E402  (must come after the environment above)
from numba import config as _nconfig  # noqa: E402

if "numba" in sys.modules and getattr(_nconfig, "CACHE_DIR", "") in ("", None):
    _nconfig.CACHE_DIR = CACHE_DIR

#: Options shared by every serial kernel.
JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
#: Options shared by every parallel kernel.
PJIT = dict(JIT, parallel=True)
#: Serial helpers that only sum float64 values whose order does not matter (energies, weight
#: sums): reassociation lets LLVM vectorise the reduction (4x faster); nothing else is relaxed.
JIT_SUMS = dict(JIT, fastmath={"reassoc"})

njit = numba.njit
prange = numba.prange

_SAFE_LAYERS = {"omp", "tbb"}
#: Held around parallel kernels when the threading layer is not thread-safe (workqueue).
KERNEL_LOCK = threading.RLock()


def threading_layer() -> str:
    """The threading layer Numba resolved (after the first parallel call), or ``"unresolved"``."""
    try:
        return numba.threading_layer()
    except ValueError:
        return "unresolved"


@contextlib.contextmanager
def parallel_section():
    """Context for calling a ``parallel=True`` kernel from any thread.

    On a thread-safe layer this costs one attribute lookup; on ``workqueue`` (or before the layer
    is resolved, i.e. the very first call, which may race) it serialises callers.
    """
    layer = threading_layer()
    if layer in _SAFE_LAYERS:
        yield
        return
    with KERNEL_LOCK:
        yield
