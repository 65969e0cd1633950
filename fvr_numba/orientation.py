"""Where a view looks: the directions of the image's rows and columns in the volume's frame.

A rendered view's pixels run left to right along ``U = R[:, 0]`` and top to bottom along
``W = R[:, 1]`` (:mod:`fvr_numba.view`).  This module names those two directions the way DICOM's
Patient Orientation (0020,0020) does: the *row direction* (left to right across the image, +U)
first, the *column direction* (top to bottom, +W) second.

For a volume in the patient frame LPS (the readers put every volume whose header states its
orientation there, ``meta["frame"] == "LPS"``: +x the patient's Left, +y Posterior, +z
Superior/Head) the letters are ``L``/``R``, ``P``/``A``, ``H``/``F``; for any other volume the
world axes themselves, signed: ``+x``/``-x``, ``+y``/``-y``, ``+z``/``-z`` (x = numpy axis 2,
y = axis 1, z = axis 0).

**Oblique directions.**  DICOM (PS3.3 C.7.6.1.1.1) writes the principal direction first and
refines it "by one or two additional letters", in order of size.  Viewers differ in when a
component is worth a letter: the classic snippet many of them copy (D. Clunie's, in OsiriX and
Horos) writes every component over 0.0001, so nearly every interactive view gets three letters
that change while the volume is dragged; others (pixelmed's obliquity threshold 0.8) show only
the main axis until a direction is within ~37 degrees of it.  Here a component is written
when its magnitude exceeds :data:`THRESHOLD` = 0.25, i.e. when the direction is tilted more
than asin(0.25) = 14.5 degrees towards that axis: an axis view, and a view turned by less than
about 14 degrees, keeps one letter; a 45-degree view gets two (``LP``); the main component
always counts (it is at least 1/sqrt(3) = 0.577).  Components of equal size (to 1e-9) are
ordered x, y, z, so the answer never depends on rounding noise.

    >>> from fvr_numba import View
    >>> patient_orientation(View(0, 0, 0))      # axial, seen from the feet
    ('L', 'P')
    >>> axes_orientation(View(0, 0, 0))
    ('+x', '+y')
"""

from __future__ import annotations

import numpy as np

#: A component of a direction is written when its magnitude exceeds this (see the module doc).
THRESHOLD = 0.25
#: (negative, positive) names of world x, y, z in the patient frame LPS.
PATIENT_LETTERS = (("R", "L"), ("A", "P"), ("F", "H"))
#: (negative, positive) names of world x, y, z for a volume without a patient frame.
AXIS_NAMES = (("-x", "+x"), ("-y", "+y"), ("-z", "+z"))
#: The frame name the readers put in ``meta["frame"]`` for the patient frame.
LPS = "LPS"


def _matrix(view) -> np.ndarray:
    """R of a :class:`~fvr_numba.View` (anything with ``.matrix``) or a 3x3 rotation matrix.
    (This module does not import :mod:`fvr_numba.view`, whose ``View.patient_orientation``
    calls it.)"""
    R = getattr(view, "matrix", view)
    try:
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"expected a fvr_numba.View or a 3x3 rotation matrix, got {view!r}") from None
    if R.shape != (3, 3):
        raise TypeError(f"expected a fvr_numba.View or a 3x3 rotation matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("matrix is not a proper rotation (R^T R = I, det R = +1)")
    return R


def direction_names(vec, names=PATIENT_LETTERS, threshold: float = THRESHOLD) -> str:
    """The name of one direction (world x, y, z components): the main component's name, then
    those of the others whose magnitude exceeds ``threshold``, largest first."""
    v = np.asarray(vec, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(v)) or not np.any(v):
        raise ValueError(f"direction must be finite and non-zero, got {vec!r}")
    v = v / np.linalg.norm(v)
    order = sorted(range(3), key=lambda i: (-round(abs(v[i]) * 1e9), i))  # as the page does it (app.js)
    out = [names[order[0]][int(v[order[0]] > 0)]]
    out += [names[i][int(v[i] > 0)] for i in order[1:] if abs(v[i]) > threshold]
    return "".join(out)


def _rows_columns(view, names, threshold):
    """The names of a view's row (U) and column (W) directions."""
    R = _matrix(view)
    return direction_names(R[:, 0], names, threshold), direction_names(R[:, 1], names, threshold)


def patient_orientation(view, threshold: float = THRESHOLD) -> tuple[str, str]:
    """The row and column directions of a view of a volume in LPS, as DICOM's Patient
    Orientation (0020,0020) writes them.

    Parameters
    ----------
    view : View or array_like
        A :class:`~fvr_numba.View` or a 3x3 rotation matrix (columns U, W, V).
    threshold : float
        A component other than the main one is written when its magnitude exceeds this.

    Returns
    -------
    rows, columns : str
        E.g. ``("L", "P")`` for ``View(0, 0, 0)``, ``("LF", "PH")`` for ``View(30, 20, 0)``.
    """
    return _rows_columns(view, PATIENT_LETTERS, threshold)


def axes_orientation(view, threshold: float = THRESHOLD) -> tuple[str, str]:
    """The row and column directions of a view in signed world axes, for volumes without a
    patient frame (same ordering and threshold as :func:`patient_orientation`).

    Parameters
    ----------
    view : View or array_like
        A :class:`~fvr_numba.View` or a 3x3 rotation matrix (columns U, W, V).
    threshold : float
        A component other than the main one is written when its magnitude exceeds this.

    Returns
    -------
    rows, columns : str
        E.g. ``("+x", "+y")`` for ``View(0, 0, 0)``, ``("+x-z", "+y")`` for ``View(30, 0, 0)``.
    """
    return _rows_columns(view, AXIS_NAMES, threshold)


def orientation(view, anatomical: bool = True, threshold: float = THRESHOLD) -> tuple[str, str]:
    """:func:`patient_orientation` when ``anatomical`` else :func:`axes_orientation`."""
    return (patient_orientation if anatomical else axes_orientation)(view, threshold)


def opposite(name: str) -> str:
    """The name of the opposite direction: ``"LP"`` -> ``"RA"``, ``"+x-z"`` -> ``"-x+z"``."""
    swap = {a: b for pair in PATIENT_LETTERS for a, b in (pair, pair[::-1])}
    swap.update({"+": "-", "-": "+"})
    return "".join(swap.get(c, c) for c in name)


def edge_labels(pair: tuple[str, str]) -> dict:
    """What each edge of the image shows: the right edge the row direction, the left edge its
    opposite, the bottom the column direction, the top its opposite."""
    rows, cols = pair
    return {"left": opposite(rows), "right": rows, "top": opposite(cols), "bottom": cols}


def header_value(pair: tuple[str, str]) -> str:
    """``("L", "P")`` -> ``L\\P`` (rows, a backslash, columns: DICOM's multi-value separator)."""
    return "\\".join(pair)
