"""View orientation: the rotation R = Ry(azimuth) @ Rx(elevation) @ Rz(roll).

Columns of R: ``U = R[:, 0]`` runs along image columns (left to right), ``W = R[:, 1]`` along
image rows (top to bottom), ``V = R[:, 2]`` is the viewing direction (away from the eye).
Vectors are in world (x, y, z) order; world x is numpy axis 2, y axis 1, z axis 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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


@dataclass(frozen=True)
class View:
    """An orthographic viewing direction, angles in degrees.

    ``View(0, 0, 0)`` looks down +z (numpy axis 0): the image is ``volume.sum(axis=0)`` with
    rows along y and columns along x.
    """

    azimuth: float = 0.0
    elevation: float = 0.0
    roll: float = 0.0
    _matrix: tuple | None = None  # set by from_matrix; wins over the angles

    def __post_init__(self):
        object.__setattr__(self, "azimuth", _finite_angle("azimuth", self.azimuth))
        object.__setattr__(self, "elevation", _finite_angle("elevation", self.elevation))
        object.__setattr__(self, "roll", _finite_angle("roll", self.roll))

    @classmethod
    def from_matrix(cls, R) -> "View":
        """A view from a 3x3 rotation matrix (columns U, W, V in world x, y, z)."""
        R = np.asarray(R, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"rotation matrix must be 3x3, got shape {R.shape}")
        if not np.all(np.isfinite(R)):
            raise ValueError("rotation matrix has non-finite entries")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("matrix is not a proper rotation (R^T R = I, det R = +1)")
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
        object.__setattr__(v, "_matrix", tuple(map(tuple, R)))
        return v

    @property
    def matrix(self) -> np.ndarray:
        """R as a float64 (3, 3) array; columns U, W, V."""
        if self._matrix is not None:
            return np.array(self._matrix, dtype=np.float64)
        return (
            _ry(math.radians(self.azimuth))
            @ _rx(math.radians(self.elevation))
            @ _rz(math.radians(self.roll))
        )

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


def as_view(view) -> View:
    if isinstance(view, View):
        return view
    if isinstance(view, (tuple, list)) and len(view) == 3:
        return View(*view)
    if isinstance(view, np.ndarray) and view.shape == (3, 3):
        return View.from_matrix(view)
    raise TypeError(f"expected a fvr_numba.View, (azimuth, elevation, roll) or a 3x3 matrix, got {view!r}")
