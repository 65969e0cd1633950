"""The built-in demo volume (``fvr_numba/data``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEMO_PATH = Path(__file__).resolve().parent.parent / "data" / "headsq_quarter.npz"


def load_demo(units=None):
    """The built-in demo: VTK's ``headsq`` quarter CT head, int16 (93, 64, 64), spacing
    (1.5, 3.2, 3.2) mm (z, y, x).  See ``fvr_numba/data/README.md`` for its provenance.

    Parameters
    ----------
    units : None or "hu"
        "hu": in Hounsfield units, for DRRs (``prepare(units="hu")``): the scanner numbers
        through the two-point calibration of :func:`fvr_numba.drr.calibrate_hu` (air's peak
        -1000 HU, soft tissue's +40 HU; for this head HU = 1.05 x value - 1109).

    Returns
    -------
    volume : numpy.ndarray
        int16, shape (93, 64, 64); float32 HU with ``units="hu"``.
    meta : dict
        ``format`` ("npz"), ``spacing`` (1.5, 3.2, 3.2), ``dtype`` and ``name``; with
        ``units="hu"`` also ``units`` and ``hu_calibration`` (slope, intercept, the peaks).

    Raises
    ------
    OSError
        The data file is missing (a broken install).
    """
    with np.load(DEMO_PATH, allow_pickle=False) as z:
        vol = z["volume"]
        spacing = tuple(float(s) for s in z["spacing"])
    meta = {"format": "npz", "spacing": spacing, "dtype": str(vol.dtype), "name": "headsq (demo CT head)"}
    if units is None:
        return vol, meta
    if units != "hu":
        raise ValueError(f"units must be None or 'hu', got {units!r}")
    from ..drr import calibrate_hu

    hu, cal = calibrate_hu(vol)
    return hu, dict(meta, dtype="float32", units="hu", hu_calibration=cal, name="headsq (demo CT head, HU)")
