"""The readers' error types, in a module that imports nothing of the project.

:mod:`fvr_numba.io` re-exports them (``fio.VolumeError`` and so on, as the service and the CLI
use them); they live here, outside the :mod:`fvr_numba.io` package, so that
:mod:`fvr_numba.parsing` can raise them without importing the readers (importing any module of
the package runs its ``__init__``, which imports every reader, and the readers use the parsers:
a cycle).  Every format module imports them from here.
"""

from __future__ import annotations


class VolumeError(ValueError):
    """The file is not a usable 3D volume (corrupt, truncated, wrong shape or dtype).

    ``layout``: where the reader could guess how to read the file (raw slices of equal size),
    the guess as ``{"shape": [z, y, x], "dtype": ..., "byteorder": ...}`` (byteorder None when
    it does not matter or could not be told), for front ends to offer; None otherwise."""

    def __init__(self, *args, layout: dict | None = None):
        super().__init__(*args)
        self.layout = layout


class UnsupportedFormatError(VolumeError):
    """The file's format is not one we read (or its optional reader is not installed)."""


class VolumeTooLargeError(VolumeError):
    """The volume has more voxels than allowed."""
