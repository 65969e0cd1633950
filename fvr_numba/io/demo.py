"""The built-in demo volume (``fvr_numba/data``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEMO_PATH = Path(__file__).resolve().parent.parent / "data" / "headsq_quarter.npz"


def load_demo():
    """The built-in demo: VTK's ``headsq`` quarter CT head, int16 (93, 64, 64), spacing
    (1.5, 3.2, 3.2) mm (z, y, x).  See ``fvr_numba/data/README.md`` for its provenance.

    Returns
    -------
    volume : numpy.ndarray
        int16, shape (93, 64, 64).
    meta : dict
        ``format`` ("npz"), ``spacing`` (1.5, 3.2, 3.2), ``dtype`` and ``name``.

    Raises
    ------
    OSError
        The data file is missing (a broken install).
    """
    with np.load(DEMO_PATH, allow_pickle=False) as z:
        vol = z["volume"]
        spacing = tuple(float(s) for s in z["spacing"])
    return vol, {"format": "npz", "spacing": spacing, "dtype": str(vol.dtype), "name": "headsq (demo CT head)"}
