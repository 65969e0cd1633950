"""The one place where Numba is configured.

* ``cache=True`` everywhere, in one cache folder shared by every entry point (``make``, ``fvr``,
  plain Python, the service, the tests' subprocesses), :data:`CACHE_DIR`, chosen by this rule:

  1. ``NUMBA_CACHE_DIR`` when set;
  2. else, when Python runs in a virtual environment (``sys.prefix != sys.base_prefix``, e.g. the
     project's ``.venv`` that ``make`` creates), ``<sys.prefix>/numba-cache`` if writable;
  3. else the user cache, ``$XDG_CACHE_HOME/fvr_numba/numba`` (``~/.cache/fvr_numba/numba``);
  4. else a folder in the temporary directory.

* Parallelism without Numba's parfors: each parallel kernel is a serial ``@njit`` function over a
  range of its outer loop, ``kernel(lo, hi, *args)``, and :func:`parallel_for` runs the parts on
  threads (the kernels release the GIL).  A ``parallel=True`` kernel costs 3 to 4 times as much
  to compile as the same loop serial (``python -m bench.startup``), for the same machine code in
  the loop, so the first image no longer waits for parfors.
* The threading layer: Numba's ``workqueue`` layer aborts the process when two threads enter
  ``parallel=True`` code at once.  We ask for ``omp`` then ``tbb`` (both thread-safe) and, since
  a machine may have neither, every public entry point that runs a parallel kernel holds
  :data:`KERNEL_LOCK` when the resolved layer is not known to be thread-safe.
* :func:`njit` is Numba's, but for the load of a cached kernel: Numba refreshes its typing and
  target contexts first (every registry of its built-ins imported and installed, ~0.3 s of CPU),
  which reading compiled code does not need; ours skip it (a compilation still refreshes).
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
    """The cache folder by the rule of the module's docstring."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    cands = []
    if sys.prefix != sys.base_prefix:  # a virtual environment: the project's own cache
        cands.append(Path(sys.prefix) / "numba-cache")
    cands += [
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fvr_numba" / "numba",
        Path(tempfile.gettempdir()) / f"fvr_numba-numba-{os.getuid() if hasattr(os, 'getuid') else 0}",
    ]
    for cand in cands:
        if _writable(cand):
            return str(cand)
    return str(Path(tempfile.mkdtemp(prefix="fvr_numba-numba-")))


CACHE_DIR = _choose_cache_dir()
os.environ.setdefault("NUMBA_CACHE_DIR", CACHE_DIR)
# numpy's OpenBLAS threads cost 10-20 times the CPU of one thread on the small matrix products
# here (prepare's aliasing predictor), and spin against the kernels' threads: one thread unless
# the user says otherwise (effective when fvr_numba is imported before numpy, as by ``fvr``).
_BLAS_DEFAULT = "OPENBLAS_NUM_THREADS" not in os.environ
_NUMPY_FIRST = "numpy" in sys.modules
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _one_blas_thread() -> None:
    """numpy imported before this module has started OpenBLAS with its threads: set them to one
    through the library's own call (Linux; nothing elsewhere or when it cannot be found)."""
    import ctypes

    try:
        with open("/proc/self/maps") as fh:
            libs = {ln.split()[-1] for ln in fh if "openblas" in ln and ".so" in ln}
    except OSError:
        return
    for path in libs:
        if "numpy" not in path:
            continue
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(1))
                break


if _BLAS_DEFAULT and _NUMPY_FIRST:
    _one_blas_thread()
# Prefer thread-safe layers; Numba falls back down this list.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")
# LLVM at -O2 instead of Numba's -O3: 12 % less compile CPU on the first run (bench.startup
# render-demo, two alternated rounds at load 8-11: 19.2 / 20.3 s of compilation at -O3 against
# 17.0 / 17.4 s), render and preview times alike within the machine's noise (single-thread CPU
# time, four alternated rounds: 7.4-7.9 against 7.2-8.2 ms per 512^2 view; -O1 was 10 % slower).
# Effective when fvr_numba is imported before numba (as by ``fvr`` and the service); a
# NUMBA_OPT the user sets wins.
os.environ.setdefault("NUMBA_OPT", "2")

import numba  # noqa: E402  (must come after the environment above)
from numba import config as _nconfig  # noqa: E402

if "numba" in sys.modules and getattr(_nconfig, "CACHE_DIR", "") in ("", None):
    _nconfig.CACHE_DIR = CACHE_DIR

#: Options shared by every serial kernel.
JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
#: Serial helpers that only sum float64 values whose order does not matter (energies, weight
#: sums): reassociation lets LLVM vectorise the reduction (4x faster); nothing else is relaxed.
JIT_SUMS = dict(JIT, fastmath={"reassoc"})

prange = numba.prange


def _lazy_refresh_cache():
    """A subclass of Numba's ``FunctionCache`` whose load skips the target context's refresh, or
    None when this Numba's cache lacks the parts it needs.

    Numba's ``Cache.load_overload`` refreshes the typing and target contexts before reading a
    kernel from the disk: it imports and installs every registry of its built-in functions (116
    modules, scipy.linalg among them; 0.25-0.3 s of CPU, the largest part of a cached demo
    render's own work).  Loading needs none of it but the runtime (NRT) the kernels call, which
    is initialised here; a compilation refreshes the contexts itself (``CompilerBase``), and a
    target context refreshes when a lowering misses an implementation, so nothing compiled later
    sees them unrefreshed."""
    try:
        from numba.core.caching import FunctionCache
        from numba.core.runtime import rtsys
    except ImportError:  # pragma: no cover - another Numba layout: its own load
        return None
    if not all(
        callable(getattr(FunctionCache, a, None)) for a in ("_load_overload", "_guard_against_spurious_io_errors")
    ):
        return None  # pragma: no cover

    class _LazyRefreshCache(FunctionCache):
        def load_overload(self, sig, target_context):
            rtsys.initialize(target_context)
            with self._guard_against_spurious_io_errors():
                return self._load_overload(sig, target_context)
            return None  # an I/O error the guard swallowed: compiled instead, as by Numba

    return _LazyRefreshCache


_CACHE_CLASS = _lazy_refresh_cache()


def _fast_loading(disp):
    cache = getattr(disp, "_cache", None)
    if _CACHE_CLASS is not None and type(cache) is _CACHE_CLASS.__mro__[1]:
        cache.__class__ = _CACHE_CLASS  # no state of its own: the same cache, loaded without the refresh
    return disp


def njit(*args, **kwargs):
    """:func:`numba.njit`, whose dispatchers (with ``cache=True``) load their cached kernels
    without Numba's context refresh (:func:`_lazy_refresh_cache`).

    Parameters
    ----------
    *args, **kwargs
        As :func:`numba.njit`: a function, or options and then a function.

    Returns
    -------
    Dispatcher or callable
        The dispatcher, or the decorator that makes it.
    """
    made = numba.njit(*args, **kwargs)
    if isinstance(made, numba.core.dispatcher.Dispatcher):
        return _fast_loading(made)

    def decorate(func):
        return _fast_loading(made(func))

    return decorate


_POOL = None
_POOL_LOCK = threading.Lock()
_LOCAL = threading.local()


class EnvironKept:
    """``os.environ`` as it is now, put back by :meth:`close`.

    Dask's nannies (a ``LocalCluster`` of worker processes) write ``OMP_NUM_THREADS``,
    ``MKL_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MALLOC_TRIM_THRESHOLD_`` and
    ``PYTHONHASHSEED`` into the environment of the process that starts them, at every worker's
    start (distributed's ``pre-spawn-environ``), and leave them there for everything it starts
    afterwards: :func:`fvr_numba.batch.render` keeps its caller's environment with this.
    """

    def __init__(self):
        self._saved = dict(os.environ)

    def close(self) -> None:
        """Remove the variables added since, and set back those changed or removed."""
        for k in [k for k in os.environ if k not in self._saved]:
            del os.environ[k]
        for k, v in self._saved.items():
            if os.environ.get(k) != v:
                os.environ[k] = v


def _mark_worker():
    _LOCAL.worker = True


def _pool():
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            from concurrent.futures import ThreadPoolExecutor

            n = max(1, numba.config.NUMBA_NUM_THREADS - 1)
            _POOL = ThreadPoolExecutor(n, thread_name_prefix="fvr-kernel", initializer=_mark_worker)
        return _POOL


def parallel_for(kernel, n: int, *args) -> None:
    """Run ``kernel(lo, hi, *args)`` over ``[0, n)`` in equal parts, one per thread.

    The parts are as many as ``numba.get_num_threads()`` (thread-local: what ``kernel_threads``
    and ``numba.set_num_threads`` set), at most ``n``; the calling thread runs the first and a
    shared pool of ``NUMBA_NUM_THREADS - 1`` threads the others.  A kernel called from inside a
    pool thread runs whole in that thread (no nested waits on the pool).

    Parameters
    ----------
    kernel : callable
        A serial ``@njit(nogil=True)`` function whose first two arguments are the part's range.
    n : int
        The length of the range (the kernel's outer loop).
    *args
        The kernel's other arguments, the same for every part.

    Raises
    ------
    Exception
        Whatever a part raised (the first one, after every part has finished).
    """
    n = int(n)
    if n <= 0:
        return
    k = 1 if getattr(_LOCAL, "worker", False) else min(n, numba.get_num_threads())
    if k <= 1:
        kernel(0, n, *args)
        return
    bounds = [n * i // k for i in range(k + 1)]
    pool = _pool()
    futs = [pool.submit(kernel, bounds[i], bounds[i + 1], *args) for i in range(1, k)]
    try:
        kernel(bounds[0], bounds[1], *args)
    finally:
        for f in futs:
            f.exception()  # wait for every part before anything is raised or returned
    for f in futs:
        f.result()


def readonly(a):
    """A read-only view of the array ``a`` (``a`` itself when it is read-only already, or not an
    array).  Numba compiles a kernel once per argument type and a read-only array (a memory-mapped
    spectrum, a volume read from a file) is a type of its own: the wrappers pass their inputs
    through this so that each kernel is compiled once, whoever calls it."""
    flags = getattr(a, "flags", None)
    if flags is None or not flags.writeable:
        return a
    v = a.view()
    v.flags.writeable = False
    return v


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
