"""The Numba threading layers this machine offers (each concurrency test runs under each)."""

from __future__ import annotations


def available_layers() -> list[str]:
    """Names of the importable threading layers: ``workqueue`` always, ``omp`` and ``tbb`` when
    their pools load.

    Returns
    -------
    list of str
    """
    layers = ["workqueue"]
    try:
        from numba.np.ufunc import omppool  # noqa: F401

        layers.append("omp")
    except Exception:
        pass
    try:
        from numba.np.ufunc import tbbpool  # noqa: F401

        layers.append("tbb")
    except Exception:
        pass
    return layers
