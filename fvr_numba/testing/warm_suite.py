"""The kernel variants the test suite uses beyond the service's warm-up
(:mod:`fvr_numba.kernels.warm`), compiled into the disk cache before the tests (tests/conftest.py)
instead of one at a time inside them on a fresh clone: prepare's input kernels for every dtype
the tests feed it, whole and in one-plane slabs, float32 storage with shading, a spectrum
written to its file, the spatial renderer, and the legacy oracle's kernels.

:func:`warm` compiles them with the service's groups in two processes (on a fresh cache, after
the prepare group's kernels in its process, beside the longer render group: two processes for
the machine's two cores; from an empty cache 35.5 / 33.8 s against 37.7 / 41.7 s with a third
process, two alternated rounds).  ``python -m fvr_numba.testing.warm_suite`` compiles the
variants alone; :func:`start` starts that process unless a marker in the cache folder (named by
the sources of the kernels, of this module and of the oracle, and Numba's version) says it is
done, and :func:`finish` waits for it and writes the marker.  A variant it misses compiles on
first use, as without it.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import tempfile
from pathlib import Path

#: The input dtypes the suite prepares (each its own specialisation of prepare's input kernels).
DTYPES = ("float64", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "bool")


def compile_variants() -> None:
    """Prepare and render tiny volumes the ways the suite does, compiling what they need."""
    import numpy as np

    import fvr_numba as fvr
    from fvr_numba import preparation as P

    from . import legacy_prepare, phantoms

    tiny = phantoms.corner_content((10, 12, 9), seed=1) * 100
    one_plane = P.configure(budgets=P.Budgets(slab_bytes=1), marks="always")  # read slab by slab
    for dt in DTYPES:
        x = tiny > 50 if dt == "bool" else tiny.astype(dt)
        fvr.prepare(x)
        fvr.prepare(x, quality="fast", background="edge")  # integers scanned too (pass 0)
        P.run(x, one_plane)
    f32 = tiny.astype(np.float32)
    fvr.prepare(f32, storage="float32", shading=True)
    P.run(f32, P.configure(budgets=P.Budgets(slab_bytes=1), marks="always", shading=True))
    with tempfile.TemporaryDirectory() as tmp:  # a spectrum written to its file as it is made
        fvr.prepare(f32, shading=True, path=Path(tmp) / "t.fvr")
    for vol in (f32, tiny):
        fvr.render_spatial(vol, fvr.View(30, 20, 10), (16, 16))
    for storage in ("float16", "float32"):
        legacy_prepare.prepare(f32, shading=True, dtype=storage)


def marker() -> Path:
    """The file that says this cache folder holds the variants already."""
    import numba

    from .. import _jit

    h = hashlib.sha256(numba.__version__.encode())
    kernels = sorted((Path(__file__).parents[1] / "kernels").glob("*.py"))
    for f in [*kernels, Path(__file__), Path(__file__).with_name("legacy_prepare.py")]:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return Path(_jit.CACHE_DIR) / f"fvr-warm-suite-{h.hexdigest()[:16]}.done"


def start() -> subprocess.Popen | None:
    """Start the compiling process (None when the marker says it is done).

    Returns
    -------
    subprocess.Popen or None
        The process, for :func:`finish`.
    """
    if marker().exists():
        return None
    cmd = [sys.executable, "-m", "fvr_numba.testing.warm_suite"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def warm() -> bool:
    """Compile the service's kernels and the suite's variants into the cache, in two processes
    (two cores): on a fresh cache the variants in the prepare group's process, after its kernels,
    beside the longer render group (:func:`fvr_numba.kernels.warm.warm_parallel`'s ``then``);
    when one of the two is in the cache already, what is left.

    Returns
    -------
    bool
        Whether the variants are in the cache (compiled now or before).
    """
    from ..kernels import warm as kernel_warm

    if marker().exists() or kernel_warm.is_warm():
        extra = start()
        kernel_warm.warm_parallel()
        return finish(extra)
    res = kernel_warm.warm_parallel(then={"prepare": __name__})
    ok = not res["failed"] and not res["skipped"]
    if ok:
        _mark()
    return ok or marker().exists()


def _mark() -> None:
    try:
        marker().write_bytes(b"")
    except OSError:
        pass


def finish(proc: subprocess.Popen | None, timeout: float = 900.0) -> bool:
    """Wait for :func:`start`'s process; the marker written when it succeeded.

    Parameters
    ----------
    proc : subprocess.Popen or None
        What :func:`start` returned.
    timeout : float
        Seconds to wait before it is killed.

    Returns
    -------
    bool
        Whether the variants are in the cache (compiled now or before).
    """
    if proc is None:
        return True
    try:
        ok = proc.wait(timeout=timeout) == 0
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        ok = False
    if ok:
        _mark()
    return ok


if __name__ == "__main__":
    compile_variants()
