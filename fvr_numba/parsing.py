"""Text to values, once for the command line, the HTTP query and the readers.

``fvr render --light right:red --center 10,-5 --window 0,500 --zoom 2`` and
``view.png?lights=right:red&center=10,-5&window=0,500&zoom=2`` mean the same view: both
front ends parse their text here.

* a volume's layout as people type it: :func:`parse_shape` (``z,y,x``), :func:`parse_dtype`
  (a raw dtype and byte order), :func:`parse_spacing` (``dz,dy,dx``) -- their errors are
  :class:`~fvr_numba.errors.VolumeError` (a ValueError); :mod:`fvr_numba.io` re-exports them;
* :func:`parse_lights` -- ``right:ff3333,top:33ff33`` -> a list of :class:`fvr_numba.Light`
* :func:`parse_window` -- ``auto`` or ``lo,hi``
* :func:`parse_center` -- ``cu,cv`` (mm in the image plane)
* :func:`fit_geometry` -- size / width / height / zoom / pixel_size -> image size and pixel size

Every parser raises ValueError naming the parameter; the HTTP layer answers it with 422 (413/400
for the layout's, as the readers' errors), the command line with exit status 2.  This module
imports no reader (the readers import it) and no kernel.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

from .errors import VolumeError
from .geometry import default_size
from .shading import MAX_LIGHTS, Light


# ---------------------------------------------------------------------------- layout
def parse_shape(text) -> tuple[int, int, int]:
    """``"93,64,64"`` (or ``93x64x64``) -> (93, 64, 64): a (z, y, x) shape of positive ints.

    Parameters
    ----------
    text : str or sequence
        Three sizes z, y, x separated by commas, ``x``, ``×`` or spaces, or a tuple/list of them.

    Returns
    -------
    tuple of int
        (z, y, x), each positive.

    Raises
    ------
    VolumeError
        Not three positive integers.
    """
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = [p for p in re.split(r"[,x× ]+", str(text).strip()) if p]
    try:
        shape = tuple(int(p) for p in parts)
    except (TypeError, ValueError):
        raise VolumeError(f"shape must be three positive integers z,y,x, got {text!r}") from None
    if len(shape) != 3 or any(n <= 0 for n in shape):
        raise VolumeError(f"shape must be three positive integers z,y,x, got {text!r}")
    return shape


_RAW_DTYPES = {
    "uint8": "u1",
    "int8": "i1",
    "uint16": "u2",
    "int16": "i2",
    "uint32": "u4",
    "int32": "i4",
    "uint64": "u8",
    "int64": "i8",
    "float32": "f4",
    "float64": "f8",
    "float16": "f2",
    "u1": "u1",
    "i1": "i1",
    "u2": "u2",
    "i2": "i2",
    "u4": "u4",
    "i4": "i4",
    "u8": "u8",
    "i8": "i8",
    "f4": "f4",
    "f8": "f8",
    "f2": "f2",
    "uchar": "u1",
    "short": "i2",
    "ushort": "u2",
    "float": "f4",
    "double": "f8",
}


def parse_dtype(name, byteorder: str = "little") -> np.dtype:
    """A raw file's dtype from its name (``uint16``, ``float32``, ...) and byte order.

    Parameters
    ----------
    name : str
        ``uint8`` ... ``float64``, a numpy code (``u2``, ``f4``, ...) or a C name (``ushort``,
        ``float``, ``double``, ...); case and surrounding blanks are ignored.
    byteorder : {"little", "big"}
        The file's byte order.

    Returns
    -------
    numpy.dtype
        The dtype with an explicit byte order.

    Raises
    ------
    VolumeError
        An unknown dtype name or byte order.
    """
    key = str(name).strip().lower()
    if key not in _RAW_DTYPES:
        raise VolumeError(f"dtype must be one of {sorted(k for k in _RAW_DTYPES if len(k) > 2)}, got {name!r}")
    if byteorder not in ("little", "big"):
        raise VolumeError(f"byteorder must be 'little' or 'big', got {byteorder!r}")
    return np.dtype(("<" if byteorder == "little" else ">") + _RAW_DTYPES[key])


def parse_spacing(text) -> tuple[float, float, float]:
    """``"2,1,1"`` (or a sequence) -> (dz, dy, dx): three finite positive numbers (mm).

    Parameters
    ----------
    text : str or sequence
        Three spacings z, y, x separated by commas, ``x``, ``×`` or spaces, or a tuple/list.

    Returns
    -------
    tuple of float
        (dz, dy, dx), each finite, positive and below 1e9.

    Raises
    ------
    VolumeError
        Not three such numbers.
    """
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = [p for p in re.split(r"[,x× ]+", str(text).strip()) if p]
    try:
        sp = tuple(float(p) for p in parts)
    except (TypeError, ValueError):
        raise VolumeError(f"spacing must be three positive numbers z,y,x (mm), got {text!r}") from None
    if len(sp) != 3 or not all(math.isfinite(v) and 0 < v < 1e9 for v in sp):
        raise VolumeError(f"spacing must be three positive numbers z,y,x (mm), got {text!r}")
    return sp


# ---------------------------------------------------------------------------- lights
#: Light directions by name, in view coordinates (right, up, toward the viewer).
DIRECTIONS = {
    "right": (1.0, 0.0, 0.0),
    "left": (-1.0, 0.0, 0.0),
    "top": (0.0, 1.0, 0.0),
    "up": (0.0, 1.0, 0.0),
    "bottom": (0.0, -1.0, 0.0),
    "down": (0.0, -1.0, 0.0),
    "front": (0.0, 0.0, 1.0),
    "viewer": (0.0, 0.0, 1.0),
    "head": (0.0, 0.0, 1.0),
    "back": (0.0, 0.0, -1.0),
}
COLORS = {
    "white": "ffffff",
    "red": "ff3333",
    "green": "33ff33",
    "blue": "3366ff",
    "yellow": "ffdd33",
    "cyan": "33ffff",
    "magenta": "ff33ff",
    "orange": "ff9933",
    "grey": "999999",
    "gray": "999999",
    "warm": "ffd9b3",
    "cool": "b3d1ff",
}


def parse_color(text: str) -> tuple[float, float, float]:
    """``ff3333``, ``#f33``, ``red`` (optionally ``*2`` for strength) -> linear RGB floats.

    Parameters
    ----------
    text : str
        ``rrggbb`` or ``rgb`` hex (a leading ``#`` is allowed) or a name of :data:`COLORS`,
        optionally followed by ``*k``, a strength in [0, 100].

    Returns
    -------
    (float, float, float)
        Red, green, blue: each channel / 255 times the strength.

    Raises
    ------
    ValueError
        A malformed colour or strength, or a strength outside [0, 100].
    """
    t = str(text).strip().lower()
    scale = 1.0
    if "*" in t:
        t, s = t.split("*", 1)
        try:
            scale = float(s)
        except ValueError:
            raise ValueError(f"malformed light strength {s!r} in {text!r}") from None
        if not (math.isfinite(scale) and 0 <= scale <= 100):
            raise ValueError(f"light strength must be in [0, 100], got {s!r}")
    t = COLORS.get(t, t).lstrip("#")
    if len(t) == 3:
        t = "".join(c * 2 for c in t)
    if len(t) != 6 or any(c not in "0123456789abcdef" for c in t):
        raise ValueError(f"malformed colour {text!r}: use rrggbb hex (e.g. ff3333) or a name {sorted(COLORS)}")
    return tuple(scale * int(t[i : i + 2], 16) / 255.0 for i in (0, 2, 4))


def parse_direction(text: str) -> tuple[float, float, float]:
    """``right``, ``top-left``, ``front+top`` or ``x;y;z`` (right, up, toward the viewer).

    Parameters
    ----------
    text : str
        Names of :data:`DIRECTIONS` joined by ``-``, ``+``, ``_`` or blanks (their sum), or three
        numbers separated by ``;``, in view coordinates.

    Returns
    -------
    (float, float, float)
        The direction, not normalised (the renderer normalises it).

    Raises
    ------
    ValueError
        An unknown name, malformed numbers, or a direction that is zero.
    """
    t = str(text).strip().lower()
    if ";" in t:
        try:
            v = tuple(float(p) for p in t.split(";"))
        except ValueError:
            raise ValueError(f"malformed light direction {text!r}") from None
        if len(v) != 3 or not all(math.isfinite(c) for c in v) or not any(v):
            raise ValueError(f"light direction must be three finite numbers, not all zero: {text!r}")
        return v
    parts = [p for p in re.split(r"[-+ _]", t) if p]
    if not parts or any(p not in DIRECTIONS for p in parts):
        raise ValueError(f"unknown light direction {text!r}: use {sorted(DIRECTIONS)} (joined by '-') or x;y;z")
    v = np.sum([DIRECTIONS[p] for p in parts], axis=0)
    if not np.any(v):
        raise ValueError(f"light direction {text!r} cancels out")
    return tuple(float(c) for c in v)


def parse_lights(spec) -> list:
    """``"right:ff3333,top:33ff33"`` (or a list of such items) -> a list of :class:`fvr_numba.Light`.

    Parameters
    ----------
    spec : str | list of str | None
        Comma-separated items (the HTTP query), or a list of items (the repeated ``--light``
        of the command line; an item of a list is not split at commas).  Each item is
        ``direction[:colour]``: a direction of :func:`parse_direction`, a colour of
        :func:`parse_color` (default white).  None or empty: no lights.

    Returns
    -------
    list of Light
        At most :data:`fvr_numba.shading.MAX_LIGHTS`.

    Raises
    ------
    ValueError
        More than :data:`~fvr_numba.shading.MAX_LIGHTS` items, or a malformed direction or colour.
    """
    if spec is None:
        return []
    items = spec if isinstance(spec, (list, tuple)) else str(spec).split(",")
    items = [i.strip() for i in items if str(i).strip()]
    if len(items) > MAX_LIGHTS:
        raise ValueError(f"at most {MAX_LIGHTS} lights are supported, got {len(items)}")
    lights = []
    for item in items:
        d, _, c = item.partition(":")
        lights.append(Light(direction=parse_direction(d), color=parse_color(c) if c else (1.0, 1.0, 1.0)))
    return lights


# ---------------------------------------------------------------------------- display window
def parse_window(window):
    """``"auto"`` / None -> ``"auto"``; ``"lo,hi"`` or a pair -> (lo, hi) floats with lo < hi.

    Parameters
    ----------
    window : str | (float, float) | None
        ``auto`` (any case, surrounding blanks ignored), ``lo,hi`` in line-integral units, or
        a pair of numbers.

    Returns
    -------
    "auto" | (float, float)
        The automatic window, or (lo, hi).

    Raises
    ------
    ValueError
        Not ``auto`` and not two finite numbers with lo < hi.
    """
    if window is None or (isinstance(window, str) and window.strip().lower() == "auto"):
        return "auto"
    if isinstance(window, str):
        parts = window.split(",")
    else:
        parts = list(window)
    try:
        lo, hi = (float(p) for p in parts)
    except (TypeError, ValueError):
        raise ValueError(f"window must be 'auto' or 'lo,hi' (two numbers), got {window!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise ValueError(f"window must have finite lo < hi, got {window!r}")
    return lo, hi


# ---------------------------------------------------------------------------- view geometry
def parse_center(text: str | None, *, name: str = "center") -> tuple[float, float]:
    """``"cu,cv"`` (mm in the image plane, u right, v down) -> (cu, cv).

    Parameters
    ----------
    text : str | None
        Two numbers separated by ``,`` (or ``;``).  None or blank: no pan, (0, 0).
    name : str
        The parameter's name in the error message (``--center`` on the command line).

    Returns
    -------
    (float, float)
        The pan (a negative zero is returned as zero).

    Raises
    ------
    ValueError
        Not two finite numbers.
    """
    if text is None or text.strip() == "":
        return (0.0, 0.0)
    parts = text.replace(";", ",").split(",")
    try:
        c = tuple(float(p) for p in parts)
    except ValueError:
        c = ()
    if len(c) != 2 or not all(math.isfinite(v) for v in c):
        raise ValueError(f"{name} must be two finite numbers cu,cv in mm, got {text[:64]!r}")
    return (c[0] + 0.0, c[1] + 0.0)


def fit_geometry(
    shape,
    spacing=(1.0, 1.0, 1.0),
    *,
    size: int | None = None,
    width: int | None = None,
    height: int | None = None,
    zoom: float = 1.0,
    pixel_size: float | None = None,
    names: Mapping[str, str] | None = None,
    max_side: int | None = None,
) -> tuple[tuple[int, int], float]:
    """The image size and pixel size of a view: the volume's diagonal fits the image.

    Parameters
    ----------
    shape : (nz, ny, nx)
        The volume's shape.
    spacing : (dz, dy, dx)
        Its voxel spacing (mm); the smallest, p0, is the default pixel size.
    size : int, optional
        A square image of this side.  Without ``size``, ``width`` and ``height`` (either one
        alone makes a square), the core's default: the volume's physical diagonal at one pixel
        per p0 (:func:`fvr_numba.default_size`).
    width : int, optional
        Columns of a ``width`` x ``height`` image (ignored with ``size``).
    height : int, optional
        Its rows.
    zoom : float
        Magnification on top of the fit (ignored when ``pixel_size`` is given).
    pixel_size : float, optional
        mm per pixel, overriding the fit and ``zoom``.
    names : mapping, optional
        The parameters' names in error messages, e.g. ``{"pixel_size": "--pixel-size"}``.
    max_side : int, optional
        The largest side of the default size (none given): the diagonal then fits ``max_side``
        pixels (a larger pixel), as if ``size=max_side`` had been asked for.

    Returns
    -------
    ((rows, columns), pixel_size)
        The pixel size is ``pixel_size`` when given, else p0 * diagonal / min(rows, columns) /
        ``zoom``: the volume's diagonal spans the smaller side.

    Raises
    ------
    ValueError
        A pixel size or zoom that is not a positive finite number.
    """
    names = dict(names or {})
    p0 = min(spacing)
    d = default_size(shape, p0, spacing)
    if size:
        rows = cols = size
    elif width or height:
        cols = width or height
        rows = height or width
    else:
        rows, cols = d
        if max_side is not None:
            rows, cols = min(rows, max_side), min(cols, max_side)
    if pixel_size is not None:
        if not (math.isfinite(pixel_size) and pixel_size > 0):
            raise ValueError(
                f"{names.get('pixel_size', 'pixel_size')} must be a positive number of mm, got {pixel_size}"
            )
        pixel = float(pixel_size)
    else:
        if not (math.isfinite(zoom) and zoom > 0):
            raise ValueError(f"{names.get('zoom', 'zoom')} must be positive, got {zoom}")
        pixel = p0 * max(d) / min(rows, cols) / zoom
    return (rows, cols), pixel
