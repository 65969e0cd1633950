"""What the store raises: plain exceptions, one per answer.  The HTTP layer maps each kind to a
status in one table (:data:`fvr_numba.service.errors.ERROR_STATUS`)."""

from __future__ import annotations


class StoreError(Exception):
    """A request the store cannot serve (the message says why, naming the volume and what to do,
    never a server path)."""


class NotFound(StoreError):
    """No volume has that id."""


class NotReady(StoreError):
    """The volume is still being prepared."""


class Failed(StoreError):
    """The volume's preparation failed, or its stored spectrum is unreadable."""


class Busy(StoreError):
    """Too many preparations are pending, or the memory they hold leaves no room; try again shortly."""

    #: Seconds a client should wait before trying again (the ``Retry-After`` header).
    retry_after = 5


class Unavailable(StoreError):
    """A resource of the server ran out for a moment (file descriptors, memory, I/O): nothing is
    wrong with the volume, and the same request can succeed later (503 with ``Retry-After``)."""

    retry_after = 2


class DiskFull(StoreError):
    """The data directory cannot be written to (full, or not writable), or has no room for a
    volume's preparation."""


class InsufficientMemory(StoreError):
    """Preparing the volume needs more memory than the whole budget (``FVR_MEMORY_MB``)."""


class DataDirInUse(RuntimeError):
    """Another live server holds the data directory's lock."""
