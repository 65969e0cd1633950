"""Fault hooks for the Dask batch tests (``fvr_numba.batch._render(hook=...)``): module-level
functions, so that worker processes unpickle them by reference.  Shipped with fvr_numba.testing so that workers import them like any package module."""

import os
from pathlib import Path


def die_once(marker: str, chunk: int, c: int, stage: str) -> None:
    """Kill this worker process once, right after chunk ``chunk``'s data is written and before
    its completion marker: the half-done chunk must be redone, the batch must still finish."""
    if c == chunk and stage == "written":
        m = Path(marker)
        try:
            fd = os.open(m, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os._exit(1)


def fail(chunks_at_start, chunks_after_write, c: int, stage: str) -> None:
    """Raise in the given chunks: at the start (nothing written) or after the data was written
    (no completion marker yet: the chunk must not count as done)."""
    if (stage == "start" and c in chunks_at_start) or (stage == "written" and c in chunks_after_write):
        raise RuntimeError(f"injected failure in chunk {c} at {stage}")
