"""The kernel variants the test suite uses beyond the service's warm-up
(:mod:`fvr_numba.kernels.warm`), compiled into the disk cache by one more process while
``warm_parallel``'s two run (tests/conftest.py) -- instead of one at a time inside the tests on
a fresh clone: prepare's input kernels for every dtype the tests feed it, whole and in
one-plane slabs, float32 storage with shading, a spectrum written to its file, the spatial
renderer, and the legacy oracle's kernels.

``python -m fvr_numba.testing.warm_suite`` compiles them; :func:`start` starts that process
unless a marker in the cache folder (named by the sources of the kernels, of this module and of
the oracle, and Numba's version) says it is done, and :func:`finish` waits for it and writes the
marker.  A variant it misses compiles on first use, as without it.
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
        try:
            marker().write_bytes(b"")
        except OSError:
            pass
    return ok


if __name__ == "__main__":
    compile_variants()
