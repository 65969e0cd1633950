"""View orientation: the rotation R = Ry(azimuth) @ Rx(elevation) @ Rz(roll).

Columns of R: ``U = R[:, 0]`` runs along image columns (left to right), ``W = R[:, 1]`` along
image rows (top to bottom), ``V = R[:, 2]`` is the viewing direction (away from the eye).
Vectors are in world (x, y, z) order; world x is numpy axis 2, y axis 1, z axis 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import _compat


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _finite_angle(name: str, value) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"View.{name} must be a real number of degrees, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"View.{name} must be finite, got {value!r}")
    return v


#: Views are equal when their rotations agree to this many decimals (their hash is the same
#: rounded matrix, so equal views hash alike).
_EQ_DECIMALS = 12


@dataclass(frozen=True, eq=False)
class View:
    """An orthographic viewing direction, angles in degrees.

    ``View(0, 0, 0)`` looks down +z (numpy axis 0): the image is ``volume.sum(axis=0)`` with
    rows along y and columns along x.  Two views are equal when their rotations are (to 1e-12):
    ``View.from_matrix(v.matrix) == v``.
    """

    azimuth: float = 0.0
    elevation: float = 0.0
    roll: float = 0.0
    #: the rotation given to :meth:`from_matrix` (wins over the angles); not an argument
    _matrix: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "azimuth", _finite_angle("azimuth", self.azimuth))
        object.__setattr__(self, "elevation", _finite_angle("elevation", self.elevation))
        object.__setattr__(self, "roll", _finite_angle("roll", self.roll))

    def _key(self) -> tuple:
        return tuple(np.round(self.matrix, _EQ_DECIMALS).ravel().tolist())

    def __eq__(self, other) -> bool:
        if not isinstance(other, View):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @classmethod
    def from_matrix(cls, R) -> View:
        """A view from a (3, 3) rotation matrix (columns U, W, V in world x, y, z).  Entries must
        be finite and R a proper rotation (R^T R = I and det R = +1, within 1e-6), else
        ``ValueError``.  (A stack (N, 3, 3) is :meth:`from_matrices`; passing one here is
        deprecated.)"""
        R = np.asarray(R, dtype=np.float64)
        if R.ndim == 3:
            _compat.warn_deprecated("View.from_matrix of a stack (N, 3, 3) is deprecated: use View.from_matrices")
            return cls.from_matrices(R)
        if R.shape != (3, 3):
            raise ValueError(
                f"rotation matrix must be 3x3 (a stack (N, 3, 3) is View.from_matrices), got shape {R.shape}"
            )
        return cls._from_checked(check_rotations(R[None], name="matrix", single=True)[0])

    @classmethod
    def from_matrices(cls, R) -> list[View]:
        """A list of views from a stack (N, 3, 3) of rotation matrices, checked at once
        (:func:`check_rotations`: the ``ValueError`` names the first bad one)."""
        return [cls._from_checked(r) for r in check_rotations(R)]

    @classmethod
    def _from_checked(cls, R: np.ndarray) -> View:
        """from_matrix without the checks (R a validated float64 rotation)."""
        # Recover the angles for display: R = Ry(a) Rx(e) Rz(r).
        # R[1,2] = -sin(e); R[0,2] = sin(a)cos(e); R[2,2] = cos(a)cos(e);
        # R[1,0] = cos(e)sin(r); R[1,1] = cos(e)cos(r)
        e = math.asin(max(-1.0, min(1.0, -R[1, 2])))
        if abs(math.cos(e)) > 1e-9:
            a = math.atan2(R[0, 2], R[2, 2])
            r = math.atan2(R[1, 0], R[1, 1])
        else:  # gimbal lock: put everything in azimuth
            a = math.atan2(-R[2, 0], R[0, 0])
            r = 0.0
        v = cls(math.degrees(a), math.degrees(e), math.degrees(r))
        object.__setattr__(v, "_matrix", tuple(map(tuple, R.tolist())))
        return v

    @classmethod
    def from_angles(cls, angles) -> View:
        """``View(*angles)`` for one (azimuth, elevation, roll) triple in degrees.  (An (N, 3)
        array is :meth:`from_angles_array`; passing one here is deprecated.)"""
        a = np.asarray(angles, dtype=np.float64)
        if a.ndim == 1 and a.shape == (3,):
            return cls(*map(float, check_angles(a[None])[0]))
        _compat.warn_deprecated("View.from_angles of an (N, 3) array is deprecated: use View.from_angles_array")
        return cls.from_angles_array(a)

    @classmethod
    def from_angles_array(cls, angles) -> list[View]:
        """A list of views for an (N, 3) array of (azimuth, elevation, roll) in degrees."""
        return [cls(*map(float, row)) for row in check_angles(angles)]

    @classmethod
    def from_rotation(cls, rotation) -> View:
        """A view from a ``scipy.spatial.transform.Rotation`` holding one rotation.  The rotation
        takes the camera frame to the world: the image's columns run along
        ``rotation.apply((1, 0, 0))``, its rows along ``(0, 1, 0)``, and it looks along
        ``(0, 0, 1)`` -- i.e. ``View.from_matrix(rotation.as_matrix())``.  (One holding several
        is ``View.from_matrices(rotation.as_matrix())``; passing one here is deprecated.)"""
        try:
            from scipy.spatial.transform import Rotation
        except ImportError:  # pragma: no cover - scipy is a dependency
            Rotation = None
        if Rotation is None or not isinstance(rotation, Rotation):
            raise TypeError(f"expected a scipy.spatial.transform.Rotation, got {type(rotation).__name__}")
        if not rotation.single:
            _compat.warn_deprecated(
                "View.from_rotation of several rotations is deprecated: use View.from_matrices(rotation.as_matrix())"
            )
            return cls.from_matrices(rotation.as_matrix())
        return cls.from_matrix(rotation.as_matrix())

    def to_rotation(self):
        """This view as a ``scipy.spatial.transform.Rotation`` (the inverse of from_rotation)."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.matrix)

    @property
    def matrix(self) -> np.ndarray:
        """R as a float64 (3, 3) array; columns U, W, V (``View.from_matrix(v.matrix)`` is v)."""
        if self._matrix is not None:
            return np.array(self._matrix, dtype=np.float64)
        return _ry(math.radians(self.azimuth)) @ _rx(math.radians(self.elevation)) @ _rz(math.radians(self.roll))

    @property
    def U(self) -> np.ndarray:
        return self.matrix[:, 0]

    @property
    def W(self) -> np.ndarray:
        return self.matrix[:, 1]

    @property
    def V(self) -> np.ndarray:
        return self.matrix[:, 2]

    def patient_orientation(self, anatomical: bool = True) -> tuple[str, str]:
        """(rows, columns) directions as DICOM Patient Orientation, e.g. ("L", "P"), or in signed
        world axes ("+x", "+y") when not ``anatomical`` (:mod:`fvr_numba.orientation`)."""
        from .orientation import orientation

        return orientation(self, anatomical)


def check_rotations(R, name: str = "poses", single: bool = False) -> np.ndarray:
    """A stack of rotation matrices as a C-contiguous float64 (N, 3, 3) array, checked at once:
    finite, and each a proper rotation (|R^T R - I| <= 1e-6 entrywise and |det R - 1| <= 1e-6).
    The ``ValueError`` names the first bad entry (``name[k]``; just ``name`` with ``single``)
    and what is wrong with it."""
    try:
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: rotation matrices must be numbers") from None
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"{name}: rotation matrices must have shape (N, 3, 3), got {R.shape}")
    if R.shape[0] == 0:
        raise ValueError(f"{name}: no poses (shape {R.shape})")
    bad = ~np.isfinite(R).all(axis=(1, 2))
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{name if single else f'{name}[{k}]'}: rotation matrix has NaN or Inf entries")
    dev = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (dev > _ROT_TOL) | (np.abs(det - 1.0) > _ROT_TOL)
    if bad.any():
        k = int(np.argmax(bad))
        what = (
            "a reflection (det -1)" if det[k] < 0 else f"not orthonormal (|R^T R - I| = {dev[k]:.2g}, det {det[k]:.6g})"
        )
        raise ValueError(
            f"{name if single else f'{name}[{k}]'} is not a rotation matrix: {what}; need R^T R = I and det R = +1 within {_ROT_TOL:g}"
        )
    return np.ascontiguousarray(R)


def check_angles(angles, name: str = "poses") -> np.ndarray:
    """(azimuth, elevation, roll) rows in degrees as a float64 (N, 3) array: finite, N >= 1."""
    try:
        a = np.asarray(angles, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: angles must be numbers (azimuth, elevation, roll in degrees)") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: angles must have shape (N, 3) (azimuth, elevation, roll in degrees), got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name}: no poses (shape {a.shape})")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{name}[{k}]: angles must be finite, got {a[k].tolist()}")
    return a


def angles_to_matrices(angles) -> np.ndarray:
    """R = Ry(azimuth) Rx(elevation) Rz(roll) for (N, 3) degrees: a float64 (N, 3, 3) array
    (vectorised; equal to ``View(*row).matrix`` up to rounding)."""
    a = np.radians(check_angles(angles))
    ca, sa = np.cos(a[:, 0]), np.sin(a[:, 0])
    ce, se = np.cos(a[:, 1]), np.sin(a[:, 1])
    cr, sr = np.cos(a[:, 2]), np.sin(a[:, 2])
    R = np.empty((len(a), 3, 3))
    # Ry(a) Rx(e) = [[ca, sa se, sa ce], [0, ce, -se], [-sa, ca se, ca ce]], then times Rz(r)
    R[:, 0, 0] = ca * cr + sa * se * sr
    R[:, 0, 1] = -ca * sr + sa * se * cr
    R[:, 0, 2] = sa * ce
    R[:, 1, 0] = ce * sr
    R[:, 1, 1] = ce * cr
    R[:, 1, 2] = -se
    R[:, 2, 0] = -sa * cr + ca * se * sr
    R[:, 2, 1] = sa * sr + ca * se * cr
    R[:, 2, 2] = ca * ce
    return R


def matrices_to_angles(R) -> np.ndarray:
    """The (azimuth, elevation, roll) degrees that :meth:`View.from_matrix` recovers, for a
    checked (N, 3, 3) stack: a float64 (N, 3) array."""
    R = check_rotations(R)
    e = np.arcsin(np.clip(-R[:, 1, 2], -1.0, 1.0))
    lock = np.abs(np.cos(e)) <= 1e-9
    a = np.where(lock, np.arctan2(-R[:, 2, 0], R[:, 0, 0]), np.arctan2(R[:, 0, 2], R[:, 2, 2]))
    r = np.where(lock, 0.0, np.arctan2(R[:, 1, 0], R[:, 1, 1]))
    return np.degrees(np.stack([a, e, r], axis=1))


_ROT_TOL = 1e-6


def as_view(view) -> View:
    if isinstance(view, View):
        return view
    if isinstance(view, (tuple, list)) and len(view) == 3:
        return View(*view)
    if isinstance(view, np.ndarray) and view.shape == (3, 3):
        return View.from_matrix(view)
    raise TypeError(f"expected a fvr_numba.View, (azimuth, elevation, roll) or a 3x3 matrix, got {view!r}")
