"""The data directory's files: its lock, atomic writes, the names of temporary files, the
removal of a volume's files.

Only content hashes are ever used as file names (``<id>.json`` the record, ``<id>.fvr`` the
spectrum); a spectrum that fails its checks is quarantined as ``<id>.fvr.corrupt-<time>``, a
record that cannot be loaded set aside as ``<id>.json.bad-<time>``: never deleted.
"""

from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path

from .exceptions import DataDirInUse

try:
    import fcntl
except ImportError:  # not POSIX: no lock (documented)
    fcntl = None

LOCK_NAME = ".lock"

#: Temporary names of :func:`atomic_write` and :meth:`fvr_numba.Spectrum.save` (``.NAME.tmp-…``);
#: everything in the data directory's ``tmp/`` is temporary too.
TMP_RE = re.compile(r"^\.[0-9a-f]{24}\.(json|fvr)\.tmp-[0-9-]+$")
#: The marker of a record set aside at start because it cannot be loaded (``<id>.json.bad-<time>``,
#: its spectrum ``<id>.fvr.bad-<time>``): kept for inspection, never loaded again.
SET_ASIDE = ".bad-"
#: The marker of a spectrum condemned by its checks (``<id>.fvr.corrupt-<time>``): kept for
#: inspection, never served, removed with its volume.  Spectra are never deleted for a fault.
QUARANTINE = ".corrupt-"


def lock_data_dir(path: Path) -> int | None:
    """Take the data directory's exclusive lock (``flock`` on ``DIR/.lock``) for this process.

    One server per data directory: a second one would delete the first's temporary files and
    report its running preparations as interrupted.  The lock is the kernel's, so it dies with
    its process (also on SIGKILL: no stale lock to clean up).

    Parameters
    ----------
    path : Path
        The data directory (it exists).

    Returns
    -------
    int | None
        The descriptor to pass to :func:`unlock_data_dir` (None where ``fcntl`` is missing).

    Raises
    ------
    DataDirInUse
        Another process holds the lock (the message names its pid).
    """
    if fcntl is None:
        return None
    fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        try:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        finally:
            os.close(fd)
        raise DataDirInUse(
            f"data directory {path} is in use by another fvr-numba server (pid {holder}); "
            "stop it or choose another FVR_DATA_DIR / --data-dir"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def unlock_data_dir(fd: int | None) -> None:
    """Release the lock :func:`lock_data_dir` took (None: nothing to release)."""
    if fd is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def check_data_dir_free(path: Path) -> None:
    """Raise :class:`DataDirInUse` if a live server holds ``path`` (takes and drops the lock)."""
    path = Path(path)
    if path.is_dir():
        unlock_data_dir(lock_data_dir(path))


def atomic_write(path: Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to a temporary name beside ``path``, fsync (when ``durable``), rename: a
    reader (or a restart) sees the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def set_aside(path: Path, marker: str) -> Path:
    """Rename ``path`` to ``<name><marker><unix time>`` beside it (never over another file).

    Parameters
    ----------
    path : Path
        The file.
    marker : str
        E.g. :data:`SET_ASIDE`.

    Returns
    -------
    Path
        Its new name.

    Raises
    ------
    OSError
        The rename failed (the file is where it was).
    """
    stamp = int(time.time())
    for k in range(1000):
        new = path.with_name(f"{path.name}{marker}{stamp}" + (f"-{k}" if k else ""))
        if not new.exists():
            os.replace(path, new)
            return new
    raise FileExistsError(f"no free name to set {path.name} aside")


def remove_volume_files(folder: Path, vid: str) -> None:
    """Remove the record, the spectrum and any quarantined spectrum of volume ``vid`` (its
    deletion, asked for by a client)."""
    names = [f"{vid}.json", f"{vid}.fvr"] + [p.name for p in folder.glob(f"{vid}.fvr{QUARANTINE}*")]
    for name in names:
        try:
            (folder / name).unlink()
        except FileNotFoundError:
            pass
